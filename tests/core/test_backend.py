"""Choosing the simulation core."""

from __future__ import annotations

import re
import sys

import pytest

from matbp_envs.core import backend as backend_module
from matbp_envs.core.backend import resolve_backend


def test_resolve_backend(monkeypatch):
    monkeypatch.delenv("MATBP_CORE", raising=False)
    assert resolve_backend("numpy") == "numpy"
    if backend_module.numba_available():
        assert resolve_backend("numba") == "numba" and resolve_backend(None) == "numba"
    monkeypatch.setattr(backend_module, "numba_available", lambda: False)  # as without numba installed
    assert resolve_backend("numpy") == "numpy" and resolve_backend(None) == "numpy"
    expected = "backend='numba' needs numba: pip install 'matbp-envs[fast]', or use backend='numpy'"
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
        resolve_backend("numba")


@pytest.mark.skipif(not backend_module.numba_available(), reason="needs numba")
def test_a_small_job_runs_compiled_once_numba_is_loaded(monkeypatch):
    import numba  # noqa: F401  (loaded: the compiled core costs no import any more)

    monkeypatch.delenv("MATBP_CORE", raising=False)
    assert backend_module.default_backend(1) == "numba"
    assert resolve_backend(None, backend_module.SMALL_WORK - 1) == "numba"
    monkeypatch.delitem(sys.modules, "numba")  # a process that has not loaded it: numpy for a small job
    assert resolve_backend(None, backend_module.SMALL_WORK - 1) == "numpy"
    assert resolve_backend(None, backend_module.SMALL_WORK) == "numba"
