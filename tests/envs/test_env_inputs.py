"""What the envs and cores do with the inputs a user may get wrong: actions, seeds, network
arguments, None in the AEC cycle, a step after the episode's end; and what they report: wrapper
specs, the relaxed scheduler's infeasibility, horizons too long for the MFE controller.

Every rejected input is checked to leave the state as it was: the env then goes on exactly like
a twin that never saw it.
"""

from __future__ import annotations

import json
import pickle
import time
import tracemalloc
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import matbp_envs  # noqa: F401  (registers the env)
from matbp_envs.core.consensus import ConsensusModel
from matbp_envs.core.scheduling import SchedulingModel, aoi_cap, check_scores
from matbp_envs.core.streams import channel_rng, run_streams
from matbp_envs.envs import consensus_v0
from matbp_envs.envs.scheduling_v0 import SchedulingEnv
from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
from matbp_envs.envs.scheduling_wrappers import NormalizeScheduling, NormalizeSchedulingVector, SchedulingNormalization
from matbp_envs.model import AgentType, check_real_array, make_network
from matbp_envs.policies.controllers import MFE_MAX_VALUES, check_mfe_horizon, make_controller
from matbp_envs.policies.schedulers import make_scheduler

pytestmark = pytest.mark.envs

N, C = 8, 2
NET = make_network(n_agents=N, capacity=C, erasure_prob=0.3)


def scheduling_pair(horizon=50):
    a, b = SchedulingEnv(network=NET, horizon=horizon), SchedulingEnv(network=NET, horizon=horizon)
    a.reset(seed=3)
    b.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        act = rng.uniform(-1, 1, N).astype(np.float32)
        a.step(act)
        b.step(act)
    return a, b


def same_step(x, y):
    return np.array_equal(x[0], y[0]) and x[1:] == y[1:]


def consensus_pair(**kw):
    kw.setdefault("network", NET)
    kw.setdefault("horizon", 40)
    a, b = consensus_v0.parallel_env(**kw), consensus_v0.parallel_env(**kw)
    a.reset(seed=5)
    b.reset(seed=5)
    return a, b


def zero_actions(env):
    return {ag: np.zeros(env.m, np.float32) for ag in env.agents}


def same_parallel_step(x, y):
    return (x[1:] == y[1:]) and x[0].keys() == y[0].keys() and all(np.array_equal(x[0][a], y[0][a]) for a in x[0])


# A non-real value in every shape the action could take (each must be a TypeError).
NOT_REAL = {
    "bool array": lambda n: np.ones(n, dtype=bool),
    "bool list": lambda n: [True] * n,
    "bool among floats": lambda n: [0.5] * (n - 1) + [True],
    "complex": lambda n: np.full(n, 0.5 + 0.5j),
    "strings": lambda n: np.array(["0.5"] * n),
    "string list": lambda n: ["1"] * n,
    "None entries": lambda n: [None] * n,
    "objects": lambda n: np.array([object()] * n, dtype=object),
    "a string": lambda n: "fast",
}


# --------------------------------------------------------------------------- actions


@settings(max_examples=40, deadline=None)
@given(values=hnp.arrays(np.float64, N, elements=st.floats(allow_nan=False, allow_infinity=False)))
def test_any_finite_float64_scores_act_as_their_clipped_float32_values(values):
    """Finite values beyond float32's range (up to 1.8e308) clip like any other (not NaN or inf)."""
    a, b = scheduling_pair()
    assert same_step(a.step(values), b.step(np.clip(values, -1, 1).astype(np.float32)))


@settings(max_examples=30, deadline=None)
@given(values=st.lists(st.integers(-(2**1100), 2**1100), min_size=N, max_size=N))
def test_integer_scores_of_any_size_act_as_their_clipped_values(values):
    """Python ints beyond float32 and float64 (2**1100) are finite reals too."""
    a, b = scheduling_pair()
    clipped = np.array([max(-1, min(1, v)) for v in values], np.float32)
    assert same_step(a.step(values), b.step(clipped))


def test_the_largest_finite_float64_is_clipped_in_every_face():
    huge = np.full(N, 1e300)
    a, b = scheduling_pair()
    assert same_step(a.step(huge), b.step(np.ones(N, np.float32)))
    assert np.array_equal(check_scores(-huge, (N,)), -np.ones(N, np.float32))
    vec, ref = SchedulingVectorEnv(num_envs=2, network=NET), SchedulingVectorEnv(num_envs=2, network=NET)
    vec.reset(seed=1)
    ref.reset(seed=1)
    x, y = vec.step(np.stack([huge, -huge])), ref.step(np.stack([np.ones(N), -np.ones(N)]).astype(np.float32))
    assert np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1])
    e, f = consensus_pair()
    u_max = e.u_max
    x = e.step({ag: np.array([1e300 if i % 2 else -1e300]) for i, ag in enumerate(e.agents)})
    y = f.step({ag: np.array([u_max if i % 2 else -u_max]) for i, ag in enumerate(f.agents)})
    assert same_parallel_step(x, y)


@pytest.mark.parametrize("kind", sorted(NOT_REAL))
@pytest.mark.parametrize("wrapped", [False, True], ids=["direct", "gym.make"])
def test_non_real_scores_raise_type_error_and_leave_the_state(kind, wrapped):
    a, b = scheduling_pair()
    target = a
    if wrapped:  # the same env behind gym.make's wrappers
        target = gym.make("matbp/Scheduling-v0", network=NET, horizon=50)
        target.reset(seed=3)
        a = target.unwrapped
        rng = np.random.default_rng(0)
        for _ in range(5):
            target.step(rng.uniform(-1, 1, N).astype(np.float32))
    before = (a.age, a._slot, a.np_random.bit_generator.state)
    with pytest.raises(TypeError, match="action must hold real numbers"):
        target.step(NOT_REAL[kind](N))
    assert np.array_equal(before[0], a.age) and before[1:] == (a._slot, a.np_random.bit_generator.state)
    act = np.linspace(-1, 1, N, dtype=np.float32)
    assert same_step(target.step(act), b.step(act))


@pytest.mark.parametrize("kind", sorted(NOT_REAL))
def test_non_real_scores_in_the_vector_env_and_the_core(kind):
    vec, ref = SchedulingVectorEnv(num_envs=1, network=NET), SchedulingVectorEnv(num_envs=1, network=NET)
    vec.reset(seed=2)
    ref.reset(seed=2)
    bad = NOT_REAL[kind](N)
    with pytest.raises(TypeError, match="actions must hold real numbers"):
        vec.step([bad] if kind != "a string" else bad)
    act = np.linspace(-1, 1, N, dtype=np.float32)[None]
    x, y = vec.step(act), ref.step(act)
    assert np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1])
    with pytest.raises(TypeError, match="scores must hold real numbers"):
        check_scores(bad, (N,))
    # a user scheduler's scores are checked the same way by the consensus core
    model = ConsensusModel(NET, lambda age, rngs: [bad] if kind != "a string" else bad)
    state = model.reset([0])
    with pytest.raises(TypeError, match="scheduler scores must hold real numbers"):
        model.observe(state)


@pytest.mark.parametrize("kind", sorted(NOT_REAL))
def test_non_real_consensus_actions_raise_type_error_naming_the_agent(kind):
    e, f = consensus_pair()
    for env in (e, f):
        env.step(zero_actions(env))
    before = pickle.dumps(e.core_state)
    acts = zero_actions(e)
    acts["agent_3"] = NOT_REAL[kind](1) if kind != "a string" else "fast"
    with pytest.raises(TypeError, match="agent_3 must hold real numbers"):
        e.step(acts)
    assert pickle.dumps(e.core_state) == before
    assert same_parallel_step(e.step(zero_actions(e)), f.step(zero_actions(f)))


def test_non_real_controls_are_rejected_by_the_consensus_core():
    model = ConsensusModel(NET, make_scheduler("matbp", NET))
    state = model.reset([0])
    model.observe(state)
    for bad in (np.ones((1, N, 1), bool), np.full((1, N, 1), 1j), np.full((1, N, 1), "1")):
        with pytest.raises(TypeError, match="U must hold real numbers"):
            model.apply(state, bad)
    assert state.k == 0 and state.observed


@settings(max_examples=40, deadline=None)
@given(values=hnp.arrays(np.float64, (N, 1), elements=st.floats(allow_nan=False, allow_infinity=False)))
def test_any_finite_consensus_action_acts_as_its_clipped_value(values):
    e, f = consensus_pair()
    x = e.step(dict(zip(e.agents, values)))
    y = f.step(dict(zip(f.agents, np.clip(values, -f.u_max, f.u_max))))
    assert same_parallel_step(x, y)


def test_check_real_array_keeps_float_dtypes_and_converts_integers():
    assert check_real_array("x", np.ones(3, np.float32)).dtype == np.float32
    assert check_real_array("x", [1, 2, 3]).dtype == np.float64
    assert check_real_array("x", [10**400], lo=-1.0, hi=1.0).tolist() == [1.0]
    with pytest.raises(ValueError, match="must be finite"):
        check_real_array("x", [1e300, np.inf], lo=-1.0, hi=1.0)  # inf is not clipped
    with pytest.raises(ValueError, match="shape"):
        check_real_array("x", [[1.0], [1.0, 2.0]], (2,))


# --------------------------------------------------------------------------- seeds

NOT_INTEGER = st.one_of(
    st.floats(),
    st.text(max_size=4),
    st.booleans(),
    st.complex_numbers(),
    st.binary(max_size=4),
    st.just(np.float64(3.0)),
    st.just(np.bool_(True)),
    st.dictionaries(st.integers(0, 3), st.integers(0, 3), max_size=2),
)


@settings(max_examples=40, deadline=None)
@given(seed=NOT_INTEGER)
def test_a_non_integer_seed_is_a_type_error_and_changes_nothing_in_consensus(seed):
    e, f = consensus_pair()
    for env in (e, f):
        env.step(zero_actions(env))
    with pytest.raises(TypeError, match="seed must be None or a non-negative integer"):
        e.reset(seed=seed)
    assert same_parallel_step(e.step(zero_actions(e)), f.step(zero_actions(f)))
    # the generator of unseeded episodes did not move either
    e.reset()
    f.reset()
    assert e.episode_seed == f.episode_seed


@settings(max_examples=40, deadline=None)
@given(seed=st.one_of(NOT_INTEGER, st.lists(st.integers(0, 3), max_size=3)))
def test_a_non_integer_seed_is_a_type_error_and_changes_nothing_in_scheduling(seed):
    a, b = scheduling_pair()
    with pytest.raises(TypeError, match="seed must be None or a non-negative integer"):
        a.reset(seed=seed)
    act = np.linspace(-1, 1, N, dtype=np.float32)
    assert same_step(a.step(act), b.step(act))


@settings(max_examples=30, deadline=None)
@given(seed=NOT_INTEGER, position=st.integers(0, 1))
def test_a_non_integer_seed_is_a_type_error_and_changes_nothing_in_the_vector_env(seed, position):
    vec, ref = SchedulingVectorEnv(num_envs=2, network=NET), SchedulingVectorEnv(num_envs=2, network=NET)
    vec.reset(seed=4)
    ref.reset(seed=4)
    act = np.tile(np.linspace(-1, 1, N, dtype=np.float32), (2, 1))
    vec.step(act)
    ref.step(act)
    with pytest.raises(TypeError):
        vec.reset(seed=seed)
    seeds = [7, 7]
    seeds[position] = seed
    with pytest.raises(TypeError, match=rf"seed\[{position}\]"):
        vec.reset(seed=seeds)
    x, y = vec.step(act), ref.step(act)
    assert np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1])


@pytest.mark.parametrize("seed", [2**63, 2**64, 2**100])
def test_seeds_beyond_64_bits_work_as_in_gymnasium(seed):
    e = consensus_v0.parallel_env(network=NET, horizon=5)
    e.reset(seed=seed)
    assert e.episode_seed == seed and e.core_state.seeds == (seed,)
    # the run's streams are those of the seed, whatever its size
    z = run_streams(seed)[2].standard_normal(N)
    mean = np.array([t.x0_mean[0] for t in NET.types])[NET.type_index]
    std = np.array([np.sqrt(t.x0_cov[0, 0]) for t in NET.types])[NET.type_index]
    assert np.allclose(e.core_state.X[0, :, 0], mean + std * z)
    s = SchedulingEnv(network=NET)
    s.reset(seed=seed)
    assert s.np_random.bit_generator.state == channel_rng(seed).bit_generator.state
    vec = SchedulingVectorEnv(num_envs=2, network=NET)
    vec.reset(seed=seed)
    assert vec.np_random_seeds == (seed, seed + 1)
    # numpy integers are integers
    s.reset(seed=np.uint64(2**63))
    assert s.np_random.bit_generator.state == channel_rng(2**63).bit_generator.state


def test_negative_seeds_are_value_errors_and_change_nothing():
    e, f = consensus_pair()
    with pytest.raises(ValueError, match="non-negative"):
        e.reset(seed=-1)
    assert same_parallel_step(e.step(zero_actions(e)), f.step(zero_actions(f)))
    a, b = scheduling_pair()
    with pytest.raises(ValueError, match="non-negative"):
        a.reset(seed=-(2**70))
    act = np.zeros(N, np.float32)
    assert same_step(a.step(act), b.step(act))
    with pytest.raises(TypeError, match=r"seeds\[1\]"):
        ConsensusModel(NET, make_scheduler("matbp", NET)).reset([0, 1.5])


# --------------------------------------------------------------------------- AEC cycle


@pytest.mark.parametrize("make", [consensus_v0.raw_env, consensus_v0.env], ids=["raw_env", "env"])
@pytest.mark.parametrize(
    "bad, error",
    [
        (None, TypeError),
        ("fast", TypeError),
        (np.array([np.nan], np.float32), ValueError),
        (np.zeros(2, np.float32), ValueError),
    ],
    ids=["None", "string", "nan", "shape"],
)
@pytest.mark.parametrize("position", [0, 1, 2], ids=["first", "middle", "last"])
def test_a_bad_aec_action_fails_at_once_naming_the_agent_and_the_cycle_goes_on(make, bad, error, position):
    net = make_network(n_agents=3, capacity=1)
    a, b = make(network=net, horizon=10), make(network=net, horizon=10)
    a.reset(seed=0)
    b.reset(seed=0)
    ok = np.array([0.25], np.float32)
    for k in range(3):
        if k == position:
            agent = a.agent_selection
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # PettingZoo's clip wrapper may warn first
                with pytest.raises(error, match=agent):
                    a.step(bad)
            assert a.agent_selection == agent
        a.step(ok)
        b.step(ok)
    assert a.agent_selection == b.agent_selection == "agent_0"
    for agent in a.agents:
        assert np.array_equal(a.observe(agent), b.observe(agent))
        assert a.rewards[agent] == b.rewards[agent]


def test_dead_agents_still_step_with_none():
    e = consensus_v0.env(n_agents=3, capacity=1, horizon=1)
    e.reset(seed=0)
    for agent in e.agent_iter():
        _, _, term, trunc, _ = e.last()
        e.step(None if term or trunc else np.zeros(1, np.float32))
    assert e.agents == []


# --------------------------------------------------------------------------- episode end


def test_both_envs_raise_after_truncation_until_reset():
    s = gym.make("matbp/Scheduling-v0", network=NET, horizon=3)
    s.reset(seed=0)
    for _ in range(3):
        trunc = s.step(np.zeros(N, np.float32))[3]
    assert trunc
    for target in (s, s.unwrapped):
        with pytest.raises(RuntimeError, match="call reset"):
            target.step(np.zeros(N, np.float32))
    assert s.unwrapped._slot == 3
    s.reset(seed=0)
    assert s.step(np.zeros(N, np.float32))[4]["slot"] == 1
    e = consensus_v0.parallel_env(network=NET, horizon=3)
    e.reset(seed=0)
    for _ in range(3):
        truncs = e.step(zero_actions(e))[3]
    assert all(truncs.values()) and e.agents == []
    with pytest.raises(RuntimeError, match="call reset"):
        e.step({})
    e.reset(seed=0)
    assert e.step(zero_actions(e))[4]["agent_0"]["slot"] == 1


# --------------------------------------------------------------------------- network arguments


@pytest.mark.parametrize(
    "extra",
    [
        dict(n_agents=50),
        dict(capacity=3),
        dict(erasure_prob=0.5),
        dict(capacity_ratio=0.3),
        dict(preset="paper"),
        dict(counts=(4, 2, 2)),
        dict(agent_types=NET.types),
    ],
    ids=lambda d: next(iter(d)),
)
@pytest.mark.parametrize(
    "build",
    [
        lambda **kw: SchedulingEnv(**kw),
        lambda **kw: SchedulingVectorEnv(num_envs=2, **kw),
        lambda **kw: gym.make("matbp/Scheduling-v0", **kw),
        lambda **kw: consensus_v0.parallel_env(**kw),
    ],
    ids=["single", "vector", "gym.make", "consensus"],
)
def test_network_with_network_arguments_is_rejected(build, extra):
    name = next(iter(extra))
    with pytest.raises(ValueError, match=rf"network=.*{name}="):
        build(network=NET, **extra)
    assert build(network=NET).unwrapped.network is NET


@pytest.mark.parametrize("counts", [10, "334", 3.0, {0: 5}, np.array(5), [[5, 5]]])
def test_counts_that_are_not_a_sequence_are_a_type_error_naming_counts(counts):
    with pytest.raises(TypeError, match="counts must be a sequence of integers"):
        make_network(n_agents=10, counts=counts)
    with pytest.raises(TypeError, match="counts must be a sequence of integers"):
        SchedulingEnv(n_agents=10, capacity=2, counts=counts)


OVERFLOWING = AgentType(A=1e200, share=0.5, name="huge")


@pytest.mark.parametrize("counts", [(5, 5), (0, 10)], ids=["with agents", "without agents"])
@pytest.mark.parametrize(
    "build",
    [
        lambda **kw: SchedulingEnv(**kw),
        lambda **kw: consensus_v0.parallel_env(**kw),
        lambda **kw: SchedulingModel(make_network(**kw)),
        lambda **kw: make_scheduler("greedy-age", make_network(**kw)),
    ],
    ids=["scheduling", "consensus", "core", "scheduler"],
)
def test_a_type_whose_cost_overflows_is_named(build, counts):
    types = (OVERFLOWING, AgentType(A=0.5, share=0.5))
    with pytest.raises(ValueError) as info:
        build(n_agents=10, capacity=2, agent_types=types, counts=counts)
    message = str(info.value)
    assert "type 0 (huge)" in message and "tau = 1" in message
    assert "max_age must be in" not in message
    assert ("no agents" in message) == (counts[0] == 0)


def test_an_explicit_cap_too_large_names_the_type_and_the_largest_cap():
    fast = AgentType(A=3.0, share=1.0, name="fast")
    net = make_network(n_agents=4, capacity=1, agent_types=[fast])
    default = aoi_cap(net)
    # c(tau) ~ 9^tau / 8 * tau first exceeds 1e300 where 9^tau / 8 * tau > 1e300: a direct scan
    first = next(t for t in range(1, 2000) if t * sum(9.0**l for l in range(t)) > 1e300)
    with pytest.raises(ValueError, match=rf"type 0 \(fast\).*tau = {first}; use at most {default}"):
        SchedulingEnv(network=net, max_age=first)
    assert SchedulingEnv(network=net, max_age=first - 1).max_age == first - 1


# --------------------------------------------------------------------------- wrapper specs


def test_check_env_passes_on_the_normalized_env():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*different from the unwrapped version")
        check_env(NormalizeScheduling(gym.make("matbp/Scheduling-v0", network=NET, horizon=20)), skip_render_check=True)


@pytest.mark.parametrize("given", ["options", "object", "dict"])
def test_the_normalized_env_is_recreated_from_its_spec_with_the_same_transforms(given):
    base = gym.make("matbp/Scheduling-v0", n_agents=N, capacity=C, horizon=20)
    norm = SchedulingNormalization.for_env(base, knee=None, age_mode="linear")
    arg = {
        "options": dict(knee=None, age_mode="linear"),
        "object": dict(normalization=norm),
        "dict": dict(normalization=norm.as_dict()),
    }[given]
    wrapped = NormalizeScheduling(base, **arg)
    assert wrapped.normalization == norm
    spec = gym.envs.registration.EnvSpec.from_json(wrapped.spec.to_json())  # JSON-able
    again = gym.make(spec)
    assert isinstance(again, NormalizeScheduling) and again.normalization == norm
    rng = np.random.default_rng(0)
    o1, _ = wrapped.reset(seed=9)
    o2, _ = again.reset(seed=9)
    assert np.array_equal(o1, o2)
    for _ in range(20):
        act = rng.uniform(-1, 1, N).astype(np.float32)
        assert same_step(wrapped.step(act), again.step(act))


def test_the_vector_wrapper_records_its_transforms():
    vec = NormalizeSchedulingVector(SchedulingVectorEnv(num_envs=2, network=NET), knee=None)
    recorded = vec._saved_kwargs["normalization"]  # Gymnasium's record of the constructor's kwargs
    assert SchedulingNormalization.from_dict(json.loads(json.dumps(recorded))) == vec.normalization


# --------------------------------------------------------------------------- relaxed scheduler


def test_the_relaxed_scheduler_is_reported_infeasible_in_the_game():
    net = make_network(n_agents=20, capacity=5, erasure_prob=0.2)
    e = consensus_v0.parallel_env(network=net, scheduler="relaxed", horizon=60)
    assert e.enforces_capacity is False
    _, infos = e.reset(seed=0)
    over = []
    for _ in range(60):
        info = infos["agent_0"]
        assert info["over_capacity"] == (info["attempts"] > net.capacity)
        over.append(info["over_capacity"])
        assert all(i["over_capacity"] == info["over_capacity"] for i in infos.values())
        infos = e.step(zero_actions(e))[4]
    assert any(over)  # all agents start at age 0 and request together: more than C at once
    m = consensus_v0.parallel_env(network=net, scheduler="matbp", horizon=60)
    assert m.enforces_capacity is True
    _, infos = m.reset(seed=0)
    for _ in range(60):
        assert not infos["agent_0"]["over_capacity"]
        infos = m.step(zero_actions(m))[4]
    zero = make_controller("zero", net, 60)
    relaxed = ConsensusModel(net, make_scheduler("relaxed", net)).rollout(zero, 60, seeds=range(3))
    assert relaxed.max_attempts > net.capacity and not relaxed.feasible
    matbp = ConsensusModel(net, make_scheduler("matbp", net)).rollout(zero, 60, seeds=range(3))
    assert matbp.max_attempts <= net.capacity and matbp.feasible


# --------------------------------------------------------------------------- long horizons


def test_a_horizon_too_long_for_the_mfe_is_refused_before_any_work():
    net = make_network(n_agents=900, capacity_ratio=0.45)
    tracemalloc.start()
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"horizon = 1000000000 slots.*at most 1333332 slots"):
        make_controller("mfe", net, 10**9)
    elapsed = time.perf_counter() - start
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert elapsed < 1.0 and peak < 10 * 2**20  # the solve would take hours and ~100 GB
    # the limit is the documented one: (horizon + 1) x n_types x n values
    assert check_mfe_horizon(net, MFE_MAX_VALUES // 3 - 1) == MFE_MAX_VALUES // 3 - 1
    with pytest.raises(ValueError, match="too long"):
        check_mfe_horizon(net, MFE_MAX_VALUES // 3)
    plane = AgentType(A=np.eye(2), B=np.ones((2, 1)), C_W=np.eye(2), Q=np.eye(2), x0_cov=np.eye(2))
    two_dim = make_network(n_agents=4, capacity=1, agent_types=[plane])
    with pytest.raises(ValueError, match=f"at most {MFE_MAX_VALUES // 2 - 1} slots"):
        check_mfe_horizon(two_dim, MFE_MAX_VALUES // 2)
    assert make_controller("zero", net, 10**9) is not None  # nothing to precompute


def test_the_relaxed_game_is_reported_infeasible_by_the_harness_and_the_cli(capsys):
    from matbp_envs.cli import main
    from matbp_envs.evaluation.harness import evaluate_consensus

    net = make_network(n_agents=20, capacity=5, erasure_prob=0.2)
    relaxed = evaluate_consensus(net, "relaxed", "zero", seeds=range(3), horizon=40)
    matbp = evaluate_consensus(net, "matbp", "zero", seeds=range(3), horizon=40)
    assert not relaxed.feasible and relaxed.max_attempts > net.capacity
    assert matbp.feasible and matbp.max_attempts <= net.capacity
    assert relaxed.as_dict()["feasible"] is False and matbp.as_dict()["feasible"] is True
    flags = [
        "evaluate",
        "--env",
        "consensus",
        "--n-agents",
        "20",
        "--capacity",
        "5",
        "--runs",
        "3",
        "--horizon",
        "40",
        "--controller",
        "zero",
        "--scheduler",
    ]
    assert main(flags + ["relaxed"]) == 0
    text = capsys.readouterr().out
    line = next(ln for ln in text.splitlines() if "infeasible" in ln)
    assert f"up to {relaxed.max_attempts} attempts in a slot, C = 5" in line
    assert main(flags + ["matbp"]) == 0
    assert "infeasible" not in capsys.readouterr().out
    assert main(flags + ["relaxed", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["results"][0]["feasible"] is False


@pytest.mark.parametrize("name", ["u_max", "z_max"])
@pytest.mark.parametrize(
    "value, error, message",
    [
        (True, TypeError, "{name} must be a real number, got True"),
        ("5", TypeError, "{name} must be a real number, got '5'"),
        (float("nan"), ValueError, "{name} must be finite, got nan"),
        (0.0, ValueError, "{name} must be a positive finite float32 number, got 0.0"),
        (1e39, ValueError, "{name} must be a positive finite float32 number, got 1e+39"),
    ],
)
def test_the_consensus_bounds_are_positive_float32_numbers(name, value, error, message):
    with pytest.raises(error) as info:
        consensus_v0.parallel_env(network=NET, horizon=5, **{name: value})
    assert str(info.value) == message.format(name=name)


def test_a_render_mode_is_one_of_the_envs_modes_or_none():
    modes = list(SchedulingEnv.metadata["render_modes"])
    with pytest.raises(ValueError) as info:
        SchedulingEnv(network=NET, render_mode="depth_array")
    assert str(info.value) == f"render_mode must be one of {[None, *modes]}, got 'depth_array'"
    with pytest.raises(ValueError) as info:
        SchedulingVectorEnv(num_envs=2, network=NET, render_mode=True)
    assert str(info.value) == f"render_mode must be one of {[None, *modes]}, got True"
    modes = list(consensus_v0.ConsensusEnv.metadata["render_modes"])
    with pytest.raises(ValueError) as info:
        consensus_v0.parallel_env(network=NET, render_mode=["ansi"])
    assert str(info.value) == f"render_mode must be one of {[None, *modes]}, got ['ansi']"


@pytest.mark.parametrize(
    "scale, error", [(True, TypeError), (2.5, TypeError), ("2", TypeError), (0, ValueError), (-1, ValueError)]
)
def test_the_font_scale_is_a_positive_integer(scale, error):
    from matbp_envs.envs.rendering import draw_text

    img = np.zeros((20, 40, 3), np.uint8)
    with pytest.raises(error, match="^scale must be "):
        draw_text(img, 0, 0, "AB", (1, 1, 1), scale)
    assert not img.any()


def _aec_cycle(aec):
    """One action per agent of the AEC cycle (None for an agent that is done)."""
    a = aec.agent_selection
    aec.step(None if aec.terminations[a] or aec.truncations[a] else np.zeros(1))


@pytest.mark.parametrize(
    "make,step",
    [
        (lambda: SchedulingEnv(network=NET), lambda e: e.step(np.zeros(N, np.float32))),
        (lambda: SchedulingVectorEnv(num_envs=2, network=NET), lambda e: e.step(np.zeros((2, N), np.float32))),
        (lambda: consensus_v0.parallel_env(network=NET), lambda e: e.step({})),
        (lambda: consensus_v0.raw_env(network=NET), lambda e: e.step(np.zeros(1))),
        (lambda: consensus_v0.raw_env(network=NET), lambda e: e.step(None)),
    ],
    ids=["scheduling", "vector", "consensus", "aec", "aec-none"],
)
def test_every_env_refuses_a_step_before_reset(make, step):
    env = make()
    with pytest.raises(gym.error.ResetNeeded, match="call reset"):
        step(env)
    with pytest.raises(TypeError, match="seed"):  # and a refused reset does not count as one
        env.reset(seed=1.5)
    with pytest.raises(gym.error.ResetNeeded):
        step(env)


def test_the_aec_env_says_its_episode_ended():
    aec = consensus_v0.raw_env(network=NET, horizon=2)
    aec.reset(seed=0)
    while aec.agents:
        _aec_cycle(aec)
    with pytest.raises(RuntimeError, match="episode ended.*call reset"):
        aec.step(None)
    aec.reset(seed=0)
    _aec_cycle(aec)  # a new episode goes on


BAD_RESETS = [dict(seed=1.5), dict(seed=-1), dict(seed="1"), dict(seed=0, options="fast"), dict(options=[1])]


@pytest.mark.parametrize("bad", BAD_RESETS, ids=lambda b: repr(b))
def test_a_refused_reset_of_a_made_env_changes_nothing(bad):
    env, twin = gym.make("matbp/Scheduling-v0", network=NET), gym.make("matbp/Scheduling-v0", network=NET)
    with pytest.raises((TypeError, ValueError)):
        env.reset(**bad)
    for e in (env, twin):
        e.reset(seed=3)
    action = np.linspace(0, 1, N, dtype=np.float32)
    for _ in range(5):
        got, want = env.step(action), twin.step(action)
        assert np.array_equal(got[0], want[0]) and got[1:4] == want[1:4] and got[4] == want[4]
    with pytest.raises((TypeError, ValueError)):
        env.reset(**bad)  # mid-episode: the episode goes on
    assert env.step(action)[4] == twin.step(action)[4]


@pytest.mark.parametrize("bad", BAD_RESETS, ids=lambda b: repr(b))
def test_a_refused_reset_of_the_game_and_the_vector_env_changes_nothing(bad):
    game, twin = consensus_v0.parallel_env(network=NET), consensus_v0.parallel_env(network=NET)
    for e in (game, twin):
        e.reset(seed=4)
        e.step(zero_actions(e))
    with pytest.raises((TypeError, ValueError)):
        game.reset(**bad)
    got, want = game.step(zero_actions(game)), twin.step(zero_actions(twin))
    assert got[1] == want[1] and got[4] == want[4] and game.episode_seed == twin.episode_seed
    vec, vtwin = SchedulingVectorEnv(num_envs=2, network=NET), SchedulingVectorEnv(num_envs=2, network=NET)
    for e in (vec, vtwin):
        e.reset(seed=5)
    with pytest.raises((TypeError, ValueError)):
        vec.reset(**bad)
    action = np.tile(np.linspace(0, 1, N, dtype=np.float32), (2, 1))
    got, want = vec.step(action), vtwin.step(action)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
