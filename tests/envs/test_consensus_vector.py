"""ConsensusVectorEnv: K copies of consensus_v0 as one batch, bit for bit the K single envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from matbp_envs.envs import consensus_v0
from matbp_envs.envs.consensus_vector import ConsensusVectorEnv
from matbp_envs.model import make_network

N = 7
GAME_INFO_KEYS = (
    "cost",
    "sent",
    "delivered",
    "slot",
    "requests",
    "attempts",
    "deliveries",
    "saturated",
    "over_capacity",
)
NET = make_network(n_agents=N, capacity=2, erasure_prob=0.3)


def stacked(dicts, agents):
    """The copies' per-agent dicts as one array, copy by copy, agents in order."""
    return np.concatenate([np.stack([np.asarray(d[a]) for a in agents]) for d in dicts])


def info_column(infos, agents, key):
    return np.array([i[a][key] for i in infos for a in agents])


@pytest.mark.parametrize("k, horizon", [(1, 3), (3, 4)])
def test_the_vector_env_is_bit_for_bit_k_single_envs_across_autoresets(k, horizon):
    vec = ConsensusVectorEnv(k, network=NET, horizon=horizon)
    singles = [consensus_v0.parallel_env(network=NET, horizon=horizon) for _ in range(k)]
    agents = singles[0].possible_agents
    assert vec.num_envs == k * N and vec.single_observation_space == singles[0].observation_space(agents[0])
    obs, info = vec.reset(seed=5)
    first = [e.reset(seed=5 + j) for j, e in enumerate(singles)]
    assert np.array_equal(obs, stacked([o for o, _ in first], agents))
    for key in GAME_INFO_KEYS:
        assert np.array_equal(info[key], info_column([i for _, i in first], agents, key)), key
        assert info[f"_{key}"].all()
    rng = np.random.default_rng(0)
    for _ in range(3 * horizon):
        a = (3 * rng.normal(size=(k * N, 1))).astype(np.float32)
        obs, rewards, terminated, truncated, info = vec.step(a)
        outs = [e.step(dict(zip(e.agents, a[j * N : (j + 1) * N]))) for j, e in enumerate(singles)]
        assert np.array_equal(rewards, np.array([o[1][ag] for o in outs for ag in agents]))
        assert np.array_equal(truncated, np.array([o[3][ag] for o in outs for ag in agents]))
        assert not terminated.any()
        step_infos = [o[4] for o in outs]
        if truncated.all():  # same-step autoreset: the singles reset now
            final = stacked([o[0] for o in outs], agents)
            assert all(np.array_equal(info["final_obs"][i], final[i]) for i in range(k * N))
            for key in GAME_INFO_KEYS:
                assert np.array_equal(info["final_info"][key], info_column(step_infos, agents, key)), key
            resets = [e.reset() for e in singles]
            want_obs, want_infos = stacked([r[0] for r in resets], agents), [r[1] for r in resets]
            assert vec.episode_seeds == tuple(e.episode_seed for e in singles)
        else:
            assert not truncated.any() and "final_obs" not in info
            want_obs, want_infos = stacked([o[0] for o in outs], agents), step_infos
        assert np.array_equal(obs, want_obs)
        for key in GAME_INFO_KEYS:
            assert np.array_equal(info[key], info_column(want_infos, agents, key)), key


def test_seeds_per_copy_and_cost_is_minus_the_reward():
    vec = ConsensusVectorEnv(2, network=NET, horizon=5)
    vec.reset(seed=[3, 40])
    assert vec.episode_seeds == (3, 40)
    obs, rewards, _, _, info = vec.step(np.ones((2 * N, 1), np.float32))
    assert np.array_equal(info["cost"], -rewards) and (info["cost"] > 0).all()
    with pytest.raises(ValueError, match="num_copies = 2"):
        vec.reset(seed=[1, 2, 3])
    with pytest.raises(TypeError, match="seed"):
        vec.reset(seed=1.5)
    assert vec.episode_seeds == (3, 40)  # a refused reset changes nothing


def test_the_vector_env_refuses_like_the_single_envs():
    vec = ConsensusVectorEnv(2, network=NET)
    for call in (lambda: vec.step(np.zeros((2 * N, 1))), vec.render):
        with pytest.raises(gym.error.ResetNeeded, match="call reset"):
            call()
    vec.reset(seed=0)
    with pytest.warns(UserWarning, match="without specifying any render mode"):
        assert vec.render() is None
    with pytest.raises(ValueError, match="shape"):
        vec.step(np.zeros((N, 1)))
    with pytest.raises(ValueError, match="finite"):
        vec.step(np.full((2 * N, 1), np.nan))
    with pytest.raises(TypeError, match="real numbers"):
        vec.step(np.full((2 * N, 1), "1"))
    with pytest.raises(ValueError, match="render_mode must be None"):
        ConsensusVectorEnv(2, network=NET, render_mode="ansi")
    with pytest.raises(ValueError, match="num_copies"):
        ConsensusVectorEnv(0, network=NET)


def test_the_native_sb3_vec_env_equals_supersuits():
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("supersuit")
    from matbp_envs.integrations.sb3 import make_consensus_vec_env

    k, horizon = 3, 4
    ss, _ = make_consensus_vec_env(k, network=NET, horizon=horizon)
    native, normalization = make_consensus_vec_env(k, network=NET, horizon=horizon, native=True)
    assert native.num_envs == ss.num_envs == k * N
    assert native.observation_space == ss.observation_space and native.action_space == ss.action_space
    ss_obs, _ = ss.venv.venv.reset(seed=9)  # SuperSuit's copies reset with 9, 10, 11
    assert native.seed(9) == [9] * N + [10] * N + [11] * N
    assert np.array_equal(native.reset(), ss_obs)
    rng = np.random.default_rng(0)
    for _ in range(3 * horizon):
        a = rng.uniform(-1.2, 1.2, (k * N, 1)).astype(np.float32)
        x, y = ss.step(a), native.step(a)
        for got, want in zip(y[:2], x[:2]):
            assert got.dtype == want.dtype and np.array_equal(got, want)
        assert y[2].dtype == bool and np.array_equal(y[2], x[2])  # SuperSuit's are uint8
        for i in range(k * N):
            if x[2][i]:
                assert np.array_equal(y[3][i]["terminal_observation"], x[3][i]["terminal_observation"])
                assert y[3][i]["TimeLimit.truncated"] and y[3][i]["slot"] == horizon  # the final step's info
            else:
                assert y[3][i] | {"TimeLimit.truncated": False} == x[3][i] | {"TimeLimit.truncated": False}
    with pytest.raises(ValueError, match="num_cpus"):
        make_consensus_vec_env(2, network=NET, native=True, num_cpus=2)
