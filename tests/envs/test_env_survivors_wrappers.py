"""The normalisation wrappers: an explicit normalisation is the one applied and recorded, reset
options reach the env, the spaces and the errors (each expectation worked out from the raw env
beside it or by hand)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector.utils import batch_space
from pettingzoo import ParallelEnv

import matbp_envs  # noqa: F401  (registers matbp/Scheduling-v0)
from matbp_envs.envs import consensus_v0
from matbp_envs.envs.consensus_vector import ConsensusVectorEnv
from matbp_envs.envs.consensus_wrappers import ConsensusNormalization, NormalizeConsensus, NormalizeConsensusVector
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
        core="numpy",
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
        [lambda: gym.make("matbp/Scheduling-v0", network=NET, max_age=MAX_AGE, core="numpy")]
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
    env = NormalizeScheduling(gym.make("matbp/Scheduling-v0", network=NET, core="numpy"), reward_mode="none")
    with pytest.raises(TypeError, match="^options must be a dict or None, got int$"):
        env.reset(options=5)


# -- the consensus game's vector wrapper: K = 2 copies of 6 agents, m = 1, so 12 sub-envs


def consensus_vec():
    return ConsensusVectorEnv(2, network=NET, horizon=4, core="numpy")


def test_consensus_vector_wrapper_refuses_another_env():
    with pytest.raises(TypeError) as excinfo:
        NormalizeConsensusVector(make_vec())
    assert str(excinfo.value) == "NormalizeConsensusVector wraps a ConsensusVectorEnv, got SchedulingVectorEnv"


def test_consensus_vector_wrapper_uses_and_records_the_normalization_given():
    vec = consensus_vec()
    norm = ConsensusNormalization.for_env(
        consensus_v0.parallel_env(network=NET, core="numpy"), z_scale=3.0, action_scale=2.0
    )
    wrapped = NormalizeConsensusVector(vec, normalization=norm)
    assert wrapped.normalization == norm
    assert ConsensusNormalization.from_dict(wrapped._saved_kwargs["normalization"]) == norm  # Gymnasium's record


def test_consensus_vector_wrapper_spaces_are_the_normalized_ones_batched():
    wrapped = NormalizeConsensusVector(consensus_vec())
    assert wrapped.num_envs == 12
    assert wrapped.observation_space == batch_space(wrapped.single_observation_space, 12)
    assert wrapped.action_space == batch_space(wrapped.single_action_space, 12)
    assert wrapped.action_space.shape == (12, 1) and wrapped.single_action_space != consensus_vec().single_action_space
    obs, _ = wrapped.reset(seed=0)
    assert wrapped.observation_space.contains(obs)


def test_consensus_vector_wrapper_checks_actions_and_reset_options():
    wrapped = NormalizeConsensusVector(consensus_vec())
    with pytest.raises(TypeError, match="^options must be a dict or None, got int$"):
        wrapped.reset(options=5)
    wrapped.reset(seed=0)
    with pytest.raises(ValueError) as excinfo:
        wrapped.step(np.zeros((12,), np.float32))
    assert str(excinfo.value) == "actions must have shape (12, 1), got (12,)"


def test_consensus_normalization_names_the_bad_field():
    base = dict(state_dim=1, control_dim=1, n_types=3, max_age=10)
    for field, value, message in [
        ("time_mode", "later", "time_mode must be one of ['decay', 'horizon', 'none'], got 'later'"),
        ("z_clip", 0.0, "z_clip must be in (0, inf], got 0"),
        ("action_scale", -1.0, "action_scale must be in (0, inf], got -1"),
    ]:
        with pytest.raises(ValueError) as excinfo:
            ConsensusNormalization(**base, **{field: value})
        assert str(excinfo.value) == message, field


def test_consensus_normalization_for_env_refuses_another_env():
    env = NetworkOnly()
    with pytest.raises(TypeError) as excinfo:
        ConsensusNormalization.for_env(env)
    assert str(excinfo.value) == (
        f"{env} is not a consensus env (no network / max_age / n / m attributes); "
        "pass normalization=ConsensusNormalization(...) explicitly"
    )


def test_consensus_normalization_spaces():
    norm = ConsensusNormalization(state_dim=2, control_dim=2, n_types=2, max_age=10, z_clip=None)
    assert norm.action_space() == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    # without a clip, Z is bounded by the env's z_max (default 1e5) over z_scale (10)
    space = norm.observation_space()
    np.testing.assert_array_equal(space.high, np.array([1e4, 1e4, 1, 1, 1, 1], np.float32))
    np.testing.assert_array_equal(space.low, np.array([-1e4, -1e4, 0, 0, 0, 0], np.float32))


def test_consensus_normalization_observation_is_a_new_float32_array():
    norm = ConsensusNormalization(state_dim=1, control_dim=1, n_types=1, max_age=9, age_mode="linear", time_mode="none")
    raw = np.array([[25.0, 3.0, 0.5, 1.0]], np.float32)  # Z, AoI, k / horizon, one-hot
    out = norm.observation(raw, horizon=4)
    np.testing.assert_array_equal(raw, [[25.0, 3.0, 0.5, 1.0]])  # the input is left alone
    np.testing.assert_array_equal(out, np.array([[2.5, 3 / 9, 0.0, 1.0]], np.float32))  # Z / 10, tau / 9
    out64 = norm.observation(raw.astype(np.float64), horizon=4)
    assert out64.dtype == np.float32 and np.array_equal(out64, out)


class Bare(ParallelEnv):
    """A PettingZoo parallel env that is not the game."""

    metadata = {}
    possible_agents = ["a"]


def test_normalize_consensus_refuses_another_parallel_env():
    with pytest.raises(TypeError) as excinfo:
        NormalizeConsensus(Bare())
    assert str(excinfo.value) == "NormalizeConsensus wraps a consensus_v0 env, got Bare"
