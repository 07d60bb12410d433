"""Fixtures shared by the test folders, which mirror the package's layers."""

from __future__ import annotations

import os
import subprocess
import sys
import time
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
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
        return subprocess.run(
            [sys.executable, *argv], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
        )

    return run


def _state(pid: int) -> str | None:
    """The /proc state letter of a process (None once it is gone; "Z" for a zombie)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return None


@pytest.fixture
def processes():
    """Process helpers on /proc (Linux): ``children(pid)`` lists a process's children,
    ``wait_gone(pids, timeout)`` returns those still running after ``timeout`` seconds (zombies,
    which run nothing and only wait to be reaped, count as gone)."""
    if not os.path.isdir("/proc/self"):
        pytest.skip("needs /proc")

    class Processes:
        @staticmethod
        def children(pid: int) -> list[int]:
            out = []
            for entry in os.listdir("/proc"):
                if entry.isdigit():
                    try:
                        with open(f"/proc/{entry}/stat") as fh:
                            ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
                    except (OSError, IndexError, ValueError):
                        continue
                    if ppid == pid:
                        out.append(int(entry))
            return out

        @staticmethod
        def wait_gone(pids, timeout: float = 30.0) -> list[int]:
            deadline = time.monotonic() + timeout
            while True:
                alive = [p for p in pids if _state(p) not in (None, "Z", "X")]
                if not alive or time.monotonic() > deadline:
                    return alive
                time.sleep(0.05)

    return Processes()
