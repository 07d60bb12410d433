"""Choosing the simulation core."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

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
    expected = "core='numba' needs numba: pip install 'matbp-envs[fast]', or use core='numpy'"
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


ROOT = Path(__file__).resolve().parents[2]
BROKEN_NUMBA = 'raise ImportError("numba needs numpy < 1.0 (a version clash)")\n'


@pytest.fixture
def broken_numba(tmp_path):
    """Run Python code or ``matbp`` where numba is installed but fails on import."""
    (tmp_path / "numba").mkdir()
    (tmp_path / "numba" / "__init__.py").write_text(BROKEN_NUMBA)

    def run(*argv, core_env: str | None = None):
        env = {k: v for k, v in os.environ.items() if k != "MATBP_CORE"}
        env["PYTHONPATH"] = os.pathsep.join([str(tmp_path), str(ROOT)])
        if core_env is not None:
            env["MATBP_CORE"] = core_env
        return subprocess.run(
            [sys.executable, *argv], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
        )

    return run


CLI = ["-m", "matbp_envs.cli", "evaluate", "--policies", "matbp", "--seeds", "1", "--burn-in", "0"]


def test_a_broken_numba_asked_for_is_a_one_line_error(broken_numba):
    for argv, env in (([*CLI, "--core", "numba"], None), (CLI, "numba")):
        proc = broken_numba(*argv, "--n-agents", "6", "--horizon", "3", core_env=env)
        assert proc.returncode == 2 and proc.stdout == "", proc.stderr
        assert len(proc.stderr.splitlines()) == 1 and "version clash" in proc.stderr, proc.stderr
        assert "--core numpy" in proc.stderr


def test_a_broken_numba_falls_back_to_numpy_with_one_warning(broken_numba):
    # a job above SMALL_WORK agent-slots, which the default core would run compiled
    proc = broken_numba(*CLI, "--n-agents", "100000", "--horizon", "200")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.splitlines() == [proc.stderr.strip()] and proc.stderr.startswith("matbp: warning: ")
    assert "version clash" in proc.stderr and "numpy core" in proc.stderr
    code = """
import warnings
import gymnasium as gym
import matbp_envs
from matbp_envs.core.backend import CoreWarning, resolve_backend
from matbp_envs.envs import consensus_v0
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    env = gym.make("matbp/Scheduling-v0", n_agents=6)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    game = consensus_v0.parallel_env(n_agents=6)
    game.reset(seed=0)
    assert resolve_backend(None, 1 << 40) == "numpy"
    try:
        resolve_backend("numba")
    except ValueError as exc:
        print(exc)
print(env.unwrapped.model.core, game.model.core)
print(sum(issubclass(w.category, CoreWarning) for w in caught))
"""
    proc = broken_numba("-c", code)
    assert proc.returncode == 0, proc.stderr
    error, backends, warned = proc.stdout.splitlines()
    assert error.startswith("core='numba' cannot run") and "version clash" in error
    assert backends == "numpy numpy" and warned == "1"
