"""The vector normalisation wrapper of the scheduling env: an explicit normalisation and the reset
options reach the env (each expectation worked out from the raw vector env beside it)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import matbp_envs  # noqa: F401  (registers matbp/Scheduling-v0)
from matbp_envs.envs.scheduling_wrappers import NormalizeScheduling, NormalizeSchedulingVector, SchedulingNormalization
from matbp_envs.model import make_network

pytestmark = pytest.mark.envs

NET = make_network(n_agents=6, capacity=2, erasure_prob=0.3)
MAX_AGE = 40


def make_vec():
    return gym.make_vec(
        "matbp/Scheduling-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        network=NET,
        max_age=MAX_AGE,
        backend="numpy",
    )


def test_an_explicit_normalization_is_the_one_applied():
    norm = SchedulingNormalization(max_age=MAX_AGE, age_mode="linear", reward_mode="none")
    wrapped, raw = NormalizeSchedulingVector(make_vec(), normalization=norm), make_vec()
    assert wrapped.normalization == norm
    obs, _ = wrapped.reset(seed=5)
    raw_obs, _ = raw.reset(seed=5)
    actions = np.tile(np.linspace(-1, 1, NET.n_agents, dtype=np.float32), (2, 1))
    for _ in range(3):
        obs, rew, *_ = wrapped.step(actions)
        raw_obs, raw_rew, *_ = raw.step(actions)
    assert raw_obs[..., 0].max() > 0
    # linear ages: tau / max_age; the type columns and (reward_mode "none") the rewards unchanged
    np.testing.assert_array_equal(obs[..., 0], raw_obs[..., 0] / np.float32(MAX_AGE))
    np.testing.assert_array_equal(obs[..., 1:], raw_obs[..., 1:])
    np.testing.assert_array_equal(rew, raw_rew)


def test_reset_options_reach_the_env():
    wrapped = NormalizeSchedulingVector(make_vec(), normalization=SchedulingNormalization(max_age=MAX_AGE))
    wrapped.reset(seed=2)
    for _ in range(2):
        before, *_ = wrapped.step(np.zeros((2, NET.n_agents), np.float32))
    # after two slots of C = 2 deliveries at most among 6 agents, some agent of each sub-env is older than 0
    assert (before[:, :, 0].max(axis=1) > 0).all()
    obs, _ = wrapped.reset(options={"reset_mask": np.array([True, False])})
    assert (obs[0, :, 0] == 0).all()  # sub-env 0 reset: every AoI 0
    np.testing.assert_array_equal(obs[1], before[1])  # sub-env 1 left as it was


def test_observation_is_float32_whatever_comes_in():
    norm = SchedulingNormalization(max_age=9, age_mode="linear")
    out = norm.observation(np.array([[3, 1, 0], [9, 0, 1]], dtype=np.int64))
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, np.array([[3 / 9, 1, 0], [1, 0, 1]], np.float32))


def test_for_env_reads_a_sync_vector_env_of_one_env():
    vec = gym.vector.SyncVectorEnv(
        [lambda: gym.make("matbp/Scheduling-v0", network=NET, max_age=MAX_AGE, backend="numpy")]
    )
    norm = SchedulingNormalization.for_env(vec, reward_mode="none")
    assert (norm.max_age, norm.cost_scale) == (MAX_AGE, 1.0)


class NetworkOnly(gym.Env):
    """An env with a network but no AoI cap: not a scheduling env."""

    network = NET


def test_for_env_refuses_an_env_without_max_age():
    env = NetworkOnly()
    with pytest.raises(TypeError) as excinfo:
        SchedulingNormalization.for_env(env)
    assert str(excinfo.value) == (
        f"{env} is not a scheduling env (no network / max_age attributes); pass "
        "normalization=SchedulingNormalization(...) explicitly"
    )


def test_the_single_env_wrapper_passes_reset_options_on():
    env = NormalizeScheduling(gym.make("matbp/Scheduling-v0", network=NET, backend="numpy"), reward_mode="none")
    with pytest.raises(TypeError, match="^options must be a dict or None, got int$"):
        env.reset(options=5)
