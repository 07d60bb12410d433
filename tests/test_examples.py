"""examples/: every script runs, on a tiny budget, as a newcomer would run it (a fresh process).

The budgets keep the file to seconds; the numpy core (MATBP_CORE=numpy) spares each process the
load of the compiled kernels (both cores give the same bits: tests/core).
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"

# every script with its tiny-budget arguments and the extra modules it needs
RUNS = {
    "scheduling_first_episode.py": (["--n-agents", "12", "--capacity", "3", "--horizon", "300"], ()),
    "consensus_first_episode.py": (["--n-agents", "30", "--horizon", "20"], ()),
    "evaluate_schedulers.py": (["--seeds", "3", "--horizon", "300", "--burn-in", "20"], ()),
    "render_frames.py": (["--out", "frames", "--slots", "3"], ("matplotlib",)),
    "train_ppo_scheduler.py": (
        ["--total-timesteps", "1024", "--eval-seeds", "2", "--eval-horizon", "100", "--out", "model"],
        ("stable_baselines3", "torch"),
    ),
}


def run(script: str, args: list[str], cwd: Path) -> str:
    env = {**os.environ, "MATBP_CORE": "numpy", "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, f"{script} {' '.join(args)}:\n{proc.stderr}"
    return proc.stdout


def rows(out: str) -> dict[str, tuple[float, float]]:
    """policy -> (mean cost, gap to LB in percent) of a printed table."""
    found = {}
    for line in out.splitlines():
        if m := re.match(r"(\S.*?)\s+([0-9.]+)\s+(?:[0-9.]+\s+)?([+-][0-9.]+)%$", line.strip()):
            found[m[1]] = (float(m[2]), float(m[3]))
    return found


def test_every_example_is_run_here():
    assert {p.name for p in EXAMPLES.glob("*.py")} == set(RUNS)


@pytest.mark.parametrize("script", sorted(RUNS))
def test_example_runs(script, tmp_path):
    args, needs = RUNS[script]
    for module in needs:
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{script} needs {module}")
    out = run(script, args, tmp_path)
    lb = re.search(r"lower bound LB = ([0-9.]+)", out)
    if script in ("scheduling_first_episode.py", "evaluate_schedulers.py"):
        table = rows(out)
        assert lb and {"whittle", "matbp"} <= set(table), out
        # LB bounds every feasible scheduler from below (up to the noise of a short run), and the
        # Whittle index is near it while random scores are far above
        assert table["whittle"][1] > -10 and table["whittle"][1] < 25, out
        if "random scores" in table:
            assert table["random scores"][1] > table["whittle"][1], out
    elif script == "consensus_first_episode.py":
        cost = float(re.search(r"cost per agent and slot ([0-9.]+)", out)[1])
        assert 0 < cost < 1e4, out  # the MFE controller keeps the population together
    elif script == "render_frames.py":
        for name in ("scheduling.png", "consensus.png"):
            png = tmp_path / "frames" / name
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    elif script == "train_ppo_scheduler.py":
        assert (tmp_path / "model.zip").exists() and (tmp_path / "model.json").exists()
        assert lb and "sb3:model.zip" in out, out
