"""Smoke test of train/consensus_rllib.py: one RLlib PPO iteration on consensus_v0 (parameter sharing).

ray[rllib] pins gymnasium 1.2.2, so it lives in an environment of its own (see the script's
docstring); without it this file is skipped, unless MATBP_REQUIRE_RLLIB=1 (set by .ci/run in
that environment), where a missing ray fails the run instead.
"""

from __future__ import annotations

import importlib.util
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
    pytest.skip("ray[rllib] is not installed (pip install 'matbp-envs[rllib]' in its own environment: "
                "it pins gymnasium 1.2.2)", allow_module_level=True)

pytestmark = pytest.mark.rllib

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("consensus_rllib", ROOT / "train" / "consensus_rllib.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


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


def test_one_training_iteration():
    import ray

    mod = _script()
    parser = mod.build_parser()
    args = parser.parse_args(["--n-agents", "6", "--capacity-ratio", "0.5", "--horizon", "10",
                              "--iterations", "1", "--train-batch-size", "120", "--minibatch-size", "60",
                              "--num-epochs", "1", "--rollout-fragment-length", "10", "--num-cpus", "1"])
    mod.check_args(parser, args)
    try:
        summaries = mod.run(args)
    finally:
        ray.shutdown()
    assert len(summaries) == 1
    s = summaries[0]
    assert s["env_steps"] >= 20 and math.isfinite(s["episode_return_mean"]) and s["episode_return_mean"] < 0
