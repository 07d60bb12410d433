"""The scheduling wrappers against the raw env and the transforms computed by hand."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from matbp_envs.envs.scheduling_v0 import SchedulingEnv
from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
from matbp_envs.envs.scheduling_wrappers import (
    MultiBinaryRequests,
    NormalizeScheduling,
    NormalizeSchedulingVector,
    SchedulingNormalization,
)
from matbp_envs.model import make_network

pytestmark = pytest.mark.envs

NET = make_network(n_agents=6, capacity=2, erasure_prob=0.3)
MAX_AGE = 12


def g(x, knee):
    return x if knee is None or x <= knee else knee * (1.0 + math.log(x / knee))


def hand_obs(raw, age_mode):
    out = np.array(raw, dtype=np.float64)
    tau = np.minimum(out[..., 0], MAX_AGE)
    out[..., 0] = {"log": np.log1p(tau) / math.log1p(MAX_AGE), "linear": tau / MAX_AGE, "none": out[..., 0]}[age_mode]
    return out


def hand_reward(r, mode, scale, knee):
    x = -r / scale
    return {"linear": -g(x, knee), "log": -math.log1p(x), "none": r}[mode]


OPTIONS = [
    dict(age_mode="log", reward_mode="linear", cost_scale=7.0, knee=3.0),
    dict(age_mode="linear", reward_mode="log", cost_scale=0.5, knee=None),
    dict(age_mode="none", reward_mode="none", cost_scale=2.0, knee=1.0),
]


@pytest.mark.parametrize("opts", OPTIONS, ids=lambda o: f"{o['age_mode']}-{o['reward_mode']}")
def test_normalized_episode_is_the_raw_episode_through_the_transforms(opts):
    wrapped = NormalizeScheduling(SchedulingEnv(network=NET, horizon=30, max_age=MAX_AGE), **opts)
    raw = SchedulingEnv(network=NET, horizon=30, max_age=MAX_AGE)
    obs, info = wrapped.reset(seed=4)
    raw_obs, raw_info = raw.reset(seed=4)
    assert info == raw_info
    rng = np.random.default_rng(0)
    for t in range(30):
        assert obs.dtype == np.float32 and obs in wrapped.observation_space, t
        np.testing.assert_allclose(obs, hand_obs(raw_obs, opts["age_mode"]), rtol=1e-6, err_msg=str(t))
        a = rng.choice(np.array([-1.0, 0.3, 1.0], np.float32), NET.n_agents)
        obs, r, term, trunc, info = wrapped.step(a)
        raw_obs, raw_r, raw_term, raw_trunc, raw_info = raw.step(a)
        assert (term, trunc) == (raw_term, raw_trunc) and info == raw_info
        assert isinstance(r, float)
        assert r == pytest.approx(hand_reward(raw_r, opts["reward_mode"], opts["cost_scale"], opts["knee"]), rel=1e-12)
    assert trunc


def test_observation_spaces():
    env = SchedulingEnv(network=NET, max_age=MAX_AGE)
    for mode in ("log", "linear"):
        wrapped = NormalizeScheduling(env, age_mode=mode, cost_scale=1.0)
        assert wrapped.observation_space == spaces.Box(0.0, 1.0, (NET.n_agents, 1 + NET.n_types), np.float32)
    assert NormalizeScheduling(env, age_mode="none", cost_scale=1.0).observation_space is env.observation_space
    assert NormalizeScheduling(env, age_mode="none", cost_scale=1.0).action_space == env.action_space


def test_for_env_reads_the_network_off_every_kind_of_scheduling_env():
    single = SchedulingEnv(network=NET, max_age=MAX_AGE)
    expected = SchedulingNormalization(max_age=MAX_AGE, cost_scale=3.0)
    for env in (
        single,
        gym.wrappers.TimeLimit(single, 5),
        SchedulingVectorEnv(num_envs=2, network=NET, max_age=MAX_AGE),
        SyncVectorEnv([lambda: SchedulingEnv(network=NET, max_age=MAX_AGE)] * 2),
    ):
        assert SchedulingNormalization.for_env(env, cost_scale=3.0) == expected, env
    # "none" needs no scale: 1, not the bound
    assert SchedulingNormalization.for_env(single, reward_mode="none").cost_scale == 1.0
    with pytest.raises(TypeError, match="not a scheduling env"):
        SchedulingNormalization.for_env(gym.make("CartPole-v1"))


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP])
def test_vector_wrapper_is_the_raw_vector_env_through_the_transforms(mode):
    opts = dict(age_mode="log", reward_mode="linear", cost_scale=5.0, knee=2.0)
    k = 3
    make = dict(num_envs=k, network=NET, horizon=3, max_age=MAX_AGE, autoreset_mode=mode)
    wrapped = NormalizeSchedulingVector(SchedulingVectorEnv(**make), **opts)
    raw = SchedulingVectorEnv(**make)
    assert wrapped.single_observation_space == spaces.Box(0.0, 1.0, (NET.n_agents, 1 + NET.n_types), np.float32)
    assert wrapped.observation_space == spaces.Box(0.0, 1.0, (k, NET.n_agents, 1 + NET.n_types), np.float32)
    obs, _ = wrapped.reset(seed=2)
    raw_obs, _ = raw.reset(seed=2)
    np.testing.assert_allclose(obs, hand_obs(raw_obs, "log"), rtol=1e-6)
    rng = np.random.default_rng(1)
    finals = 0
    for t in range(8):
        a = rng.choice(np.array([-1.0, 1.0], np.float32), (k, NET.n_agents))
        obs, r, term, trunc, info = wrapped.step(a)
        raw_obs, raw_r, _, raw_trunc, raw_info = raw.step(a)
        np.testing.assert_allclose(obs, hand_obs(raw_obs, "log"), rtol=1e-6, err_msg=str(t))
        np.testing.assert_array_equal(trunc, raw_trunc)
        for j in range(k):
            assert r[j] == pytest.approx(hand_reward(raw_r[j], "linear", 5.0, 2.0), rel=1e-12, abs=0.0), (t, j)
        if "final_obs" in raw_info:
            finals += 1
            assert info["_final_obs"].tolist() == raw_info["_final_obs"].tolist()
            for j in range(k):
                if raw_info["_final_obs"][j]:
                    np.testing.assert_allclose(
                        info["final_obs"][j], hand_obs(raw_info["final_obs"][j], "log"), rtol=1e-6
                    )
                    assert info["final_obs"][j].dtype == np.float32
                else:
                    assert info["final_obs"][j] is None
            np.testing.assert_array_equal(info["final_info"]["cost"], raw_info["final_info"]["cost"])
    assert finals == (2 if mode is AutoresetMode.SAME_STEP else 0)


def test_vector_wrapper_leaves_a_same_step_info_without_final_obs_alone():
    vec = NormalizeSchedulingVector(
        SchedulingVectorEnv(num_envs=2, network=NET, horizon=5, autoreset_mode="SameStep"), cost_scale=1.0
    )
    vec.reset(seed=0)
    _, _, _, _, info = vec.step(np.ones((2, NET.n_agents), np.float32))
    assert "final_obs" not in info and set(info) >= {"cost", "_cost", "slot"}


def test_multibinary_requests_are_scores_one_and_minus_one():
    env = MultiBinaryRequests(SchedulingEnv(network=NET))
    assert env.action_space == spaces.MultiBinary(NET.n_agents)
    out = env.action(np.array([1, 0, 0, 1, 1, 0]))
    assert out.dtype == np.float32 and out.tolist() == [1.0, -1.0, -1.0, 1.0, 1.0, -1.0]
    assert env.action([True, False, False, False, False, True]).tolist() == [1, -1, -1, -1, -1, 1]
    with pytest.raises(ValueError, match=r"action must have shape \(6,\), got \(5,\)"):
        env.action(np.ones(5))
    with pytest.raises(ValueError, match="^MultiBinary action must contain only 0 and 1$"):
        env.action(np.array([1, 0, 2, 0, 0, 0]))
    with pytest.raises(ValueError, match="only 0 and 1"):
        env.action(np.array([1, 0, 0.5, 0, 0, 0]))
