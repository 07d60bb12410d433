"""Smoke test of train/consensus_rllib.py: one RLlib PPO iteration on consensus_v0 (parameter sharing).

ray[rllib] pins gymnasium 1.2.2, so it lives in an environment of its own (see the script's
docstring); without it this file is skipped, unless MATBP_REQUIRE_RLLIB=1 (set by .ci/run in
that environment), where a missing ray fails the run instead.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

try:
    import ray.rllib  # noqa: F401
except ImportError:
    if os.environ.get("MATBP_REQUIRE_RLLIB") == "1":
        raise
    pytest.skip(
        "ray[rllib] is not installed (pip install 'matbp-envs[rllib]' in its own environment: it pins gymnasium 1.2.2)",
        allow_module_level=True,
    )

pytestmark = pytest.mark.rllib

ROOT = Path(__file__).resolve().parents[2]


def test_env_creator_is_importable_and_steps():
    from ray.rllib.env.multi_agent_env import MultiAgentEnv

    from matbp_envs.integrations.rllib import make_rllib_env

    env = make_rllib_env({"n_agents": 6, "capacity_ratio": 0.5, "horizon": 3})
    assert isinstance(env, MultiAgentEnv)
    obs, infos = env.reset(seed=0)
    assert set(obs) == {f"agent_{i}" for i in range(6)}
    for k in range(3):
        obs, rew, term, trunc, infos = env.step({a: np.zeros(1, np.float32) for a in obs})
        assert trunc["__all__"] == (k == 2) and not term["__all__"]
    assert all(np.isfinite(r) for r in rew.values())


def test_one_training_iteration(run_script):
    proc = run_script(
        "train/consensus_rllib.py",
        "--n-agents",
        "6",
        "--capacity-ratio",
        "0.5",
        "--horizon",
        "10",
        "--iterations",
        "1",
        "--train-batch-size",
        "120",
        "--minibatch-size",
        "60",
        "--num-epochs",
        "1",
        "--rollout-fragment-length",
        "10",
        "--num-cpus",
        "1",
        "--json",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summaries = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(summaries) == 1
    s = summaries[0]
    assert s["iteration"] == 1
    assert s["env_steps"] >= 20 and math.isfinite(s["episode_return_mean"]) and s["episode_return_mean"] < 0
    # the per-agent-slot figure is the episode return over N agents x horizon slots
    assert s["return_per_agent_slot"] == pytest.approx(s["episode_return_mean"] / (6 * 10), rel=1e-12)


def test_argument_errors_come_before_ray_starts(run_script):
    proc = run_script("train/consensus_rllib.py", "--minibatch-size", "10", "--train-batch-size", "5")
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip().endswith("--minibatch-size 10 exceeds --train-batch-size 5")
