"""Smoke test of an installed matbp-envs (CI runs it in a fresh venv holding the wheel only).

Checks that the package imports from the venv, not from a clone, and that what ships with it
works there: the version in its metadata, both envs, the shipped presets (``--preset`` and the
preset's file given as ``--types``), a types file of the user's own, the frozen benchmark suite
(``--quick`` and ``--verify``), and the sdist's contents
(its path is the first argument, if given).
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import subprocess
import sys
import tarfile
import tempfile
from importlib import resources
from pathlib import Path

import gymnasium as gym
import numpy as np

import matbp_envs
from matbp_envs import consensus_v0


def matbp(*argv: str) -> str:
    """Run the installed ``matbp`` script; its stdout (a failure shows its stderr)."""
    script = Path(sys.executable).with_name("matbp")
    done = subprocess.run([str(script), *argv], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"matbp {' '.join(argv)}: exit {done.returncode}\n{done.stderr}"
    return done.stdout


def main() -> None:
    where = Path(matbp_envs.__file__).resolve()
    assert "site-packages" in where.parts, f"matbp_envs imported from {where}, not from the venv"
    assert importlib.metadata.version("matbp-envs") == matbp_envs.__version__
    print(f"matbp-envs {matbp_envs.__version__} from {where.parent}")

    env = gym.make("matbp/Scheduling-v0", n_agents=20, capacity=5, horizon=10)
    obs, _ = env.reset(seed=0)
    for _ in range(10):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert truncated and np.isfinite(reward) and obs.shape == (20, 4)

    game = consensus_v0.parallel_env(n_agents=12, capacity=3, horizon=5)
    observations, _ = game.reset(seed=0)
    while game.agents:
        observations, rewards, *_ = game.step({a: game.action_space(a).sample() for a in game.agents})
    assert all(np.isfinite(r) for r in rewards.values())

    presets = sorted(p.name for p in resources.files("matbp_envs.model").joinpath("presets").iterdir())
    assert "paper.toml" in presets, presets
    paper = resources.files("matbp_envs.model").joinpath("presets", "paper.toml")
    with resources.as_file(paper) as path:
        from_file = matbp("bound", "--types", str(path), "--n-agents", "30").splitlines()
        # the same bound and table; the first line names the file's p per type
        assert from_file[1:] == matbp("bound", "--n-agents", "30").splitlines()[1:], from_file
    with tempfile.TemporaryDirectory() as tmp:
        own = Path(tmp, "two.toml")
        own.write_text('[[types]]\nname = "near"\nA = 0.9\ncount = 6\n\n[[types]]\nname = "far"\nA = 1.1\ncount = 4\n')
        out = json.loads(
            matbp("evaluate", "--types", str(own), "--capacity", "3", "--seeds", "2", "--horizon", "50", "--json")
        )
        assert out["network"].startswith("N=10") and "near" in out["network"], out["network"]
        assert all(math.isfinite(r["mean_cost"]) for r in out["results"])
    print(f"presets {presets}; bound, evaluate and a types file of two types ran")

    with tempfile.TemporaryDirectory() as tmp:  # the frozen suite ships as package data
        results = Path(tmp, "quick.json")
        matbp("benchmark", "matbp-bench-v1", "--policy", "whittle", "--quick", "--out", str(results))
        assert json.loads(results.read_text())["suite"] == "matbp-bench-v1"
        matbp("benchmark", "--verify", str(results), "--samples", "1")
    print("the frozen benchmark suite ran and verified from the installed package")

    if len(sys.argv) > 1:
        with tarfile.open(sys.argv[1]) as sdist:
            names = {Path(*Path(n).parts[1:]).as_posix() for n in sdist.getnames()}
        for needed in (
            "pyproject.toml",
            "README.md",
            "LICENSE",
            "CHANGELOG.md",
            "CITATION.cff",
            "matbp_envs/model/presets/paper.toml",
            "matbp_envs/cli/main.py",
        ):
            assert needed in names, f"the sdist lacks {needed}"
        print(f"sdist: {len(names)} entries, the changelog, citation and presets among them")


if __name__ == "__main__":
    main()
