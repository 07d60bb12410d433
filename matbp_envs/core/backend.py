"""Which simulation core runs: the compiled (numba) kernels or the numpy reference.

Both give the same bits on the same seeds. The compiled core is the default when numba is
installed (the ``fast`` extra), and numpy otherwise, silently; the ``MATBP_CORE`` environment
variable (``numba`` or ``numpy``) changes the default. numba is imported only when its core runs.
"""

from __future__ import annotations

import importlib.util
import os

from matbp_envs.model import check_choice

__all__ = ["BACKENDS", "numba_available", "default_backend", "resolve_backend"]

BACKENDS = ("numba", "numpy")


def numba_available() -> bool:
    return importlib.util.find_spec("numba") is not None


def default_backend() -> str:
    """``MATBP_CORE`` if set, else "numba" when numba is installed, else "numpy"."""
    chosen = os.environ.get("MATBP_CORE")
    if chosen:
        return resolve_backend(check_choice("MATBP_CORE", chosen, BACKENDS))
    return "numba" if numba_available() else "numpy"


def resolve_backend(backend: str | None) -> str:
    """``backend`` checked: "numba" or "numpy"; None: :func:`default_backend`. ValueError for
    "numba" without numba installed."""
    if backend is None:
        return default_backend()
    backend = check_choice("backend", backend, BACKENDS)
    if backend == "numba" and not numba_available():
        raise ValueError("backend='numba' needs numba: pip install 'matbp-envs[fast]', or use backend='numpy'")
    return backend
