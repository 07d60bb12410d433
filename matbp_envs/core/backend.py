"""Which simulation core runs: the compiled (numba) kernels or the numpy reference.

Both give the same bits on the same seeds. The compiled core is the default when numba is
installed (the ``fast`` extra), and numpy otherwise, silently; the ``MATBP_CORE`` environment
variable (``numba`` or ``numpy``) changes the default. numba is imported only when its core runs.

A job that says how much work it is (the harness: runs x agents x slots) runs by default on the
numpy core when it is below :data:`SMALL_WORK` agent-slots and numba is not loaded yet: importing
numba and loading its cached kernels takes longer than the compiled core saves on such a job.
"""

from __future__ import annotations

import importlib.util
import os
import sys

from matbp_envs.model import check_choice

__all__ = ["BACKENDS", "SMALL_WORK", "numba_available", "default_backend", "resolve_backend"]

BACKENDS = ("numba", "numpy")
SMALL_WORK = 1 << 24  # agent-slots: about the numpy core's work in the time numba takes to load


def numba_available() -> bool:
    return importlib.util.find_spec("numba") is not None


def default_backend(work: int | None = None) -> str:
    """``MATBP_CORE`` if set, else "numba" when numba is installed, else "numpy"; "numpy" too
    for a job of fewer than ``SMALL_WORK`` agent-slots (``work``) while numba is not loaded."""
    chosen = os.environ.get("MATBP_CORE")
    if chosen:
        return resolve_backend(check_choice("MATBP_CORE", chosen, BACKENDS))
    if not numba_available():
        return "numpy"
    if work is not None and work < SMALL_WORK and "numba" not in sys.modules:
        return "numpy"
    return "numba"


def resolve_backend(backend: str | None, work: int | None = None) -> str:
    """``backend`` checked: "numba" or "numpy"; None: :func:`default_backend` (of ``work``
    agent-slots, if given). ValueError for "numba" without numba installed."""
    if backend is None:
        return default_backend(work)
    backend = check_choice("backend", backend, BACKENDS)
    if backend == "numba" and not numba_available():
        raise ValueError("backend='numba' needs numba: pip install 'matbp-envs[fast]', or use backend='numpy'")
    return backend
