"""``NormalizeConsensus`` against the raw env and the transforms computed by hand.

The wrapped env and a raw env reset with the same seed run the same game: the raw env gets
U = clip(a, -1, 1) * action_scale[type], and the wrapped observations, rewards and infos must be
the raw ones put through the documented transforms, written out here in float64.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from gymnasium import spaces

from matbp_envs.envs import consensus_v0
from matbp_envs.envs.consensus_wrappers import ConsensusNormalization, NormalizeConsensus
from matbp_envs.envs.scheduling_v0 import SchedulingEnv
from matbp_envs.model import make_network

pytestmark = pytest.mark.envs

NET = make_network(n_agents=9, capacity=3, erasure_prob=0.3)  # the paper's three types, three agents each


def g(x: float, knee: float | None) -> float:
    return x if knee is None or x <= knee else knee * (1.0 + math.log(x / knee))


def expected_obs(raw: np.ndarray, n: int, horizon: int, max_age: int, opts: dict) -> np.ndarray:
    """The documented observation transform of one raw observation, in float64."""
    out = raw.astype(np.float64).copy()
    z = out[:n] / opts["z_scale"]
    if opts["z_clip"] is not None:
        z = np.clip(z, -opts["z_clip"], opts["z_clip"])
    out[:n] = z
    tau = min(out[n], max_age)
    out[n] = {"log": math.log1p(tau) / math.log1p(max_age), "linear": tau / max_age, "none": out[n]}[opts["age_mode"]]
    k = round(raw[n + 1] * horizon)
    out[n + 1] = {"decay": math.exp(-k / opts["time_scale"]), "horizon": k / horizon, "none": 0.0}[opts["time_mode"]]
    return out


def expected_reward(raw_reward: float, opts: dict) -> float:
    x = -raw_reward / opts["cost_scale"]
    return {"linear": -g(x, opts["knee"]), "log": -math.log1p(x), "none": raw_reward}[opts["reward_mode"]]


CASES = [
    dict(
        age_mode="log", reward_mode="linear", cost_scale=100.0, knee=100.0, z_scale=10.0, z_clip=10.0,
        time_mode="decay", time_scale=10.0, action_scale=(100.0,),
    ),
    dict(
        age_mode="linear", reward_mode="linear", cost_scale=0.5, knee=2.0, z_scale=0.25, z_clip=3.0,
        time_mode="horizon", time_scale=3.0, action_scale=(2.0, 0.5, 7.0),
    ),
    dict(
        age_mode="none", reward_mode="log", cost_scale=3.0, knee=None, z_scale=2.0, z_clip=None,
        time_mode="none", time_scale=1.0, action_scale=(4.0,),
    ),
    dict(
        age_mode="log", reward_mode="none", cost_scale=1.0, knee=1.0, z_scale=1.0, z_clip=0.5,
        time_mode="decay", time_scale=2.5, action_scale=(0.3, 1.0, 30.0),
    ),
]  # fmt: skip


@pytest.mark.parametrize("opts", CASES, ids=lambda o: f"{o['age_mode']}-{o['reward_mode']}-{o['time_mode']}")
def test_wrapped_episode_is_the_raw_episode_through_the_transforms(opts):
    horizon, seed, max_age = 6, 11, 5
    kw = dict(network=NET, horizon=horizon, max_age=max_age, x0_std=3.0)
    wrapped = NormalizeConsensus(consensus_v0.parallel_env(**kw), **opts)
    raw = consensus_v0.parallel_env(**kw)
    norm = wrapped.normalization
    assert norm.max_age == max_age and (norm.state_dim, norm.control_dim, norm.n_types) == (1, 1, 3)
    n, type_index = raw.n, np.asarray(NET.type_index)
    scales = np.broadcast_to(np.array(opts["action_scale"]), (NET.n_types,))
    obs, infos = wrapped.reset(seed=seed)
    raw_obs, raw_infos = raw.reset(seed=seed)
    assert wrapped.agents == raw.agents == raw.possible_agents and infos == raw_infos
    rng = np.random.default_rng(2)
    for k in range(horizon + 1):
        for a in raw.agents:
            assert obs[a].dtype == np.float32, a
            np.testing.assert_allclose(
                obs[a], expected_obs(raw_obs[a], n, horizon, max_age, opts), rtol=2e-6, atol=1e-7, err_msg=f"{a} {k}"
            )
            assert obs[a] in wrapped.observation_space(a), (a, obs[a])
        if k == horizon:
            break
        actions = {a: rng.uniform(-2.0, 2.0, 1).astype(np.float32) for a in wrapped.agents}
        raw_actions = {
            a: np.clip(actions[a].astype(np.float64), -1.0, 1.0) * scales[type_index[i]]
            for i, a in enumerate(raw.agents)
        }
        obs, rew, term, trunc, infos = wrapped.step(actions)
        raw_obs, raw_rew, raw_term, raw_trunc, raw_infos = raw.step(raw_actions)
        assert term == raw_term and trunc == raw_trunc
        assert set(rew) == set(raw_rew)
        for a in raw_rew:
            assert rew[a] == pytest.approx(expected_reward(raw_rew[a], opts), rel=1e-12, abs=1e-300), a
            assert infos[a]["cost"] == -raw_rew[a]
            last = k + 1 == horizon
            assert infos[a].get("TimeLimit.truncated", False) is last, (a, k)
            assert {key: v for key, v in infos[a].items() if key not in ("cost", "TimeLimit.truncated")} == {
                key: v for key, v in raw_infos[a].items() if key not in ("cost", "TimeLimit.truncated")
            }
    assert wrapped.agents == [] and trunc == dict.fromkeys(raw.possible_agents, True)


@pytest.mark.parametrize(
    "opts, z_bound, age_high",
    [
        (dict(), 10.0, 1.0),  # z_clip 10 < z_max / z_scale
        (dict(z_clip=None, z_scale=4.0), 1e5 / 4.0, 1.0),
        (dict(z_clip=1e9, z_scale=1e3), 1e5 / 1e3, 1.0),  # the env's bound binds below the clip
        (dict(age_mode="none", z_clip=2.5), 2.5, 7.0),
        (dict(age_mode="linear"), 10.0, 1.0),
    ],
)
def test_observation_and_action_spaces(opts, z_bound, age_high):
    env = NormalizeConsensus(consensus_v0.parallel_env(network=NET, max_age=7, horizon=4), **opts)
    space = env.observation_space("agent_3")
    dim = 1 + 2 + NET.n_types
    low, high = np.zeros(dim, np.float32), np.ones(dim, np.float32)
    low[0], high[0], high[1] = -z_bound, z_bound, age_high
    assert space == spaces.Box(low, high, dtype=np.float32)
    assert env.action_space("agent_0") == spaces.Box(-1.0, 1.0, (1,), np.float32)
    assert env.observation_spaces.keys() == set(env.possible_agents) == env.action_spaces.keys()
    assert env.normalization.obs_dim == dim


def test_agent_scale_and_action_by_hand():
    norm = ConsensusNormalization(state_dim=1, control_dim=2, n_types=3, max_age=9, action_scale=(2.0, 3.0, 5.0))
    types = np.array([2, 0, 1, 2])
    np.testing.assert_array_equal(norm.agent_scale(types), [5.0, 2.0, 3.0, 5.0])
    a = np.array([[0.5, -3.0], [1.5, 0.25], [-0.5, np.nan], [np.inf, -np.inf]], np.float32)
    U = norm.action(a, types)
    assert U.dtype == np.float64
    np.testing.assert_array_equal(U, [[2.5, -5.0], [2.0, 0.5], [-1.5, np.nan], [5.0, -5.0]])
    one = ConsensusNormalization(state_dim=1, control_dim=1, n_types=3, max_age=9, action_scale=4.0)
    assert one.action_scale == (4.0,)
    np.testing.assert_array_equal(one.agent_scale(types), [4.0] * 4)
    assert one.agent_scale(types).dtype == np.float64


@pytest.mark.parametrize(
    "bad, error, match",
    [
        (dict(state_dim=0), ValueError, "state_dim"),
        (dict(control_dim=0), ValueError, "control_dim"),
        (dict(n_types=0), ValueError, "n_types"),
        (dict(time_mode="slot"), ValueError, "time_mode"),
        (dict(z_scale=0.0), ValueError, "z_scale"),
        (dict(time_scale=-1.0), ValueError, "time_scale"),
        (dict(z_clip=0.0), ValueError, "z_clip"),
        (dict(action_scale=(1.0, 2.0)), ValueError, r"one number or one per type \(3\), got 2 values"),
        (dict(action_scale=(1.0, 0.0, 1.0)), ValueError, "action_scale"),
        (dict(age_mode="sqrt"), ValueError, "age_mode"),
    ],
)
def test_consensus_normalization_checks_its_fields(bad, error, match):
    base = dict(state_dim=1, control_dim=1, n_types=3, max_age=9)
    with pytest.raises(error, match=match):
        ConsensusNormalization(**{**base, **bad})


def test_fields_are_normalised_to_floats_and_tuples():
    norm = ConsensusNormalization(
        state_dim=2, control_dim=1, n_types=2, max_age=9, z_scale=3, time_scale=4, z_clip=5, action_scale=[1, 2]
    )
    assert norm.action_scale == (1.0, 2.0) and all(type(s) is float for s in norm.action_scale)
    assert type(norm.z_scale) is float and type(norm.time_scale) is float and type(norm.z_clip) is float
    assert norm.as_dict()["action_scale"] == [1.0, 2.0]


def test_the_wrapper_refuses_other_envs_and_a_mismatched_normalization():
    with pytest.raises(TypeError, match="parallel env, got SchedulingEnv"):
        NormalizeConsensus(SchedulingEnv(network=NET))
    with pytest.raises(TypeError, match="not a consensus env"):
        ConsensusNormalization.for_env(SchedulingEnv(network=NET))
    env = consensus_v0.parallel_env(network=NET)
    other = ConsensusNormalization(state_dim=2, control_dim=1, n_types=3, max_age=9)
    with pytest.raises(ValueError, match=r"\(n, m, n_types\) = \(2, 1, 3\), the env has \(1, 1, 3\)"):
        NormalizeConsensus(env, other)
    again = NormalizeConsensus(env, NormalizeConsensus(env).normalization.as_dict())
    assert again.normalization == ConsensusNormalization.for_env(env)


def test_the_wrapper_passes_the_envs_attributes_and_bad_actions_through():
    env = NormalizeConsensus(consensus_v0.parallel_env(network=NET, render_mode="ansi", horizon=3))
    assert env.render_mode == "ansi" and env.metadata is env.env.metadata
    assert env.possible_agents == [f"agent_{i}" for i in range(NET.n_agents)]
    with pytest.raises(TypeError, match="^options must be a dict or None, got str$"):  # the env checks them
        env.reset(seed=0, options="fast")
    obs, _ = env.reset(seed=0, options={})
    assert env.agents == env.possible_agents and list(obs) == env.agents
    with pytest.raises(ValueError, match="one entry per live agent"):
        env.step({"agent_0": np.zeros(1)})
    with pytest.raises(ValueError, match=r"every action must have shape \(1,\)"):
        env.step({a: np.zeros(2) for a in env.agents})
    with pytest.raises(ValueError, match="numeric array"):
        env.step({a: "x" for a in env.agents})
    with pytest.raises(ValueError, match="dict"):
        env.step([0.0] * NET.n_agents)
    # nothing changed: the first step is still slot 1
    _, _, _, _, infos = env.step({a: np.zeros(1, np.float32) for a in env.agents})
    assert infos["agent_0"]["slot"] == 1


def test_the_aec_env_is_shown_as_the_game_behind_its_checks():
    assert str(consensus_v0.env(network=NET)) == str(consensus_v0.raw_env(network=NET)) == "consensus_v0"


@pytest.mark.parametrize("bad", [np.full((1, 1), 0.5 + 0.5j), np.ones((1, 1), bool), np.array([["0.5"]])])
def test_the_action_transform_refuses_what_is_not_real(bad):
    from matbp_envs.envs.consensus_wrappers import ConsensusNormalization

    norm = ConsensusNormalization(state_dim=1, control_dim=1, n_types=1, max_age=10)
    with pytest.raises(TypeError, match=f"actions must be real numbers, got an array of dtype {bad.dtype}"):
        norm.action(bad, np.zeros(1, np.int64))
    # integers and floats of any width act as the same float64 values
    want = norm.action(np.full((1, 1), 0.5), np.zeros(1, np.int64))
    assert norm.action(np.full((1, 1), 0.5, np.float32), np.zeros(1, np.int64)).tolist() == want.tolist()
    assert norm.action(np.ones((1, 1), np.int8), np.zeros(1, np.int64)).tolist() == [[100.0]]


@pytest.mark.parametrize("bad", [0.5 + 0.5j, True])
def test_the_wrapped_game_refuses_actions_that_are_not_real_and_changes_nothing(bad):
    from matbp_envs.envs import consensus_v0
    from matbp_envs.envs.consensus_wrappers import NormalizeConsensus
    from matbp_envs.model import make_network

    env = NormalizeConsensus(consensus_v0.parallel_env(network=make_network(n_agents=6, capacity=2), horizon=4))
    env.reset(seed=0)
    before = env.unwrapped.state().copy()
    actions = {ag: np.array([0.1]) for ag in env.agents}
    actions[env.agents[2]] = np.array([bad])
    with pytest.raises(TypeError, match="actions must be real numbers"):
        env.step(actions)
    assert np.array_equal(env.unwrapped.state(), before)
    env.step({ag: np.array([0.1]) for ag in env.agents})  # the episode goes on from where it was
