"""save_policy: a model trained as the docs show, saved in one call, evaluated by the CLI."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import matbp_envs  # noqa: F401 (registers the env)
from matbp_envs.envs.scheduling_wrappers import NormalizeScheduling
from matbp_envs.integrations.artifacts import read_artifact, save_policy
from matbp_envs.model import make_network

pytestmark = pytest.mark.skipif(
    not all(importlib.util.find_spec(m) for m in ("stable_baselines3", "torch", "supersuit")),
    reason="needs the train extra",
)

NET = make_network(n_agents=10, capacity_ratio=0.25, erasure_prob=0.2)


def tiny_ppo(env):
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu")
    return model.learn(32)


def test_a_scheduling_model_saved_with_save_policy_is_evaluated_by_the_cli(tmp_path):
    env = NormalizeScheduling(gym.make("matbp/Scheduling-v0", network=NET, horizon=40))
    model = tiny_ppo(env)
    side = save_policy(model, env, tmp_path / "mine")
    assert side == tmp_path / "mine.json" and (tmp_path / "mine.zip").is_file()
    meta = read_artifact(tmp_path / "mine.zip", "scheduling")
    assert meta["algorithm"] == "PPO" and meta["env"] == {"horizon": 40, "max_age": env.unwrapped.max_age}
    assert meta["normalization"] == env.normalization.as_dict()
    assert meta["network"]["counts"] == list(NET.counts) and meta["network"]["capacity"] == NET.capacity
    cmd = [sys.executable, "-m", "matbp_envs.cli", "evaluate", "--n-agents", "10", "--seeds", "2", "--horizon", "50"]
    cmd += ["--policies", f"whittle,sb3:{tmp_path / 'mine.zip'}", "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    rows = json.loads(out.stdout)
    text = json.dumps(rows)
    assert "mine.zip" in text and "whittle" in text


def test_save_policy_reads_the_env_off_the_model_and_through_sb3_wrappers(tmp_path):
    from matbp_envs.integrations.sb3 import make_scheduling_vec_env

    venv, norm = make_scheduling_vec_env(num_envs=2, seed=1, network=NET, horizon=20)
    model = tiny_ppo(venv)
    save_policy(model, None, tmp_path / "v.zip")  # model.get_env(): SB3's wrapper over the adapter
    meta = read_artifact(tmp_path / "v.zip")
    assert meta["env"]["horizon"] == 20 and meta["normalization"] == norm.as_dict()


def test_a_consensus_controller_saved_with_save_policy_loads(tmp_path):
    from matbp_envs.integrations.sb3 import make_consensus_vec_env
    from matbp_envs.policies.controllers import make_controller

    net = make_network(n_agents=6, capacity_ratio=0.5, erasure_prob=0.2)
    venv, norm = make_consensus_vec_env(1, seed=0, network=net, horizon=8)
    model = tiny_ppo(venv)
    save_policy(model, venv, tmp_path / "c")
    meta = read_artifact(tmp_path / "c.zip", "consensus")
    assert meta["env"]["horizon"] == 8 and meta["env"]["scheduler"] == "matbp" and meta["env"]["z_prior"] == "mean"
    controller = make_controller(f"sb3:{tmp_path / 'c.zip'}", net, 8)
    u = controller.control(np.zeros((1, 6, 1)), np.zeros((1, 6), dtype=np.int64), 0)
    assert u.shape == (1, 6, 1) and np.all(np.isfinite(u))
    venv.close()


def test_save_policy_refuses_what_it_cannot_describe(tmp_path):
    from matbp_envs import consensus_v0

    with pytest.raises(TypeError, match="model must be a stable-baselines3 model"):
        save_policy(object(), None, tmp_path / "x")
    model = tiny_ppo(gym.make("matbp/Scheduling-v0", network=NET, horizon=10))
    with pytest.raises(TypeError, match="env must be the env the model was trained on .* got CartPoleEnv"):
        save_policy(model, gym.make("CartPole-v1").unwrapped, tmp_path / "x")
    with pytest.raises(ValueError, match="behind NormalizeConsensus"):
        save_policy(model, consensus_v0.parallel_env(n_agents=6), tmp_path / "x")
    assert not (tmp_path / "x.zip").exists()


def test_the_missing_sidecar_error_names_save_policy(tmp_path):
    (tmp_path / "m.zip").write_bytes(b"")
    with pytest.raises(ValueError, match=r"save_policy\(model, env, path\)"):
        read_artifact(tmp_path / "m.zip")
