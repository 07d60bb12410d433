"""The batched consensus core (ConsensusModel) against direct recomputations of the same game."""

from __future__ import annotations

import pickle
import warnings

import numpy as np
import pytest
from two_d_types import two_d_types

from matbp_envs.core.backend import numba_available
from matbp_envs.core.consensus import NOISE_BLOCK, STATE_BOUND, ConsensusModel, with_initial_state
from matbp_envs.core.streams import channel_rng, noise_rng, scheduler_rng
from matbp_envs.model import AgentType, make_network
from matbp_envs.policies.controllers import make_controller
from matbp_envs.policies.schedulers import make_scheduler
from matbp_envs.theory.mfe import AssumptionWarning

needs_numba = pytest.mark.skipif(not numba_available(), reason="the compiled core needs numba")
BACKENDS = ["numpy", pytest.param("numba", marks=needs_numba)]


def scalar_network(kind="paper", n_agents=13, capacity=4, erasure_prob=0.3):
    """Scalar types; "no-input": B = 0 for every type (A = 0 for one), so U moves nothing."""
    if kind == "paper":
        return make_network(n_agents=n_agents, capacity=capacity, erasure_prob=erasure_prob, counts=(1, 7, 5))
    if kind == "shared":  # B, Q, C_W shared by the types, with B = Q = 1 and C_W = 4 (sd 2)
        types = [AgentType(A=0.8, B=1.0, C_W=4.0, R=1.0, share=0.5), AgentType(A=1.1, B=1.0, C_W=4.0, R=3.0, share=0.5)]
        return make_network(n_agents=n_agents, capacity=capacity, erasure_prob=erasure_prob, agent_types=types)
    types = [
        AgentType(A=0.0, B=0.0, C_W=0.5, R=2.0, x0_mean=1.5, x0_cov=0.7, share=0.5),
        AgentType(A=0.9, B=0.0, C_W=1.3, Q=2.0, x0_mean=-1.0, share=0.5),
    ]
    return make_network(n_agents=n_agents, capacity=capacity, erasure_prob=erasure_prob, agent_types=types)


def per_agent(network, field):
    """The scalar ``field`` (A, B, Q, ...) of each agent's type, agents ordered by type."""
    return np.array([float(np.asarray(getattr(t, field)).reshape(-1)[0]) for t in network.types])[network.type_index]


class AgeFeedback:
    """U = -0.4 Z + 0.05 age + 0.1 cos(k): depends on the age, so a missing age shows."""

    def __init__(self):
        self.resets = []

    def reset(self, n_runs):
        self.resets.append(n_runs)

    def control(self, z, age, k):
        return -0.4 * z + 0.05 * age[..., None] + 0.1 * np.cos(k)


def manual_trace(model, controller, seeds, slots):
    """Slot costs (slots, R, N) and outcomes of an explicit observe / apply loop."""
    st = model.reset(seeds=seeds)
    costs, outcomes = [], []
    for k in range(slots):
        out = model.observe(st)
        costs.append(model.apply(st, controller.control(st.Z, st.age, k)).copy())
        outcomes.append(out)
    return np.array(costs), outcomes


# ----------------------------------------------------------------------------- one slot


def vector_network(erasure_prob=0.3):
    """Two 2-d types: off-diagonal A, Q, C_W, a zero entry in B, a singular x0_cov."""
    v1, v2 = two_d_types()
    a = v1.replace(x0_cov=[[0.09, 0.27], [0.27, 0.81]])  # rank one: its eigh gives an eigenvalue of -1e-17
    b = v2.replace(B=[[0.4], [0.0]], x0_cov=np.diag([0.3, 2.0]))
    return make_network(n_agents=9, capacity=3, erasure_prob=erasure_prob, agent_types=[a, b])


def psd_root(m):
    """The lower-triangular root L L^T = M of a 1 x 1 or 2 x 2 PSD matrix in closed form (the
    noise is drawn as L z, z standard normal)."""
    if m.shape == (1, 1):
        return np.sqrt(m)
    l00 = np.sqrt(m[0, 0])
    l10 = m[1, 0] / l00 if l00 > 0 else 0.0
    return np.array([[l00, 0.0], [l10, np.sqrt(max(m[1, 1] - l10 * l10, 0.0))]])


def per_agent_matrix(network, field):
    """Each agent's ``field`` (A, B, ...) as a matrix, (N, p, q); the root of the covariances."""
    mats = []
    for t in network.types:
        m = np.atleast_2d(np.asarray(getattr(t, field), dtype=float))
        mats.append(psd_root(m) if field in ("C_W", "x0_cov") else m)
    return np.stack(mats)[network.type_index]


def two_input_network():
    """Two 2-d types with m = 2: B's first row reads only the second input, R diagonal."""
    a = AgentType(
        A=[[0.9, 0.2], [-0.1, 1.0]],
        B=[[0.0, 0.5], [0.2, 0.0]],
        C_W=[[1.0, 0.0], [0.0, 2.0]],
        Q=[[1.0, 0.0], [0.0, 0.5]],
        R=[[1.0, 0.0], [0.0, 2.0]],
        x0_mean=[0.5, 1.0],
        x0_cov=np.eye(2),
        share=0.5,
    )
    return make_network(
        n_agents=8, capacity=3, erasure_prob=0.3, agent_types=[a, a.replace(A=[[1.1, 0.0], [0.0, 0.7]])]
    )


class VectorFeedback(AgeFeedback):
    def control(self, z, age, k):
        return -0.3 * z[..., :1] + 0.2 * z[..., -1:] + 0.05 * age[..., None] + 0.1 * np.cos(k)


class TwoInputFeedback(AgeFeedback):
    def control(self, z, age, k):
        return -0.3 * z[..., ::-1] + 0.05 * age[..., None] + 0.1 * np.cos(k)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("kind", ["paper", "no-input", "shared", "vector", "two-input"])
def test_slots_follow_the_game_recursion(backend, kind):
    """X, Z, ages and costs against the recursion of the game written out per agent, with the
    noise drawn again from each run's noise stream and the deliveries the scheduler made."""
    net = {"vector": vector_network, "two-input": two_input_network}.get(kind, lambda: scalar_network(kind))()
    model = ConsensusModel(net, make_scheduler("matbp", net), core=backend)
    A, B, Q, R, S_w, S_0 = (per_agent_matrix(net, f) for f in ("A", "B", "Q", "R", "C_W", "x0_cov"))
    N, n = net.n_agents, A.shape[1]
    x0_mean = np.stack([np.broadcast_to(t.x0_mean, (n,)) for t in net.types])[net.type_index]
    seeds = [4, 11]
    ctl = {"vector": VectorFeedback, "two-input": TwoInputFeedback}.get(kind, AgeFeedback)()
    st = model.reset(seeds=seeds)
    gens = [noise_rng(s) for s in seeds]
    x = np.array([np.einsum("aij,aj->ai", S_0, g.standard_normal((N, n))) + x0_mean for g in gens])
    z = np.broadcast_to(x0_mean, x.shape).copy()
    u_prev = np.zeros((len(seeds), N, B.shape[2]))
    age = np.zeros((len(seeds), N), dtype=np.int64)
    tol = {"rtol": 1e-12, "atol": 1e-13}
    for k in range(NOISE_BLOCK + 5):  # into the second noise block
        if k % NOISE_BLOCK == 0:
            w = np.array([np.einsum("aij,taj->tai", S_w, g.standard_normal((NOISE_BLOCK, N, n))) for g in gens])
        out = model.observe(st)
        if k > 0:
            z = np.einsum("aij,raj->rai", A, z) + np.einsum("aij,raj->rai", B, u_prev)
        z = np.where(out.delivered[..., None], x, z)
        age = np.where(out.delivered, 0, np.minimum(age + 1, model.max_age))
        np.testing.assert_allclose(st.Z, z, **tol)
        assert np.array_equal(st.age, age)
        u = ctl.control(st.Z, st.age, k)
        cost = model.apply(st, u)
        d = x - x.mean(axis=1, keepdims=True)
        expect = np.einsum("rai,aij,raj->ra", d, Q, d) + np.einsum("rai,aij,raj->ra", u, R, u)
        np.testing.assert_allclose(cost, expect, **tol)
        x = np.einsum("aij,raj->rai", A, x) + np.einsum("aij,raj->rai", B, u) + w[:, k % NOISE_BLOCK]
        np.testing.assert_allclose(st.X, x, **tol)
        u_prev = u


# ----------------------------------------------------------------------------- rollout


@pytest.mark.parametrize("backend", BACKENDS)
def test_rollout_statistics_are_the_slot_averages_after_burn_in(backend):
    net = scalar_network("paper")  # a type of one agent: its mean is its own cost
    model = ConsensusModel(net, make_scheduler("matbp", net), core=backend)
    seeds, horizon, burn_in = [3, 8, 21], 17, 6
    costs, outs = manual_trace(model, AgeFeedback(), seeds, burn_in + horizon)
    ctl = AgeFeedback()
    runs = model.rollout(ctl, horizon, seeds, burn_in=burn_in)
    assert ctl.resets == [3]
    window = costs[burn_in:]  # (horizon, R, N)
    bounds = np.cumsum((0,) + net.counts)
    by_type = np.stack(
        [window[:, :, lo:hi].sum(axis=(0, 2)) / ((hi - lo) * horizon) for lo, hi in zip(bounds, bounds[1:])], axis=1
    )
    np.testing.assert_allclose(runs.mean_cost_by_type, by_type, rtol=1e-12)
    np.testing.assert_allclose(runs.mean_cost, window.mean(axis=(0, 2)), rtol=1e-12)
    attempts = np.array([o.attempts for o in outs])
    deliveries = np.array([o.deliveries for o in outs])
    np.testing.assert_allclose(runs.attempts_per_slot, attempts[burn_in:].mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(runs.deliveries_per_slot, deliveries[burn_in:].mean(axis=0), rtol=1e-12)
    assert deliveries[burn_in:].sum() > 0
    # the most attempts in any slot, burn-in included (the capacity holds at every slot)
    assert runs.run_max_attempts.dtype == np.int64
    assert np.array_equal(runs.run_max_attempts, attempts.max(axis=0))
    assert runs.max_attempts == attempts.max()
    assert runs.seeds == (3, 8, 21) and (runs.horizon, runs.burn_in) == (horizon, burn_in)
    assert runs.capacity == net.capacity == 4 and runs.enforces_capacity and runs.feasible


@pytest.mark.parametrize("backend", BACKENDS)
def test_rollout_without_burn_in_averages_every_slot(backend):
    net = scalar_network("paper")
    model = ConsensusModel(net, make_scheduler("greedy-age", net), core=backend)
    costs, _ = manual_trace(model, AgeFeedback(), [5, 6], 9)
    runs = model.rollout(AgeFeedback(), 9, [5, 6])
    assert runs.burn_in == 0
    np.testing.assert_allclose(runs.mean_cost, costs.mean(axis=(0, 2)), rtol=1e-12)
    one = model.rollout(AgeFeedback(), 1, [5, 6])  # the shortest horizon: slot 0 alone
    np.testing.assert_allclose(one.mean_cost, costs[0].mean(axis=1), rtol=1e-12)


def test_rollout_drives_a_plain_callable_with_the_observed_age():
    net = scalar_network("paper")
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    seen = []

    def control(z, age, k):
        seen.append(age.copy())
        return AgeFeedback().control(z, age, k)

    runs = model.rollout(control, 12, [2])
    costs, outs = manual_trace(model, AgeFeedback(), [2], 12)
    np.testing.assert_allclose(runs.mean_cost, costs.mean(axis=(0, 2)), rtol=1e-12)
    age = np.zeros((1, net.n_agents), dtype=np.int64)
    for k, out in enumerate(outs):  # the age next to Z_k is tau_{k+1}, after slot k's delivery
        age = np.where(out.delivered, 0, np.minimum(age + 1, model.max_age))
        assert np.array_equal(seen[k], age)


@pytest.mark.parametrize(
    "kw,error,message",
    [
        ({"horizon": 0}, ValueError, "horizon must be >= 1, got 0"),
        ({"horizon": 2.5}, TypeError, "horizon must be an integer, got 2.5"),
        ({"burn_in": -1}, ValueError, "burn_in must be >= 0, got -1"),
        ({"burn_in": "3"}, TypeError, "burn_in must be an integer, got '3'"),
    ],
)
def test_rollout_rejects_bad_horizon_and_burn_in(kw, error, message):
    net = scalar_network("paper")
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    args = {"horizon": 5, "burn_in": 0} | kw
    with pytest.raises(error) as info:
        model.rollout(AgeFeedback(), args["horizon"], [0], burn_in=args["burn_in"])
    assert str(info.value) == message


def test_rollout_under_the_relaxed_scheduler_is_not_feasible():
    net = scalar_network("paper", capacity=2)
    model = ConsensusModel(net, make_scheduler("relaxed", net), core="numpy")
    runs = model.rollout(AgeFeedback(), 30, [1, 2])
    assert runs.capacity == 2 and not runs.enforces_capacity and not runs.feasible


# ----------------------------------------------------------------------------- which core runs


def refuse(*args, **kwargs):
    raise AssertionError("a path that must not run here ran")


def test_the_numpy_core_never_runs_the_compiled_rollout(monkeypatch):
    if numba_available():
        from matbp_envs.core import kernels

        monkeypatch.setattr(kernels, "game_rollout", refuse)
    net = scalar_network("paper")
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    ctl = make_controller("zero", net, 10)
    runs = model.rollout(ctl, 10, [1, 2])
    costs, _ = manual_trace(model, ctl, [1, 2], 10)
    np.testing.assert_allclose(runs.mean_cost, costs.mean(axis=(0, 2)), rtol=1e-12)


class AgeScores:
    """A scheduler that reads raw streams (so its scores are trusted) but has no score rule."""

    raw_stream_scores = True

    def scores(self, age, stream):
        return (np.minimum(age, 20) / 20.0).astype(np.float32)


@needs_numba
def test_a_trusted_scheduler_without_a_rule_runs_slot_by_slot(monkeypatch):
    from matbp_envs.core import kernels

    net = scalar_network("paper")
    ctl = make_controller("zero", net, 40)
    ref = ConsensusModel(net, AgeScores(), core="numpy").rollout(ctl, 40, [1, 2])
    monkeypatch.setattr(kernels, "game_rollout", refuse)
    fast = ConsensusModel(net, AgeScores(), core="numba").rollout(ctl, 40, [1, 2])
    assert np.array_equal(ref.mean_cost_by_type, fast.mean_cost_by_type)
    assert np.array_equal(ref.run_max_attempts, fast.run_max_attempts)


@needs_numba
@pytest.mark.parametrize("shared", ["channel", "scheduler", "noise"])
def test_runs_sharing_any_generator_step_slot_by_slot(monkeypatch, shared):
    from matbp_envs.core import kernels

    net = scalar_network("paper")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        ctl = make_controller("mfe", net, 40)

    def streams():
        one = np.random.default_rng(9)
        out = []
        for s in (1, 2):
            run = {"channel": channel_rng(s), "scheduler": scheduler_rng(s), "noise": noise_rng(s)}
            run[shared] = one
            out.append((run["channel"], run["scheduler"], run["noise"]))
        return out

    ref = ConsensusModel(net, make_scheduler("random", net), core="numpy").rollout(ctl, 40, streams=streams())
    monkeypatch.setattr(kernels, "game_rollout", refuse)
    fast = ConsensusModel(net, make_scheduler("random", net), core="numba").rollout(ctl, 40, streams=streams())
    assert np.array_equal(ref.mean_cost_by_type, fast.mean_cost_by_type)
    assert np.array_equal(ref.attempts_per_slot, fast.attempts_per_slot)


# ----------------------------------------------------------------------------- controls, buffers, bound


def test_apply_without_the_check_takes_the_control_as_float64(monkeypatch):
    net = scalar_network("paper")
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    U = np.random.default_rng(0).normal(0.0, 3.0, (2, 13, 1)).astype(np.float32)
    checked, unchecked = model.reset(seeds=[0, 1]), model.reset(seeds=[0, 1])
    costs = []
    for st, check in ((checked, True), (unchecked, False)):
        model.observe(st)
        if not check:  # the check is skipped, not only passed
            monkeypatch.setattr(model, "check_control", refuse)
        costs.append(model.apply(st, U, check=check))
    assert np.array_equal(costs[0], costs[1]) and np.array_equal(checked.X, unchecked.X)
    assert checked.observed is False and unchecked.k == 1


def test_check_control_shape_and_dtype():
    net = scalar_network("paper")
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    st = model.reset(seeds=[0, 1])
    with pytest.raises(ValueError) as info:
        model.check_control(st, np.zeros((2, 13)))
    assert str(info.value) == "U must have shape (2, 13, 1), got (2, 13)"
    for dtype in (np.float32, np.int64):
        assert model.check_control(st, np.ones((2, 13, 1), dtype=dtype)).dtype == np.float64
    U = np.ones((2, 13, 1))
    assert model.check_control(st, U) is U  # a float64 control is used as it is, not copied


def test_work_arrays_follow_the_number_of_runs():
    net = scalar_network("paper")
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    ctl = AgeFeedback()
    alone = [model.rollout(ctl, 8, [s]).mean_cost[0] for s in (4, 5, 6)]
    together = model.rollout(ctl, 8, [4, 5, 6]).mean_cost  # after R = 1: the arrays grow
    assert np.array_equal(together, alone)
    assert model.rollout(ctl, 8, [6]).mean_cost[0] == alone[2]
    # a scratch array is kept for the next call of the same shape
    buf = model._buffer("probe", (3, 13))
    assert model._buffer("probe", (3, 13)) is buf
    assert model._buffer("probe", (2, 13)).shape == (2, 13)


def test_an_unpickled_model_runs_the_same_game():
    net = scalar_network("paper")
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    before = model.rollout(AgeFeedback(), 8, [1, 2]).mean_cost
    twin = pickle.loads(pickle.dumps(model))
    assert np.array_equal(twin.rollout(AgeFeedback(), 8, [1, 2]).mean_cost, before)


def bound_network(a, signs):
    """One scalar type per sign, states starting at sign * STATE_BOUND exactly."""
    types = [AgentType(A=a, B=0.0, x0_mean=s * STATE_BOUND, x0_cov=0.0, share=1 / len(signs)) for s in signs]
    return make_network(n_agents=6, capacity=2, erasure_prob=0.2, agent_types=types)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_state_beyond_the_bound_on_one_side_is_clipped(backend, sign):
    # A = 2 doubles states at the bound (noise of variance 1 is below their ulp)
    net = bound_network(2.0, [sign])
    model = ConsensusModel(net, make_scheduler("matbp", net), core=backend)
    st = model.reset(seeds=[0])
    for k in range(3):
        model.observe(st)
        assert np.array_equal(st.Z, np.full_like(st.Z, sign * STATE_BOUND))
        model.apply(st, np.ones((1, 6, 1)))
        assert np.array_equal(st.X, np.full_like(st.X, sign * STATE_BOUND))


def test_the_clip_runs_only_for_states_beyond_the_bound(monkeypatch):
    calls = []
    clip = np.clip

    def counting_clip(*args, **kwargs):
        calls.append(1)
        return clip(*args, **kwargs)

    # states at +-STATE_BOUND exactly, A = 1: within the bound, never clipped
    net = bound_network(1.0, [1.0, -1.0])
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    monkeypatch.setattr(np, "clip", counting_clip)
    model.rollout(make_controller("zero", net, 5), 5, [0])
    assert not calls
    # A = 1.5: beyond it from the first slot, the clip runs
    net = bound_network(1.5, [1.0, -1.0])
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    model.rollout(make_controller("zero", net, 5), 5, [0])
    assert calls


# ----------------------------------------------------------------------------- bad input


def test_bad_initial_state_laws_are_refused_by_name():
    net = scalar_network("paper")
    sched = make_scheduler("matbp", net)
    cases = [
        ({"x0_mean": [1.0, 2.0]}, "x0_mean must be a scalar or have one entry per type (3), got 2 entries"),
        ({"x0_std": 1.0, "x0_cov": 1.0}, "give x0_std or x0_cov, not both"),
        ({"x0_std": [1.0, -0.5, 2.0]}, "x0_std must be finite and >= 0, got -0.5 for type 1"),
        ({"x0_std": [1, -1, 2]}, "x0_std must be finite and >= 0, got -1.0 for type 1"),  # as floats
        ({"x0_std": [1.0, 2.0]}, "x0_std must be a scalar or have one entry per type (3), got 2 entries"),
        ({"x0_cov": [1.0, 2.0]}, "x0_cov must be a scalar or have one entry per type (3), got 2 entries"),
        ({"x0_std": [1.0, 1.0, np.inf]}, "x0_std must be finite and >= 0, got inf for type 2"),
    ]
    for kw, message in cases:
        with pytest.raises(ValueError) as info:
            ConsensusModel(net, sched, **kw)
        assert str(info.value) == message
    with pytest.raises(ValueError) as info:
        ConsensusModel(net, sched, z_prior="last")
    assert str(info.value) == "z_prior must be one of ['mean', 'zero'], got 'last'"


def test_bad_schedulers_are_refused_with_what_is_allowed():
    net = scalar_network("paper")
    with pytest.raises(TypeError) as info:
        ConsensusModel(net, "matbp")
    assert str(info.value) == (
        "scheduler must be an object with scores(age, rngs) or a callable f(age, rngs) (names resolve "
        "with matbp_envs.policies.make_scheduler); got 'matbp'"
    )
    with pytest.raises(TypeError) as info:
        ConsensusModel(net, 42)  # neither an object with scores nor a callable
    assert str(info.value).endswith("make_scheduler); got 42")
    with pytest.raises(ValueError) as info:
        ConsensusModel(net, make_scheduler("matbp", make_network(n_agents=20)))
    assert str(info.value) == "the scheduler was built for N = 20 agents, the game has N = 13"
    with pytest.raises(ValueError) as info:
        ConsensusModel(net, make_scheduler("matbp", net, max_age=5), max_age=9)
    assert str(info.value) == (
        "the scheduler was built for max_age = 5, below the game's AoI cap 9: build it with max_age=9 "
        "or give the game max_age=5"
    )
    ConsensusModel(net, make_scheduler("matbp", net, max_age=9), max_age=5)  # a higher cap is fine


def test_bad_seeds_streams_and_slot_order_are_refused():
    net = scalar_network("paper")
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    cases = [
        ({}, ValueError, "give seeds or streams (one entry per run)"),
        ({"seeds": [1], "streams": [(1, 2, 3)]}, ValueError, "give seeds or streams (one entry per run)"),
        ({"seeds": [3, None]}, TypeError, "seeds[1] must be a non-negative integer, got None"),
        ({"seeds": [3, 4, 1.5]}, TypeError, "seeds[2] must be a non-negative integer, got 1.5"),
        ({"seeds": [3, -1]}, ValueError, "seeds[1] must be a non-negative integer, got -1"),
        ({"seeds": []}, ValueError, "need at least one run; streams are (channel, scheduler, noise) triples"),
        (
            {"streams": [(channel_rng(1), scheduler_rng(1))]},
            ValueError,
            "need at least one run; streams are (channel, scheduler, noise) triples",
        ),
    ]
    for kw, error, message in cases:
        with pytest.raises(error) as info:
            model.reset(**kw)
        assert str(info.value) == message
    st = model.reset(seeds=[1])
    with pytest.raises(RuntimeError) as info:
        model.apply(st, np.zeros((1, 13, 1)))
    assert str(info.value) == "slot 0 is not observed yet: call observe first"
    model.observe(st)
    with pytest.raises(RuntimeError) as info:
        model.observe(st)
    assert str(info.value) == "slot 0 is already observed: apply a control first"
    model.apply(st, np.zeros((1, 13, 1)))
    model.observe(st)
    with pytest.raises(RuntimeError, match="^slot 1 is already observed"):
        model.observe(st)


def test_user_scheduler_scores_are_checked_by_name():
    net = scalar_network("paper")
    model = ConsensusModel(net, lambda age, rngs: np.zeros(age.shape[1]), core="numpy")
    st = model.reset(seeds=[1])
    with pytest.raises(ValueError) as info:
        model.observe(st)
    assert str(info.value) == "scheduler scores must have shape (1, 13), got (13,)"
    seen = []
    model = ConsensusModel(net, lambda age, rngs: seen.append(rngs) or np.zeros(age.shape), core="numpy")
    st = model.reset(seeds=[1, 2])
    model.observe(st)
    assert seen == [st.scheduler_rngs] and seen[0] is st.scheduler_rngs  # the runs' own generators


# ----------------------------------------------------------------------------- initial law, capacity rule, reset


def test_with_initial_state_replaces_only_what_it_is_given():
    net = vector_network()
    net = make_network(n_agents=9, capacity=3, erasure_prob=(0.1, 0.4), agent_types=net.types)
    assert with_initial_state(net) is net
    a, b = net.types
    out = with_initial_state(net, x0_mean=[None, [3.0, 4.0]], x0_std=[[1.0, 2.0], None])
    assert (out.counts, out.capacity, out.erasure_prob) == (net.counts, 3, (0.1, 0.4))
    assert np.array_equal(out.types[0].x0_mean, a.x0_mean) and np.array_equal(out.types[1].x0_mean, [3.0, 4.0])
    assert np.array_equal(out.types[0].x0_cov, np.diag([1.0, 4.0]))  # std^2 per coordinate
    assert np.array_equal(out.types[1].x0_cov, b.x0_cov)
    out = with_initial_state(net, x0_std=[None, [1.0, 2.0]])  # a None before a given entry
    assert out.types[0] is a and np.array_equal(out.types[1].x0_cov, np.diag([1.0, 4.0]))
    assert with_initial_state(net, x0_mean=[None, 1.0]).types[0] is a  # an unchanged type is kept
    out = with_initial_state(net, x0_mean=2.0, x0_std=3.0)
    for t in out.types:
        assert np.array_equal(t.x0_mean, [2.0, 2.0]) and np.array_equal(t.x0_cov, 9.0 * np.eye(2))
    assert np.array_equal(with_initial_state(net, x0_std=0.0).types[1].x0_cov, np.zeros((2, 2)))
    out = with_initial_state(net, x0_cov=[0.5, [[2.0, 0.3], [0.3, 1.0]]])
    assert np.array_equal(out.types[0].x0_cov, 0.5 * np.eye(2))
    assert np.array_equal(out.types[1].x0_cov, [[2.0, 0.3], [0.3, 1.0]])
    out = with_initial_state(net, x0_cov=[None, 4.0])
    assert np.array_equal(out.types[0].x0_cov, a.x0_cov) and np.array_equal(out.types[1].x0_cov, 4 * np.eye(2))
    # the model draws X_0 from the replaced law: x0_std = 0 puts every agent at its mean
    model = ConsensusModel(net, make_scheduler("matbp", net), x0_mean=[[1.0, 2.0], -3.0], x0_std=0.0)
    X = model.reset(seeds=[1, 2]).X
    assert np.array_equal(X, np.broadcast_to(np.repeat([[1.0, 2.0], [-3.0, -3.0]], net.counts, axis=0), X.shape))


def test_the_capacity_rule_is_the_schedulers_unless_told():
    net = scalar_network("paper", erasure_prob=0.0)
    # greedy-age requests every agent: under the rule, C per slot; without it, all N
    for sched, enforce, expected in [
        ("greedy-age", None, True),
        ("greedy-age", False, False),
        ("relaxed", None, False),
        ("relaxed", True, True),
    ]:
        model = ConsensusModel(net, make_scheduler(sched, net), enforce_capacity=enforce, core="numpy", max_age=7)
        assert model.scheduling.enforce_capacity is expected
        assert (model.scheduling.core, model.max_age, model.scheduling.max_age) == ("numpy", 7, 7)
        if sched == "greedy-age":
            runs = model.rollout(AgeFeedback(), 5, [1])
            assert runs.max_attempts == (net.capacity if expected else net.n_agents)
    # a scheduler object that does not say follows the rule
    assert ConsensusModel(net, AgeScores()).scheduling.enforce_capacity is True
    assert ConsensusModel(net, lambda age, rngs: np.ones(age.shape, np.float32)).scheduling.enforce_capacity


class CountingScheduler:
    """Scores from the age; counts its resets."""

    def __init__(self):
        self.resets = []

    def reset(self, n_runs):
        self.resets.append(n_runs)

    def scores(self, age, rngs):
        assert isinstance(rngs, list) and len(rngs) == age.shape[0]
        return (np.minimum(age, 20) / 20.0).astype(np.float32)


@pytest.mark.parametrize("z_prior", ["mean", "zero"])
def test_reset_starts_every_run_at_slot_zero(z_prior):
    net = scalar_network("paper")
    sched = CountingScheduler()
    model = ConsensusModel(net, sched, core="numpy", x0_mean=[1.0, -2.0, 3.0], z_prior=z_prior)
    big = 2**70  # a seed of any size, exact
    st = model.reset(seeds=np.array([[5], [big]], dtype=object))
    assert st.seeds == (5, big) and sched.resets == [2]
    x0_mean = np.repeat([1.0, -2.0, 3.0], net.counts)
    x0_sd = np.sqrt(per_agent(net, "x0_cov"))
    for r, s in enumerate((5, big)):
        np.testing.assert_allclose(st.X[r, :, 0], x0_sd * noise_rng(s).standard_normal((13, 1))[:, 0] + x0_mean)
        assert st.channel_rngs[r].bit_generator.state == channel_rng(s).bit_generator.state
        assert st.scheduler_rngs[r].bit_generator.state == scheduler_rng(s).bit_generator.state
    assert np.array_equal(st.Z[..., 0], np.broadcast_to(x0_mean if z_prior == "mean" else 0.0, (2, 13)))
    assert np.array_equal(st.U_prev, np.zeros((2, 13, 1))) and np.array_equal(st.age, np.zeros((2, 13)))
    assert st.age.dtype == np.int64 and st.k == 0 and st.observed is False and st.outcome is None
    assert st.scheduler_stream is None and st.noise.shape == (2, NOISE_BLOCK, 13, 1) and st.n_runs == 2
    # streams: the runs' generators as given, no seeds
    gens = [(channel_rng(7), scheduler_rng(7), noise_rng(7))]
    st = model.reset(streams=gens)
    assert st.seeds is None and st.channel_rngs[0] is gens[0][0] and st.scheduler_rngs[0] is gens[0][1]
    assert st.noise_rngs[0] is gens[0][2] and sched.resets == [2, 1]
    np.testing.assert_allclose(st.X[0, :, 0], x0_sd * noise_rng(7).standard_normal((13, 1))[:, 0] + x0_mean)
    # a reference scheduler reads a raw stream of width N over the scheduler generators
    model = ConsensusModel(net, make_scheduler("random", net), core="numpy")
    st = model.reset(seeds=[3])
    assert st.scheduler_stream is not None and st.scheduler_stream.width == 13


def counting(monkeypatch, module, name):
    """Count the calls of module.name (still calling it)."""
    calls = []
    fn = getattr(module, name)

    def spy(*args, **kwargs):
        calls.append(1)
        return fn(*args, **kwargs)

    monkeypatch.setattr(module, name, spy)
    return calls


@pytest.mark.parametrize("backend", BACKENDS)
def test_each_backend_runs_its_own_slot(monkeypatch, backend):
    """The numba core runs the compiled slot and noise kernels, the numpy core none of them."""
    net = scalar_network("paper")
    model = ConsensusModel(net, make_scheduler("matbp", net), core=backend)
    ctl = AgeFeedback()
    names = ("consensus_observe", "consensus_apply", "fill_standard_normal")
    calls = {}
    if numba_available():
        from matbp_envs.core import kernels

        for name in names:
            if backend == "numba":
                calls[name] = counting(monkeypatch, kernels, name)
            else:
                monkeypatch.setattr(kernels, name, refuse)
    st = model.reset(seeds=[1, 2])
    for k in range(NOISE_BLOCK + 1):
        out = model.observe(st)
        assert out.cost is None  # the AoI cost is not the game's: not computed
        assert st.observed is True and st.outcome is out
        model.apply(st, ctl.control(st.Z, st.age, k))
        assert st.observed is False
    if backend == "numba":
        assert [len(calls[n]) for n in names] == [NOISE_BLOCK + 1, NOISE_BLOCK + 1, 2]  # two noise blocks


def test_agent_coefficients_are_floats_when_shared_and_zero_entries_are_skipped():
    net = two_input_network()  # A differs between the types, B is shared and has zeros
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    assert [b for b, _ in model.B.terms[0]] == [1] and [b for b, _ in model.B.terms[1]] == [0]
    assert model.B.terms[0][0][1] == 0.5 and isinstance(model.B.terms[0][0][1], float)
    c = model.A.terms[0][0][1]  # A[0, 0]: 0.9 for type 0, 1.1 for type 1
    assert isinstance(c, np.ndarray) and np.array_equal(c, np.repeat([0.9, 1.1], net.counts))
    # a control so large that ||U||_R^2 overflows costs inf (a skipped zero entry adds no 0 * inf)
    st = model.reset(seeds=[1])
    model.observe(st)
    with np.errstate(over="ignore"):
        cost = model.apply(st, np.full((1, 8, 2), 1e200))
    assert np.all(cost == np.inf)


@needs_numba
def test_the_compiled_rollout_runs_whole_and_gives_the_slot_by_slot_statistics(monkeypatch):
    net = scalar_network("paper")  # a type of one agent
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        ctl = make_controller("mfe", net, 30)
    ref = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    costs, outs = manual_trace(ref, ctl, [3, 4], 30)
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numba")
    monkeypatch.setattr(ConsensusModel, "observe", refuse)  # not slot by slot
    runs = model.rollout(ctl, 24, [3, 4], burn_in=6)
    bounds = np.cumsum((0,) + net.counts)
    by_type = np.stack(
        [costs[6:, :, lo:hi].sum(axis=(0, 2)) / ((hi - lo) * 24) for lo, hi in zip(bounds, bounds[1:])], 1
    )
    np.testing.assert_allclose(runs.mean_cost_by_type, by_type, rtol=1e-12)
    np.testing.assert_allclose(runs.mean_cost, costs[6:].mean(axis=(0, 2)), rtol=1e-12)
    attempts = np.array([o.attempts for o in outs])
    assert np.array_equal(runs.run_max_attempts, attempts.max(axis=0)) and runs.run_max_attempts.dtype == np.int64
    np.testing.assert_allclose(runs.attempts_per_slot, attempts[6:].mean(axis=0), rtol=1e-12)
    assert runs.seeds == (3, 4) and (runs.horizon, runs.burn_in, runs.capacity) == (24, 6, 4) and runs.feasible


@pytest.mark.parametrize("kind", ["paper", "shared"])
def test_states_stepped_in_turn_on_one_model_do_not_mix(kind):
    # the model's work arrays hold nothing of a state between calls
    net = scalar_network(kind)
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    ctl = AgeFeedback()
    alone = [manual_trace(model, ctl, [s], 12)[0] for s in (1, 2)]
    states = [model.reset(seeds=[s]) for s in (1, 2)]
    for k in range(12):
        for st, ref in zip(states, alone):
            model.observe(st)
            assert np.array_equal(model.apply(st, ctl.control(st.Z, st.age, k)), ref[k])


@pytest.mark.parametrize("backend", BACKENDS)
def test_scalar_states_are_updated_in_place(backend):
    net = scalar_network("paper")
    model = ConsensusModel(net, make_scheduler("matbp", net), core=backend)
    st = model.reset(seeds=[1, 2])
    X, Z = st.X, st.Z
    for k in range(3):
        model.observe(st)
        model.apply(st, AgeFeedback().control(st.Z, st.age, k))
    assert st.X is X and st.Z is Z
