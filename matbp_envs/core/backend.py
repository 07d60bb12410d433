"""Which simulation core runs: the compiled (numba) kernels or the numpy reference.

Both give the same bits on the same seeds. The compiled core is the default when numba is
installed and works (the ``fast`` extra), and numpy otherwise: silently when numba is not
installed, with one :class:`CoreWarning` when it is but fails to import or compile; the
``MATBP_CORE`` environment variable (``numba`` or ``numpy``) changes the default. numba is
imported only when its core may run: to ask whether it works, then by the kernels.

A job that says how much work it is (the harness: runs x agents x slots) runs by default on the
numpy core when it is below :data:`SMALL_WORK` agent-slots and numba is not loaded yet: importing
numba and loading its cached kernels takes longer than the compiled core saves on such a job.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import warnings

from matbp_envs.model import check_choice

__all__ = ["BACKENDS", "SMALL_WORK", "CoreWarning", "numba_available", "default_backend", "resolve_backend"]

BACKENDS = ("numba", "numpy")
SMALL_WORK = 1 << 24  # agent-slots: about the numpy core's work in the time numba takes to load


class CoreWarning(RuntimeWarning):
    """numba is installed but cannot run: the numpy core runs instead."""


_NUMBA_PROBLEM: list[str | None] = []  # the answer of _numba_problem, once per process


def _numba_problem() -> str | None:
    """Why numba cannot run here (None if it can): it must import and compile a trivial kernel
    (an installed numba can fail both, e.g. built against another numpy)."""
    if not _NUMBA_PROBLEM:
        if importlib.util.find_spec("numba") is None:
            problem = "numba is not installed: pip install 'matbp-envs[fast]'"
        else:
            try:
                import numba

                if numba.njit(cache=False)(lambda x: x + 1)(1) != 2:
                    raise RuntimeError("a trivial kernel computed a wrong result")
                problem = None
            except Exception as exc:  # whatever numba raises, its core is out
                reason = " ".join(str(exc).split()) or type(exc).__name__
                problem = f"numba is installed but does not work ({type(exc).__name__}: {reason})"
        _NUMBA_PROBLEM.append(problem)
    return _NUMBA_PROBLEM[0]


def numba_available() -> bool:
    """Whether the compiled core can run: numba imports and compiles (asked once per process)."""
    return _numba_problem() is None


def _installed_but_broken() -> bool:
    """numba is installed yet cannot run: warn once (in one line) that numpy runs instead."""
    problem = _numba_problem()
    if problem is None or importlib.util.find_spec("numba") is None:
        return False
    if not _WARNED:
        _WARNED.append(True)
        warnings.warn(f"{problem}; running the numpy core", CoreWarning, stacklevel=4)
    return True


_WARNED: list[bool] = []


def default_backend(work: int | None = None) -> str:
    """``MATBP_CORE`` if set, else "numba" when numba works, else "numpy"; "numpy" too for a
    job of fewer than ``SMALL_WORK`` agent-slots (``work``) while numba is not loaded. An
    installed numba that does not work gives one :class:`CoreWarning`."""
    chosen = os.environ.get("MATBP_CORE")
    if chosen:
        return resolve_backend(check_choice("MATBP_CORE", chosen, BACKENDS))
    if importlib.util.find_spec("numba") is None:
        return "numpy"
    if work is not None and work < SMALL_WORK and "numba" not in sys.modules:
        return "numpy"  # before the probe, which imports numba
    if not numba_available():
        _installed_but_broken()
        return "numpy"
    return "numba"


def resolve_backend(core: str | None, work: int | None = None) -> str:
    """The simulation core ``core`` checked: "numba" or "numpy"; None: :func:`default_backend`
    (of ``work`` agent-slots, if given). ValueError for "numba" without numba installed."""
    if core is None:
        return default_backend(work)
    core = check_choice("core", core, BACKENDS)
    if core == "numba" and not numba_available():
        problem = _numba_problem()
        if problem is None or importlib.util.find_spec("numba") is None:
            raise ValueError("core='numba' needs numba: pip install 'matbp-envs[fast]', or use core='numpy'")
        raise ValueError(f"core='numba' cannot run: {problem}; use core='numpy'")
    return core
