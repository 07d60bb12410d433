"""Which simulation core runs: the numpy reference or the compiled (numba) kernels.

The numpy core is the default: the compiled one gives the same bits and is opt-in until it is
clearly faster on every workload (docs/results.md, Speed). numba is imported only when asked for.
"""

from __future__ import annotations

import importlib.util

from matbp_envs.model import check_choice

__all__ = ["BACKENDS", "numba_available", "resolve_backend"]

BACKENDS = ("numba", "numpy")


def numba_available() -> bool:
    return importlib.util.find_spec("numba") is not None


def resolve_backend(backend: str | None) -> str:
    """``backend`` checked: "numpy" (also for None) or "numba" (ValueError if not installed)."""
    if backend is None:
        return "numpy"
    backend = check_choice("backend", backend, BACKENDS)
    if backend == "numba" and not numba_available():
        raise ValueError("backend='numba' needs numba: pip install 'matbp-envs[fast]', or use backend='numpy'")
    return backend
