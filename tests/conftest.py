"""Fixtures shared by the test folders, which mirror the package's layers."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from matbp_envs.theory.mfe import AssumptionWarning


@pytest.fixture
def quiet_assumption():
    """Silence the MFE solver's warning that the paper's contraction condition fails: it does on
    the paper preset, and the tests that use it check the solution, not the warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        yield


ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def run_script():
    """Run a script of the checkout (``train/...``, ``baselines/...``) as a user runs it, on this
    checkout's package: ``run_script("train/scheduling_ppo.py", "--help")`` -> CompletedProcess."""

    def run(*argv, timeout: float = 900):
        env = {**os.environ,
               "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
        return subprocess.run([sys.executable, *argv], cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=timeout)

    return run
