"""The consensus game: batched core (matbp_envs.core.consensus) and the PettingZoo env consensus_v0."""

from __future__ import annotations

import itertools
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    render_test,
    seed_test,
    state_test,
)
from pettingzoo.test import test_save_obs as save_obs_check
from two_d_types import two_d_types

import matbp_envs  # noqa: F401  (registers matbp/Scheduling-v0)
from matbp_envs.core.consensus import NOISE_BLOCK, STATE_BOUND, ConsensusModel, with_initial_state
from matbp_envs.core.streams import channel_rng, noise_rng, run_streams, scheduler_rng
from matbp_envs.envs import consensus_v0
from matbp_envs.envs.rendering import type_colours
from matbp_envs.envs.spec import ConsensusSpec
from matbp_envs.model import AgentType, make_network
from matbp_envs.policies.controllers import make_controller
from matbp_envs.policies.schedulers import make_scheduler
from matbp_envs.theory.relaxed import relaxed_solution

# .ci/run also runs the `envs` tests in the ray[rllib] venv (another gymnasium version).
pytestmark = pytest.mark.envs


class Linear:
    """A fixed linear controller U = -K Z + c_k (per agent), the same for every run."""

    def __init__(self, network, gain=(0.1, 0.8, 2.0), offset=0.05):
        self.K = np.repeat(np.asarray(gain, float)[: network.n_types], network.counts)
        self.offset = offset

    def reset(self, n_runs):
        pass

    def control(self, z, age, k):
        return -self.K[None, :, None] * z + self.offset * np.cos(0.3 * k)


def small_network(n=30, **kw):
    kw.setdefault("capacity_ratio", 0.3)
    return make_network(n_agents=n, erasure_prob=kw.pop("erasure_prob", 0.2), **kw)


def snapshot(env):
    """Everything that evolves: the core state (arrays, generators, raw-bit buffers), the agents."""
    return pickle.dumps(env.core_state), list(env.agents)


def same_snapshot(a, b):
    return a == b


def policy_actions(env, rng, scale=3.0):
    return {a: rng.uniform(-scale, scale, env.m).astype(np.float32) for a in env.agents}


# ----------------------------------------------------------------------------- PettingZoo API


def test_parallel_api_test_passes():
    parallel_api_test(consensus_v0.parallel_env(n_agents=12, horizon=25), num_cycles=40)


def test_aec_api_test_passes():
    api_test(consensus_v0.env(n_agents=6, horizon=10), num_cycles=30)


def test_metadata_spaces_and_render_mode():
    e = consensus_v0.parallel_env(n_agents=10)
    assert e.metadata["name"] == "consensus_v0" and e.metadata["is_parallelizable"]
    assert set(e.metadata["render_modes"]) == {"human", "ansi", "rgb_array"}
    assert e.render_mode is None
    assert e.possible_agents == [f"agent_{i}" for i in range(10)]
    for a in e.possible_agents:
        assert e.observation_space(a) is e.observation_space(a) is e.observation_space("agent_0")
        assert e.action_space(a) is e.action_space(a)
    sp = e.observation_space("agent_0")
    assert sp.dtype == np.float32 and np.all(np.isfinite(sp.low)) and np.all(np.isfinite(sp.high))
    assert sp.shape == (1 + 2 + 3,)
    assert sp.high[1] == e.max_age and sp.high[0] == e.z_max
    assert e.action_space("agent_0").shape == (1,)
    assert consensus_v0.raw_env(n_agents=5).unwrapped.metadata["name"] == "consensus_v0"


def test_observations_in_space_over_whole_episode_and_truncation():
    e = consensus_v0.parallel_env(n_agents=20, horizon=60, z_max=30.0)
    rng = np.random.default_rng(0)
    obs, infos = e.reset(seed=3)
    space = e.observation_space("agent_0")
    steps = 0
    while e.agents:
        assert set(obs) == set(e.agents) and set(infos) == set(e.agents)
        for a, o in obs.items():
            assert o.dtype == np.float32 and space.contains(o), (a, o)
        assert all(space.contains(o) for o in obs.values())
        obs, rew, term, trunc, infos = e.step(policy_actions(e, rng, scale=e.u_max))
        steps += 1
        assert all(np.isfinite(r) for r in rew.values())
        assert not any(term.values())
    assert steps == 60 and all(trunc.values()) and len(trunc) == 20
    assert all(space.contains(o) for o in obs.values())
    assert next(iter(obs.values()))[2] == 1.0  # k / horizon at the end
    with pytest.raises(RuntimeError):
        e.step({})


def test_observation_layout_and_infos():
    e = consensus_v0.parallel_env(n_agents=9, capacity=3, horizon=5)
    obs, infos = e.reset(seed=1)
    s = e.core_state
    o = np.stack([obs[a] for a in e.agents])
    assert np.array_equal(o[:, 0], s.Z[0, :, 0].astype(np.float32))
    assert np.array_equal(o[:, 1], s.age[0])
    assert np.all(o[:, 2] == 0.0)
    assert np.array_equal(o[:, 3:].argmax(axis=1), e.network.type_index)
    obs, rew, _, _, infos = e.step({a: np.zeros(1, np.float32) for a in e.agents})
    out = s.outcome
    i0 = infos["agent_0"]
    assert i0["slot"] == 1 and i0["attempts"] == int(out.attempts[0]) <= 3
    assert sum(i["sent"] for i in infos.values()) == i0["attempts"]
    assert sum(i["delivered"] for i in infos.values()) == i0["deliveries"]
    # delivered now => the agent sees age 0 and Z = X
    for idx, a in enumerate(e.agents):
        if infos[a]["delivered"]:
            assert obs[a][1] == 0 and s.Z[0, idx, 0] == s.X[0, idx, 0]


def test_multistep_determinism_for_a_seed():
    def rollout(seed):
        e = consensus_v0.parallel_env(n_agents=15, horizon=40, scheduler="whittle")
        rng = np.random.default_rng(7)
        obs, _ = e.reset(seed=seed)
        trace = [np.stack(list(obs.values()))]
        while e.agents:
            obs, rew, _, _, infos = e.step(policy_actions(e, rng))
            trace += [
                np.stack(list(obs.values())),
                np.array(list(rew.values())),
                np.array([[i["sent"], i["delivered"]] for i in infos.values()]),
            ]
        return trace

    a, b, c = rollout(11), rollout(11), rollout(12)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_unseeded_resets_follow_the_last_seed():
    e1, e2 = consensus_v0.parallel_env(n_agents=8), consensus_v0.parallel_env(n_agents=8)
    o1, _ = e1.reset(seed=5)
    o2, _ = e2.reset(seed=5)
    o1, _ = e1.reset()
    o2, _ = e2.reset()
    assert e1.episode_seed == e2.episode_seed != 5
    assert all(np.array_equal(o1[a], o2[a]) for a in o1)


def test_pickling_mid_episode():
    e = consensus_v0.parallel_env(n_agents=12, horizon=50, scheduler="round-robin")
    rng = np.random.default_rng(0)
    e.reset(seed=4)
    for _ in range(37):  # crosses a noise block
        e.step(policy_actions(e, rng))
    clone = pickle.loads(pickle.dumps(e))
    assert same_snapshot(snapshot(e), snapshot(clone))
    for _ in range(10):
        acts = policy_actions(e, rng)
        r1 = e.step(acts)
        r2 = clone.step({a: v.copy() for a, v in acts.items()})
        assert all(np.array_equal(r1[0][a], r2[0][a]) for a in r1[0])
        assert r1[1:] == r2[1:]


@pytest.mark.parametrize(
    "make_bad, error",
    [
        (lambda acts: {k: v for k, v in list(acts.items())[1:]}, ValueError),  # missing agent
        (lambda acts: {**acts, "agent_99": np.zeros(1, np.float32)}, ValueError),  # extra agent
        (lambda acts: {**acts, "intruder": np.zeros(1, np.float32)}, ValueError),
        (lambda acts: {**acts, "agent_0": np.zeros(2, np.float32)}, ValueError),  # wrong shape
        (lambda acts: {**acts, "agent_0": np.zeros((1, 1), np.float32)}, ValueError),
        (lambda acts: {k: np.zeros(2, np.float32) for k in acts}, ValueError),
        (lambda acts: {**acts, "agent_3": np.array([np.nan], np.float32)}, ValueError),  # NaN / inf
        (lambda acts: {**acts, "agent_3": np.array([np.inf], np.float32)}, ValueError),
        (lambda acts: list(acts.values()), ValueError),
        (lambda acts: {**acts, "agent_3": "fast"}, TypeError),  # not real numbers
        (lambda acts: {**acts, "agent_3": ["1.5"]}, TypeError),
        (lambda acts: {**acts, "agent_3": None}, TypeError),
        (lambda acts: {k: np.array([True]) for k in acts}, TypeError),
        (lambda acts: {k: [False] for k in acts}, TypeError),
        (lambda acts: {**acts, "agent_3": np.array([1 + 1j])}, TypeError),
        (lambda acts: {k: np.array(["0.5"]) for k in acts}, TypeError),
    ],
)
def test_bad_actions_raise_and_leave_state_unchanged(make_bad, error):
    e = consensus_v0.parallel_env(n_agents=10, horizon=20)
    ref = consensus_v0.parallel_env(n_agents=10, horizon=20)
    rng = np.random.default_rng(1)
    for env in (e, ref):
        env.reset(seed=2)
    for _ in range(3):
        acts = policy_actions(e, rng)
        e.step(acts)
        ref.step(acts)
    before = snapshot(e)
    acts = policy_actions(e, rng)
    with pytest.raises(error):
        e.step(make_bad(acts))
    assert same_snapshot(before, snapshot(e))
    r1, r2 = e.step(acts), ref.step(acts)  # and the episode goes on as if nothing happened
    assert r1[1] == r2[1] and all(np.array_equal(r1[0][a], r2[0][a]) for a in r1[0])


def test_no_nan_or_inf_with_extreme_actions_and_an_exploding_type():
    wild = AgentType(A=40.0, B=1.0, C_W=1.0, Q=1e5, R=1.0, x0_mean=1.0, share=0.5, name="wild")
    calm = AgentType(A=0.5, B=1.0, C_W=1.0, Q=1.0, R=1.0, share=0.5, name="calm")
    e = consensus_v0.parallel_env(
        n_agents=10,
        capacity=2,
        agent_types=(wild, calm),
        horizon=150,
        erasure_prob=0.5,
        max_age=40,
        scheduler="greedy-age",
    )
    obs, _ = e.reset(seed=0)
    space = e.observation_space("agent_0")
    k = 0
    while e.agents:
        sign = 1.0 if k % 2 else -1.0
        acts = {a: np.array([sign * 1e38], np.float32) for a in e.agents}  # clipped to u_max
        obs, rew, _, _, infos = e.step(acts)
        k += 1
        assert all(np.isfinite(r) for r in rew.values())
        assert all(np.all(np.isfinite(o)) and space.contains(o) for o in obs.values())
    s = e.core_state
    assert np.all(np.isfinite(s.X)) and np.abs(s.X).max() == STATE_BOUND  # saturated, finite
    e.render_mode = "ansi"
    assert "slot 150/150" in e.render()


def test_render_modes():
    e = consensus_v0.parallel_env(n_agents=30, horizon=5, render_mode="ansi")
    e.reset(seed=0)
    e.step({a: np.zeros(1, np.float32) for a in e.agents})
    text = e.render()
    assert isinstance(text, str) and "slot 1/5" in text and "mean cost" in text and "deliveries" in text
    assert len(text.splitlines()) < 25
    with pytest.raises(ValueError, match="render_mode"):
        consensus_v0.parallel_env(n_agents=5, render_mode="window")
    none = consensus_v0.parallel_env(n_agents=5)
    none.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert none.render() is None


def test_render_rgb_array():
    e = consensus_v0.parallel_env(n_agents=30, horizon=5, render_mode="rgb_array")
    e.reset(seed=0)
    e.step({a: np.zeros(1, np.float32) for a in e.agents})
    img = e.render()
    assert img.dtype == np.uint8 and img.shape == (300, 640, 3)
    # every type's colour is drawn (histogram, dots, legend), and the frame follows the state
    colours = {tuple(c) for c in img.reshape(-1, 3).tolist()}
    assert {tuple(c) for c in type_colours(3).tolist()} <= colours
    e.step({a: np.full(1, 50.0, np.float32) for a in e.agents})
    assert not np.array_equal(e.render(), img)


def test_render_rgb_array_of_one_type_without_spread():
    # every X equal: the histogram's range is widened instead of dividing by zero
    e = consensus_v0.parallel_env(n_agents=4, horizon=3, render_mode="rgb_array", x0_std=0.0)
    e.reset(seed=0)
    assert e.render().shape == (300, 640, 3)


def test_human_render_without_a_display_returns_none(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    e = consensus_v0.parallel_env(n_agents=6, horizon=3, render_mode="human")
    e.reset(seed=0)  # renders too, as PettingZoo's human mode does
    assert e.render() is None
    e.step({a: np.zeros(1, np.float32) for a in e.agents})
    e.close()


def test_pettingzoo_render_max_cycles_seed_and_state_tests_pass():
    render_test(lambda render_mode=None: consensus_v0.env(n_agents=8, horizon=10, render_mode=render_mode))
    max_cycles_test(consensus_v0)
    seed_test(lambda: consensus_v0.env(n_agents=6, horizon=8), num_cycles=10)
    parallel_seed_test(lambda: consensus_v0.parallel_env(n_agents=6, horizon=8), num_cycles=10)
    state_test(consensus_v0.env(n_agents=6, horizon=8), consensus_v0.parallel_env(n_agents=6, horizon=8))
    save_obs_check(consensus_v0.env(n_agents=4, horizon=5))


def test_max_cycles_is_the_horizon():
    e = consensus_v0.parallel_env(n_agents=6, max_cycles=7)
    assert e.horizon == e.max_cycles == 7
    assert consensus_v0.parallel_env(n_agents=6, horizon=7, max_cycles=7).horizon == 7
    assert consensus_v0.parallel_env(n_agents=6).max_cycles == 500
    with pytest.raises(ValueError, match="horizon=5 and max_cycles=7 name the same thing"):
        consensus_v0.parallel_env(n_agents=6, horizon=5, max_cycles=7)
    with pytest.raises(ValueError, match="max_cycles"):
        e.max_cycles = 0
    e.max_cycles = 3  # from the next episode on
    obs, _ = e.reset(seed=1)
    steps = 0
    while e.agents:
        obs, _, _, trunc, _ = e.step({a: np.zeros(1, np.float32) for a in e.agents})
        steps += 1
    assert steps == 3 and all(trunc.values())
    assert obs["agent_0"][e.n + 1] == 1.0  # k / horizon of the last slot


def test_state_is_every_agents_state_estimate_and_age():
    e = consensus_v0.parallel_env(n_agents=8, horizon=6, agent_types=two_d_types(), z_max=3.0)
    with pytest.raises(RuntimeError, match="reset"):
        e.state()
    e.reset(seed=2)
    for _ in range(3):
        e.step({a: np.full(1, 4.0, np.float32) for a in e.agents})
    s, core = e.state(), e.core_state
    assert s.dtype == np.float32 and s.shape == (8 * 5,) and e.state_space.contains(s)
    per_agent = s.reshape(8, 5)
    np.testing.assert_array_equal(per_agent[:, :2], np.clip(core.X[0], -3.0, 3.0).astype(np.float32))
    np.testing.assert_array_equal(per_agent[:, 2:4], np.clip(core.Z[0], -3.0, 3.0).astype(np.float32))
    np.testing.assert_array_equal(per_agent[:, 4], core.age[0])
    assert np.abs(core.X[0]).max() > 3.0  # the clip was exercised


def test_the_env_module_is_exported_from_the_package():
    from matbp_envs import consensus_v0 as exported

    assert exported is consensus_v0 and "consensus_v0" in dir(matbp_envs)


def test_arguments_and_validation():
    e = consensus_v0.parallel_env(n_agents=12, x0_mean=(1.0, 2.0, 3.0), x0_std=0.0, u_max=2.5)
    assert [float(t.x0_mean[0]) for t in e.network.types] == [1.0, 2.0, 3.0]
    e.reset(seed=0)
    assert np.array_equal(e.core_state.X[0, :, 0], np.repeat([1.0, 2.0, 3.0], 4))
    assert e.action_space("agent_0").high[0] == np.float32(2.5)
    e.step({a: np.array([100.0], np.float32) for a in e.agents})
    assert np.all(e.core_state.U_prev == 2.5)  # clipped to the bound
    with pytest.raises(ValueError, match="share the state dimension"):
        consensus_v0.parallel_env(n_agents=10, agent_types=(two_d_types()[0], AgentType(A=1.0, share=0.5)))
    with pytest.raises(ValueError):
        consensus_v0.parallel_env(n_agents=10, u_max=-1.0)
    with pytest.raises(ValueError):
        consensus_v0.parallel_env(n_agents=10, scheduler="nope")
    with pytest.raises(ValueError):
        consensus_v0.parallel_env(n_agents=10, x0_mean=(1.0, 2.0))
    with pytest.raises(RuntimeError):
        consensus_v0.parallel_env(n_agents=10).step({})


def test_user_scheduler_callable_and_bad_scores():
    net = small_network(12)
    ones = lambda age, rngs: np.ones(age.shape, dtype=np.float32)  # noqa: E731 (= greedy-age)
    a = consensus_v0.parallel_env(network=net, scheduler=ones, horizon=15)
    b = consensus_v0.parallel_env(network=net, scheduler="greedy-age", horizon=15)
    oa, _ = a.reset(seed=9)
    ob, _ = b.reset(seed=9)
    while a.agents:
        zeros = {ag: np.zeros(1, np.float32) for ag in a.agents}
        oa = a.step(zeros)[0]
        ob = b.step(zeros)[0]
        assert all(np.array_equal(oa[ag], ob[ag]) for ag in oa)
    bad = consensus_v0.parallel_env(network=net, scheduler=lambda age, rngs: np.full(age.shape, np.nan))
    with pytest.raises(ValueError, match="finite"):
        bad.reset(seed=0)


# ----------------------------------------------------------------------------- same MDP


@pytest.mark.parametrize("name", ["matbp", "whittle", "random", "round-robin", "matbp-wc"])
def test_embedded_scheduling_is_matbp_scheduling_v0(name):
    net = small_network(24, capacity_ratio=0.25)
    horizon, seed = 60, 123
    game = consensus_v0.parallel_env(network=net, scheduler=name, horizon=horizon)
    gym_env = gym.make("matbp/Scheduling-v0", network=net, horizon=horizon)
    driver = make_scheduler(name, net, game.max_age)
    driver.reset(1)
    srng = scheduler_rng(seed)
    gobs, _ = gym_env.reset(seed=seed)
    obs, infos = game.reset(seed=seed)
    rng = np.random.default_rng(0)
    for k in range(horizon):
        action = driver.scores(gobs[:, 0].astype(np.int64)[None], [srng])[0]
        gobs, _, _, _, ginfo = gym_env.step(action)
        # the game's observation of slot k carries the ages after slot k, as gym's after step k
        ages = np.array([obs[a][1] for a in game.possible_agents])
        assert np.array_equal(ages, gobs[:, 0]), k
        i0 = infos["agent_0"]
        assert (i0["requests"], i0["attempts"], i0["deliveries"]) == (
            ginfo["requests"],
            ginfo["attempts"],
            ginfo["deliveries"],
        ), k
        obs, _, _, _, infos = game.step(policy_actions(game, rng))


# ----------------------------------------------------------------------------- batched core


@pytest.mark.parametrize("types,scheduler", [(None, "matbp"), (None, "random"), ("vector", "whittle")])
def test_batched_core_equals_runs_one_by_one_bit_for_bit(types, scheduler):
    kw = {"agent_types": two_d_types()} if types == "vector" else {}
    net = small_network(40, capacity_ratio=0.2, **kw)
    model = ConsensusModel(net, make_scheduler(scheduler, net))
    ctl = Linear(net, gain=(0.3, 0.6, 1.2))
    seeds = [5, 17, 2, 99]
    slots = NOISE_BLOCK + 9

    def trace(seed_list):
        st = model.reset(seeds=seed_list)
        out = []
        for k in range(slots):
            model.observe(st)
            u = np.broadcast_to(ctl.control(st.Z[..., :1], st.age, k), st.U_prev.shape).copy()
            cost = model.apply(st, u)
            out.append((st.X.copy(), st.Z.copy(), st.age.copy(), cost.copy()))
        return out

    batched = trace(seeds)
    for r, s in enumerate(seeds):
        single = trace([s])
        for (Xb, Zb, ab, cb), (Xs, Zs, as_, cs) in zip(batched, single):
            assert np.array_equal(Xb[r], Xs[0]) and np.array_equal(Zb[r], Zs[0])
            assert np.array_equal(ab[r], as_[0]) and np.array_equal(cb[r], cs[0])


def test_rollout_matches_manual_loop_and_env():
    net = small_network(30)
    model = ConsensusModel(net, make_scheduler("matbp", net))
    ctl = Linear(net)
    res = model.rollout(ctl, 25, seeds=[3, 4], burn_in=5)
    st = model.reset(seeds=[3, 4])
    total = np.zeros(2)
    for k in range(30):
        cost, out = model.step(st, ctl)
        if k >= 5:
            total += cost.mean(axis=1)
    assert np.allclose(res.mean_cost, total / 25, rtol=1e-12)
    assert np.allclose(res.mean_cost_by_type @ (np.array(net.counts) / net.n_agents), res.mean_cost)
    # the PettingZoo env is the R = 1 case of the same core
    e = consensus_v0.parallel_env(network=net, horizon=30, u_max=1e30)
    obs, _ = e.reset(seed=4)
    rewards = []
    while e.agents:
        s = e.core_state
        U = ctl.control(s.Z, s.age, s.k)[0]
        obs, rew, *_ = e.step({a: U[i].astype(np.float32) for i, a in enumerate(e.agents)})
        rewards.append(np.mean(list(rew.values())))
    # the env takes float32 actions, the core float64 ones: measured 4e-9 relative
    assert np.isclose(-np.mean(rewards[5:]), res.mean_cost[1], rtol=1e-7, atol=0)


STREAM_NAMES = ("channel", "scheduler", "noise")


def shared_streams(generators):
    """Pairs of (channel, scheduler, noise) that are one generator object or in one state."""
    pairs = []
    for i, j in ((0, 1), (0, 2), (1, 2)):
        a, b = generators[i], generators[j]
        if a is b or a.bit_generator.state == b.bit_generator.state:
            pairs.append((STREAM_NAMES[i], STREAM_NAMES[j]))
    return pairs


@pytest.mark.parametrize("seed", [0, 1, 123])
def test_the_three_streams_of_a_run_are_distinct(seed):
    streams = run_streams(seed)
    singles = (channel_rng(seed), scheduler_rng(seed), noise_rng(seed))
    assert not shared_streams(streams), f"run_streams({seed}) shares {shared_streams(streams)}"
    assert not shared_streams(singles), f"seed {seed}: {shared_streams(singles)} in one state"
    for name, g, h in zip(STREAM_NAMES, streams, singles):
        assert g.bit_generator.state == h.bit_generator.state, name
    # no stream's first draws appear anywhere in another's first 10^4 (a copy or a lagged copy
    # of one generator would): 64-bit values collide by chance with probability ~ 1e-10
    draws = [g.bit_generator.random_raw(10_000) for g in singles]
    for a, b in itertools.permutations(range(3), 2):
        common = np.intersect1d(draws[a][:64], draws[b])
        assert common.size == 0, f"{STREAM_NAMES[a]} and {STREAM_NAMES[b]} streams share draws"


def test_core_reset_uses_the_three_streams_of_each_seed():
    net = small_network(12)
    model = ConsensusModel(net, make_scheduler("random", net))
    seeds = [5, 6]
    st = model.reset(seeds=seeds)
    for r, s in enumerate(seeds):
        got = (st.channel_rngs[r], st.scheduler_rngs[r], st.noise_rngs[r])
        assert not shared_streams(got), f"run {r} (seed {s}) shares {shared_streams(got)}"
    # the channel and scheduler streams are untouched by reset; the noise stream gave X_0
    ch, sc, no = run_streams(seeds[1])
    assert st.channel_rngs[1].bit_generator.state == ch.bit_generator.state
    assert st.scheduler_rngs[1].bit_generator.state == sc.bit_generator.state
    assert st.noise_rngs[1].bit_generator.state != no.bit_generator.state


def test_state_copy_is_independent():
    net = small_network(20)
    model = ConsensusModel(net, make_scheduler("matbp", net))
    ctl = Linear(model.network)
    st = model.reset(seeds=[1, 2])
    for _ in range(5):
        model.step(st, ctl)
    twin = st.copy()
    c1, _ = model.step(st, ctl)
    c2, _ = model.step(twin, ctl)
    assert np.array_equal(c1, c2) and np.array_equal(st.X, twin.X)


# ----------------------------------------------------------------------------- analytic checks


def test_everybody_delivered_gives_z_equal_x():
    net = small_network(30, erasure_prob=0.0)
    model = ConsensusModel(net, make_scheduler("greedy-age", net), enforce_capacity=False)  # p = 0, every packet sent
    ctl = Linear(net)
    st = model.reset(seeds=[0, 1, 2])
    for k in range(40):
        out = model.observe(st)
        assert out.deliveries.tolist() == [30, 30, 30]
        assert np.array_equal(st.Z, st.X) and not st.age.any()
        model.apply(st, ctl.control(st.Z, st.age, k))


def test_decoder_recursion_and_zero_state_weight():
    types = tuple(t.replace(Q=0.0) for t in make_network(preset="paper").types)
    net = small_network(30, agent_types=types)
    model = ConsensusModel(net, make_scheduler("matbp", net))
    ctl = Linear(net)
    st = model.reset(seeds=[8])
    prior = st.Z.copy()
    A = np.repeat([t.A[0, 0] for t in types], net.counts)[None, :, None]
    B = np.repeat([t.B[0, 0] for t in types], net.counts)[None, :, None]
    R = np.repeat([t.R[0, 0] for t in types], net.counts)[None]
    z_prev = u_prev = None
    for k in range(30):
        out = model.observe(st)
        d = out.delivered[..., None]
        pred = prior if k == 0 else A * z_prev + B * u_prev
        assert np.array_equal(st.Z[d], st.X[d])
        assert np.allclose(st.Z[~d], pred[~d], rtol=1e-14, atol=1e-14)
        u = ctl.control(st.Z, st.age, k)
        cost = model.apply(st, u)
        assert np.allclose(cost, R * u[..., 0] ** 2, rtol=1e-14)  # Q = 0: only the control cost
        z_prev, u_prev = st.Z.copy(), u


def per_agent(network, attr):
    """The types' matrix ``attr`` repeated per agent, shape (N, ., .) (agents ordered by type)."""
    return np.stack([getattr(network.types[i], attr) for i in network.type_index])


def direct_slot_cost(network, X, U):
    """Per agent i: (x_i - mu)^T Q_i (x_i - mu) + u_i^T R_i u_i, mu the mean of x over all N agents."""
    d = X - X.mean(axis=-2, keepdims=True)
    Q, R = per_agent(network, "Q"), per_agent(network, "R")
    return np.einsum("...ia,iab,...ib->...i", d, Q, d) + np.einsum("...ia,iab,...ib->...i", U, R, U)


def cost_types(kind):
    if kind == "scalar":  # both the state and the control weight differ between types
        return tuple(
            t.replace(Q=q, R=r) for t, q, r in zip(make_network(preset="paper").types, (1.5, 3.0, 0.7), (2.0, 0.4, 1.1))
        )
    a, b = two_d_types()
    return (a, b.replace(Q=[[1.0, -0.3], [-0.3, 0.7]], R=0.8))


@pytest.mark.parametrize("kind", ["scalar", "vector"])
def test_slot_cost_is_deviation_from_population_mean(kind):
    net = small_network(30, agent_types=cost_types(kind))
    model = ConsensusModel(net, make_scheduler("matbp", net))
    st = model.reset(seeds=[4, 9])
    rng = np.random.default_rng(1)
    for k in range(12):
        model.observe(st)
        X = st.X.copy()  # apply updates X in place
        U = rng.normal(0.0, 2.0, st.U_prev.shape)
        cost = model.apply(st, U)
        expect = direct_slot_cost(net, X, U)
        # the same sums in another order: measured relative difference 4e-16, the mean of the
        # other agents instead of all N would be off by (N / (N - 1))^2 - 1 = 7%
        assert np.allclose(cost, expect, rtol=1e-12, atol=0), (
            f"slot {k}: largest cost / direct ratio {np.max(cost / expect)}"
        )


def test_env_rewards_are_minus_the_slot_cost():
    net = small_network(24, agent_types=cost_types("vector"))
    e = consensus_v0.parallel_env(network=net, horizon=10)
    e.reset(seed=2)
    rng = np.random.default_rng(3)
    while e.agents:
        X = e.core_state.X[0].copy()
        actions = policy_actions(e, rng)
        U = np.stack([actions[a] for a in e.agents]).astype(np.float64)
        _, rew, _, _, infos = e.step(actions)
        expect = -direct_slot_cost(net, X, U)
        got = np.array([rew[a] for a in e.possible_agents])
        assert np.allclose(got, expect, rtol=1e-12, atol=0), (
            f"slot {e.core_state.k}: largest reward / direct ratio {np.max(got / expect)}"
        )
        # info["cost"] is the agent's cost: minus its reward, as the docs say, and the direct sum
        cost = np.array([infos[a]["cost"] for a in e.possible_agents])
        assert np.array_equal(cost, -got) and np.allclose(cost, -expect, rtol=1e-12, atol=0)


@pytest.mark.parametrize("kind", ["scalar", "vector"])
def test_process_noise_has_covariance_c_w(kind):
    """W_k = X_{k+1} - A X_k - B U_k: mean 0 and covariance C_W of its type (paper: C_W = 5)."""
    types = make_network(preset="paper").types if kind == "scalar" else two_d_types()
    net = small_network(90, agent_types=types)
    model = ConsensusModel(net, make_scheduler("matbp", net))
    ctl = Linear(net)
    st = model.reset(seeds=[11, 12, 13, 14])
    A, B = per_agent(net, "A"), per_agent(net, "B")
    W = []
    for k in range(2 * NOISE_BLOCK + 5):  # crosses noise blocks
        model.observe(st)
        X = st.X.copy()
        U = ctl.control(st.Z[..., :1], st.age, k) * np.ones(st.U_prev.shape)
        model.apply(st, U)
        W.append(st.X - np.einsum("iab,...ib->...ia", A, X) - np.einsum("iab,...ib->...ia", B, U))
    W = np.stack(W)  # (slot, run, agent, n), iid N(0, C_W) across slots, runs and agents
    for i, sl in enumerate(model.type_slices):
        w = W[:, :, sl].reshape(-1, net.types[i].state_dim)
        n, C = w.shape[0], net.types[i].C_W
        sd = np.sqrt(np.diag(C))
        # mean: standard error sqrt(C_aa / n)
        z_mean = np.abs(w.mean(axis=0)) / (sd / np.sqrt(n))
        # covariance of a Gaussian sample: Var(S_ab) = (C_aa C_bb + C_ab^2) / (n - 1)
        S = np.cov(w, rowvar=False).reshape(C.shape)
        se = np.sqrt((np.outer(sd**2, sd**2) + C**2) / (n - 1))
        z_cov = np.abs(S - C) / se
        # at most 2 + 4 comparisons per type: P(any |z| > 5) < 1e-5 under the model
        assert z_mean.max() < 5 and z_cov.max() < 5, (
            f"type {net.types[i].label}: noise mean {w.mean(axis=0)}, covariance {S.tolist()}, C_W {C.tolist()}"
        )


def test_decoder_prior_conventions():
    net = small_network(30)
    for prior, expect in (("mean", np.repeat([5.0, 0.0, -5.0], 10)), ("zero", np.zeros(30))):
        model = ConsensusModel(net, make_scheduler("matbp", net), z_prior=prior)
        st = model.reset(seeds=[0])
        out = model.observe(st)  # slot 0: every age is 0, MATB-P's thresholds are >= 1: no packet
        assert out.deliveries[0] == 0
        assert np.array_equal(st.Z[0, :, 0], expect)


def test_mean_follows_the_mean_recursion_for_a_fixed_linear_control():
    """E[X_{k+1}] = (A - B K) E[X_k] + B c_k per type: the decoder is unbiased whatever the schedule."""
    net = small_network(30, capacity_ratio=0.2, erasure_prob=0.3)
    model = ConsensusModel(net, make_scheduler("matbp", net))
    ctl = Linear(net, gain=(0.5, 1.5, 3.0), offset=0.8)
    runs, slots = 400, 30
    st = model.reset(seeds=range(1000, 1000 + runs))
    sl = model.type_slices
    means = np.empty((slots + 1, runs, 3))
    for k in range(slots):
        means[k] = np.stack([st.X[:, s, 0].mean(axis=1) for s in sl], axis=1)
        model.step(st, ctl)
    means[slots] = np.stack([st.X[:, s, 0].mean(axis=1) for s in sl], axis=1)
    a = np.array([t.A[0, 0] for t in net.types])
    b = np.array([t.B[0, 0] for t in net.types])
    K = np.array([0.5, 1.5, 3.0])
    m = np.array([t.x0_mean[0] for t in net.types])
    worst = 0.0
    for k in range(slots + 1):
        se = means[k].std(axis=0, ddof=1) / np.sqrt(runs)
        z = np.abs(means[k].mean(axis=0) - m) / se
        worst = max(worst, z.max())
        m = (a - b * K) * m + b * 0.8 * np.cos(0.3 * k)
    assert worst < 4.5, worst  # 93 comparisons: P(max |z| > 4.5) is about 6e-4 under the model


def test_with_initial_state_overrides():
    net = make_network(n_agents=9)
    new = with_initial_state(net, x0_mean=[1.0, None, 3.0], x0_cov=(4.0, None, 0.25))
    assert [float(t.x0_mean[0]) for t in new.types] == [1.0, 0.0, 3.0]
    assert [float(t.x0_cov[0, 0]) for t in new.types] == [4.0, 1.0, 0.25]
    assert new.counts == net.counts and new.capacity == net.capacity
    with pytest.raises(ValueError):
        with_initial_state(net, x0_std=1.0, x0_cov=1.0)
    net = make_network(n_agents=3000, capacity_ratio=0.1)
    model = ConsensusModel(net, make_scheduler("matbp", net), x0_std=2.0)
    x0 = model.reset(seeds=[0]).X[0, :, 0]
    # 1000 normal draws: standard errors 2/sqrt(1000) of the mean, 2/sqrt(2 * 999) of the std
    assert abs(x0[:1000].std() - 2.0) < 4 * 2.0 / np.sqrt(2 * 999)
    assert abs(x0[:1000].mean() - 5.0) < 4 * 2.0 / np.sqrt(1000)


def test_mfe_controller_drives_the_core():
    net = make_network(n_agents=60, capacity_ratio=0.45, erasure_prob=0.2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mfe = make_controller("mfe", net, 40)
    zero = make_controller("zero", net, 40)
    model = ConsensusModel(net, make_scheduler("matbp", net))
    c_mfe = model.rollout(mfe, 40, seeds=range(20)).mean_cost
    c_zero = model.rollout(zero, 40, seeds=range(20)).mean_cost
    assert np.all(np.isfinite(c_mfe)) and c_mfe.mean() < c_zero.mean()


def test_scheduler_objects_are_checked_and_relaxed_ignores_the_capacity():
    net = small_network(40, capacity_ratio=0.1)
    with pytest.raises(ValueError, match="max_age"):
        ConsensusModel(net, make_scheduler("whittle", net, max_age=5))
    with pytest.raises(ValueError, match="N = 30"):
        ConsensusModel(net, make_scheduler("matbp", small_network(30)))
    with pytest.raises(TypeError):
        ConsensusModel(net, 42)
    model = ConsensusModel(net, make_scheduler("relaxed", net))
    assert model.scheduling.capacity is None
    burn_in, horizon, runs = 200, 400, 24
    res = model.rollout(Linear(net), horizon, seeds=range(runs), burn_in=burn_in)
    assert res.max_attempts > net.capacity  # the relaxed policy meets C only on average
    # Every agent starts at age 0, so the population starts in step and de-phases slowly (the A=0.5
    # type's cycle is 36 slots long and varies by 0.56 slots): the expected attempts over the
    # window come from the exact age chain, not from C.
    sol = relaxed_solution(net)
    p, slots = net.erasure_prob, burn_in + horizon
    expected = np.zeros(slots)
    for n, kappa, eta in zip(net.counts, sol.thresholds, sol.boundary_prob):
        ages = np.arange(slots + 1)
        attempt = np.where(ages > kappa, 1.0, np.where(ages == kappa, eta, 0.0))
        dist = np.zeros(slots + 1)
        dist[0] = 1.0
        for k in range(slots):
            expected[k] += n * dist @ attempt
            sent = dist * attempt * (1 - p)
            dist = np.concatenate(([sent.sum()], (dist - sent)[:-1]))
    window = expected[burn_in:].mean()
    # what is left of the transient after the burn-in: 0.09 % of C (0.0036 attempts per slot)
    assert abs(window - net.capacity) < 1e-3 * net.capacity
    se = res.attempts_per_slot.std(ddof=1) / np.sqrt(runs)  # measured: 0.0087, gap 0.26 se
    assert abs(res.attempts_per_slot.mean() - window) <= 4 * se, (res.attempts_per_slot.mean(), window, se)


def test_vector_slot_cost_is_the_quadratic_form_about_the_run_mean():
    net = small_network(12, agent_types=two_d_types())
    model = ConsensusModel(net, make_scheduler("random", net))
    st = model.reset(seeds=[3, 4])
    Q = np.stack([t.Q for t in net.types])[net.type_index]  # (N, 2, 2), off-diagonal entries
    R = np.stack([t.R for t in net.types])[net.type_index]  # (N, 1, 1)
    rng = np.random.default_rng(0)
    for k in range(5):
        model.observe(st)
        X = st.X.copy()
        U = rng.normal(size=(2, 12, 1))
        d = X - X.mean(axis=1, keepdims=True)
        expect = np.einsum("rai,aij,raj->ra", d, Q, d) + np.einsum("rai,aij,raj->ra", U, R, U)
        np.testing.assert_allclose(model.apply(st, U), expect, rtol=1e-12)


def test_per_type_overrides_need_one_entry_per_type():
    net = small_network(30)
    with pytest.raises(ValueError, match=r"x0_mean must be a scalar or have one entry per type \(3\), got 2"):
        with_initial_state(net, x0_mean=[1.0, 2.0])


def test_callable_scheduler_gets_the_runs_scheduler_generators_and_its_name():
    net = small_network(12)
    seen = []

    def by_age(age, rngs):
        seen.append(rngs)
        return (age + 1).astype(np.float32) / 100

    model = ConsensusModel(net, by_age)
    assert model.scheduler.name == "by_age"
    st = model.reset(seeds=[5, 6])
    model.observe(st)
    assert seen[-1] is st.scheduler_rngs and len(seen[-1]) == 2

    class Scores:  # a callable without __name__
        def __call__(self, age, rngs):
            return np.ones(age.shape, dtype=np.float32)

    assert ConsensusModel(net, Scores()).scheduler.name == "custom"


def test_step_drives_callables_and_controller_objects_with_the_observed_age():
    net = small_network(12)
    model = ConsensusModel(net, make_scheduler("matbp", net))
    calls = []

    def record(z, age, k):
        calls.append((age.copy(), k))
        return np.zeros(z.shape[:-1] + (1,))

    class Obj:
        def control(self, z, age, k):
            return record(z, age, k)

    st = model.reset(seeds=[2])
    for k in range(4):
        model.step(st, record if k % 2 else Obj())
        assert np.array_equal(calls[-1][0], st.age) and calls[-1][1] == k
    assert len(calls) == 4


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_pickled_model_carries_no_scratch_buffers(backend):
    if backend == "numba":
        pytest.importorskip("numba")
    net = small_network(30)
    model = ConsensusModel(net, make_scheduler("matbp", net), core=backend)
    fresh = len(pickle.dumps(model))
    st = model.reset(seeds=list(range(50)))
    for k in range(3):
        model.observe(st)
        model.apply(st, np.zeros((50, 30, 1)))
    # the numpy scalar fast path and the compiled slot keep (50, 30) work arrays between slots
    assert model._scratch if backend == "numpy" else model.scheduling._scratch
    assert len(pickle.dumps(model)) == fresh  # the work arrays are not pickled


def test_the_spec_gives_the_spaces_the_observation_lives_in():
    # two-dimensional types, so the bounds of Z (n = 2), the AoI and the one-hot are told apart
    net = make_network(n_agents=6, capacity=2, agent_types=two_d_types())
    spec = ConsensusSpec(net, horizon=7.0, max_age=40, u_max=30, z_max=2.5)
    model, (act, obs_space), obs = spec.model(), spec.spaces(), spec.observation()
    assert spec.network is model.network and spec.horizon == 7 and model.max_age == 40
    assert (spec.u_max, spec.z_max) == (30.0, 2.5) and act.shape == (1,) and act.high[0] == 30.0
    n, k = 2, net.n_types
    assert obs_space.shape == (n + 2 + k,)
    np.testing.assert_array_equal(obs_space.low, [-2.5, -2.5, 0, 0] + [0] * k)
    np.testing.assert_array_equal(obs_space.high, [2.5, 2.5, 40, 1] + [1] * k)
    rng = np.random.default_rng(3)
    for step in range(spec.horizon + 1):
        rows = obs(rng.normal(0, 10, (6, n)), rng.integers(0, 41, 6), step)
        assert all(obs_space.contains(row) for row in rows)
    with pytest.raises(ValueError, match=r"render_mode must be one of \[None, 'human', 'ansi', 'rgb_array'\], got 'x'"):
        consensus_v0.parallel_env(problem_spec=spec, render_mode="x")
