"""The compiled core gives the numpy reference's bits: trajectories, outcomes and costs."""

from __future__ import annotations

import functools
import sys
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("numba")

from two_d_types import two_d_types  # noqa: E402

from matbp_envs.core import backend as backend_module  # noqa: E402
from matbp_envs.core import kernels  # noqa: E402
from matbp_envs.core.consensus import ConsensusModel  # noqa: E402
from matbp_envs.core.scheduling import SchedulingModel, select_attempts  # noqa: E402
from matbp_envs.core.streams import RawStream, channel_rng, scheduler_rng  # noqa: E402
from matbp_envs.envs.consensus_v0 import parallel_env  # noqa: E402
from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv  # noqa: E402
from matbp_envs.evaluation.harness import simulate_consensus, simulate_scheduling  # noqa: E402
from matbp_envs.model import AgentType, make_network  # noqa: E402
from matbp_envs.policies.controllers import make_controller  # noqa: E402
from matbp_envs.policies.schedulers import SCHEDULERS, make_scheduler  # noqa: E402

# every scheduler that runs at any N ('optimal' solves small networks, slot by slot:
# tests/policies/test_optimal_scheduler.py)
ANY_N = sorted(set(SCHEDULERS) - {"optimal"})
from matbp_envs.theory.mfe import AssumptionWarning  # noqa: E402

FIELDS = ("cost", "requests", "attempts", "deliveries", "saturated", "sent", "delivered")


def trained_like(age, rngs):
    """A stand-in for a trained policy's scores: a smooth function of the age with few levels
    (ties in score and age, so the random tie-break decides), some idle agents."""
    return (np.round(np.tanh(age / 7.0 - 0.5) * 4) / 4).astype(np.float32)


def scheduling_trajectory(network, scheduler, backend, seeds, slots):
    if callable(scheduler) and not hasattr(scheduler, "scores"):
        fn, enforce = scheduler, True
    else:
        fn, enforce = scheduler.scores, scheduler.enforces_capacity
        scheduler.reset(len(seeds))
    model = SchedulingModel(network, enforce_capacity=enforce, core=backend)
    channel = model.channel_stream([channel_rng(s) for s in seeds])
    sched = RawStream([scheduler_rng(s) for s in seeds], network.n_agents)
    age = model.initial_age(len(seeds))
    out = []
    for _ in range(slots):
        age, o = model.step(age, fn(age, sched), channel)
        out.append((age, *(getattr(o, f) for f in FIELDS)))
    return out


def assert_same(a, b):
    assert len(a) == len(b)
    for k, (x, y) in enumerate(zip(a, b)):
        for u, v in zip(x, y):
            assert np.array_equal(u, v), f"slot {k} differs"
            assert np.asarray(u).dtype == np.asarray(v).dtype


@pytest.mark.parametrize("name", ANY_N + ["trained"])
@pytest.mark.parametrize("ratio", [0.1, 0.8])  # over- and under-subscribed
@pytest.mark.parametrize("p", [0.0, 0.3, (0.05, 0.3, 0.6)])  # and one p per type
@pytest.mark.parametrize("seeds", [(3,), (0, 1, 2, 7)])  # R = 1 (the env) and R > 1
def test_scheduling_slots_match(name, ratio, p, seeds):
    net = make_network(n_agents=60, capacity_ratio=ratio, erasure_prob=p)
    runs = {}
    for backend in ("numpy", "numba"):
        sched = trained_like if name == "trained" else make_scheduler(name, net)
        runs[backend] = scheduling_trajectory(net, sched, backend, list(seeds), 80)
    assert_same(runs["numpy"], runs["numba"])


def test_parallel_and_serial_kernels_agree(monkeypatch):
    # above PARALLEL_MIN agent-slots the kernels loop over runs in threads: same bits
    monkeypatch.setattr(kernels, "PARALLEL_MIN", 1 << 14)
    net = make_network(n_agents=300, capacity_ratio=0.3, erasure_prob=0.2)
    seeds = list(range(60))
    assert len(seeds) * net.n_agents >= kernels.PARALLEL_MIN
    ref = scheduling_trajectory(net, make_scheduler("matbp", net), "numpy", seeds, 20)
    par = scheduling_trajectory(net, make_scheduler("matbp", net), "numba", seeds, 20)
    assert_same(ref, par)


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(2, 300),
    cap_frac=st.floats(0.01, 0.99),
    levels=st.integers(1, 4),
    age_top=st.integers(1, 4),
    top_bits=st.integers(0, 3),
    seed=st.integers(0, 2**32 - 1),
)
def test_selection_matches_reference_on_ties(n, cap_frac, levels, age_top, top_bits, seed):
    """Few score levels, few ages and raw draws whose top bits collide: the rare tie path runs."""
    rng = np.random.default_rng(seed)
    capacity = min(max(1, int(cap_frac * n)), n - 1)
    scores = (rng.integers(-1, levels + 1, (3, n)) / levels).astype(np.float32)
    age = rng.integers(0, age_top, (3, n))
    # top bits from a tiny set, then random: the tie-break's first key bits collide often
    raw = (rng.integers(0, 1 << top_bits, (3, n), dtype=np.uint64) << np.uint64(62 - top_bits)) | rng.integers(
        0, 1 << 40, (3, n), dtype=np.uint64
    )
    model = SchedulingModel(make_network(n_agents=n, capacity=capacity, erasure_prob=0.25))
    ref = select_attempts(scores, age, model.capacity, None, max(1, model.max_age.bit_length()), raw)
    _, sent, delivered, _, counts = kernels.scheduling_slot(
        age,
        scores,
        raw,
        model.capacity,
        max(1, model.max_age.bit_length()),
        np.full(n, 2**30, np.uint64),
        model.max_age,
        model.cost_table.reshape(-1),
        model.type_index * (model.max_age + 1),
        True,
    )
    assert np.array_equal(sent, ref)
    n_req = (scores > 0).sum(axis=1)
    assert np.array_equal(sent.sum(axis=1), np.minimum(n_req, model.capacity))
    assert np.array_equal(counts[:, 0], n_req)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 3000), spread=st.integers(0, 8), seed=st.integers(0, 2**32 - 1))
def test_row_sum_is_numpys(n, spread, seed):
    # magnitudes over 10^spread: rounding then depends on the order of the additions
    rng = np.random.default_rng(seed)
    a = rng.standard_normal(n) * 10.0 ** rng.integers(0, spread + 1, n)
    assert kernels.sum_like_numpy(a) == a.sum()


def test_row_sum_is_numpys_for_long_rows():
    a = np.random.default_rng(1).standard_normal(10**6 + 13) * 1e3
    assert kernels.sum_like_numpy(a) == a.sum()


def test_normal_draws_equal_numpys_and_leave_the_same_state():
    mine = [np.random.default_rng(s) for s in range(40)]
    ref = [np.random.default_rng(s) for s in range(40)]
    out = np.empty((40, 32, 20, 2))
    kernels.fill_standard_normal(mine, out)  # 40 * 1280 draws
    expected = np.empty_like(out)
    for g, o in zip(ref, expected):
        g.standard_normal(out=o)
    assert np.array_equal(out, expected)
    assert all(a.bit_generator.state == b.bit_generator.state for a, b in zip(mine, ref))


def matrix_network(p=0.2, capacity=9):
    return make_network(n_agents=40, capacity=capacity, erasure_prob=p, agent_types=two_d_types())


def game_trajectory(network, scheduler, controller, backend, seeds, slots):
    model = ConsensusModel(network, scheduler, core=backend)
    state = model.reset(seeds)
    if hasattr(controller, "reset"):
        controller.reset(len(seeds))
    out = []
    for _ in range(slots):
        cost, o = model.step(state, controller)
        out.append((cost, state.X.copy(), state.Z.copy(), state.age.copy(), o.sent, o.delivered, o.attempts))
    return out


@pytest.mark.parametrize("case", ["scalar", "matrix"])
@pytest.mark.parametrize("scheduler", ["matbp", "whittle", "random", "relaxed", "trained"])
@pytest.mark.parametrize("p", [0.0, 0.2])
@pytest.mark.parametrize("seeds", [(5,), (0, 1, 2)])
def test_game_slots_match(case, scheduler, p, seeds):
    net = make_network(n_agents=45, capacity_ratio=0.3, erasure_prob=p) if case == "scalar" else matrix_network(p)
    slots = 70  # past two noise blocks
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        ctl = make_controller("mfe", net, slots)
    runs = {}
    for backend in ("numpy", "numba"):
        sched = trained_like if scheduler == "trained" else make_scheduler(scheduler, net)
        runs[backend] = game_trajectory(net, sched, ctl, backend, list(seeds), slots)
    assert_same(runs["numpy"], runs["numba"])


def test_game_saturation_and_zero_control_match():
    # an unstable plant under U = 0 runs into the state bound: the clip must agree too
    net = make_network(
        n_agents=20,
        capacity=3,
        erasure_prob=0.5,
        agent_types=[AgentType(A=40.0, share=0.5), AgentType(A=0.3, B=0.0, share=0.5)],
    )
    runs = {
        b: game_trajectory(net, make_scheduler("greedy-age", net), make_controller("zero", net, 90), b, [1, 2], 90)
        for b in ("numpy", "numba")
    }
    assert np.abs(runs["numpy"][-1][1]).max() == 1e100
    assert_same(runs["numpy"], runs["numba"])


def test_vector_env_autoresets_match():
    envs = {b: SchedulingVectorEnv(num_envs=3, n_agents=30, capacity=6, horizon=7, core=b) for b in ("numpy", "numba")}
    obs = {b: e.reset(seed=11)[0] for b, e in envs.items()}
    assert np.array_equal(obs["numpy"], obs["numba"])
    rng = np.random.default_rng(0)
    for _ in range(25):  # several autoresets of every sub-env
        action = rng.uniform(-1, 1, (3, 30)).astype(np.float32)
        res = {b: e.step(action) for b, e in envs.items()}
        for x, y in zip(res["numpy"][:4], res["numba"][:4]):
            assert np.array_equal(x, y)


def test_consensus_env_matches():
    envs = {b: parallel_env(n_agents=30, capacity=7, horizon=40, core=b) for b in ("numpy", "numba")}
    for e in envs.values():
        e.reset(seed=4)
    rng = np.random.default_rng(2)
    for _ in range(40):
        u = rng.uniform(-2, 2, (30, 1)).astype(np.float32)
        res = {b: e.step(dict(zip(e.agents, u))) for b, e in envs.items()}
        obs_a, rew_a = res["numpy"][:2]
        obs_b, rew_b = res["numba"][:2]
        assert rew_a == rew_b
        assert all(np.array_equal(obs_a[k], obs_b[k]) for k in obs_a)


def test_backend_choice(monkeypatch):
    net = make_network(n_agents=10, capacity=2)
    monkeypatch.delenv("MATBP_CORE", raising=False)
    assert SchedulingModel(net).core == "numba"  # the compiled core is the default when installed
    assert SchedulingModel(net, core="numpy").core == "numpy"
    with pytest.raises(ValueError, match="core must be one of"):
        SchedulingModel(net, core="cuda")
    monkeypatch.setenv("MATBP_CORE", "numpy")
    assert SchedulingModel(net).core == "numpy"
    assert ConsensusModel(net, make_scheduler("matbp", net)).scheduling.core == "numpy"
    monkeypatch.setenv("MATBP_CORE", "fortran")
    with pytest.raises(ValueError, match="MATBP_CORE must be one of"):
        SchedulingModel(net)
    monkeypatch.delenv("MATBP_CORE")
    # a small harness job in a process without numba loaded: numpy (loading would cost more)
    monkeypatch.delitem(sys.modules, "numba")
    assert backend_module.default_backend(backend_module.SMALL_WORK - 1) == "numpy"
    assert backend_module.default_backend(backend_module.SMALL_WORK) == "numba"
    assert backend_module.default_backend() == "numba"
    monkeypatch.setattr(backend_module, "numba_available", lambda: False)  # as without numba installed
    assert SchedulingModel(net).core == "numpy"  # the silent fallback
    with pytest.raises(ValueError, match="needs numba"):
        ConsensusModel(net, make_scheduler("matbp", net), core="numba")


# -- whole compiled rollouts against the numpy reference's slot-by-slot loop ----------------------


def _no_slot_loop(monkeypatch, cls, method):
    """Fail if the compiled rollout falls back to the slot-by-slot loop."""

    def refuse(*args, **kwargs):
        raise AssertionError(f"{cls.__name__}.{method} ran: the rollout was not compiled whole")

    monkeypatch.setattr(cls, method, refuse)


RUN_FIELDS = ("mean_cost", "attempts_per_slot", "run_max_attempts", "run_saturated")


@pytest.mark.parametrize("name", ANY_N)
@pytest.mark.parametrize("ratio", [0.1, 0.8])  # over- and under-subscribed
@pytest.mark.parametrize("p", [0.0, 0.3])
@pytest.mark.parametrize("seeds", [(3,), (0, 1, 2, 7)])  # R = 1 and R > 1
def test_compiled_scheduling_rollout_matches(monkeypatch, name, ratio, p, seeds):
    net = make_network(n_agents=60, capacity_ratio=ratio, erasure_prob=p)
    ref = simulate_scheduling(net, make_scheduler(name, net), list(seeds), 70, burn_in=9, core="numpy")
    assert make_scheduler(name, net).score_rule() is not None  # every reference scheduler compiles
    _no_slot_loop(monkeypatch, SchedulingModel, "step")
    fast = simulate_scheduling(net, make_scheduler(name, net), list(seeds), 70, burn_in=9, core="numba")
    for f in RUN_FIELDS:
        assert np.array_equal(getattr(ref, f), getattr(fast, f)), f
    assert (ref.max_attempts, ref.saturated) == (fast.max_attempts, fast.saturated)


def test_compiled_scheduling_rollout_at_a_small_age_cap(monkeypatch):
    # max_age = 3: agents sit at the cap (saturated counts) and the tie-break has 31 random bits
    net = make_network(n_agents=50, capacity=4, erasure_prob=0.6)
    runs = {}
    for backend in ("numpy", "numba"):
        if backend == "numba":
            _no_slot_loop(monkeypatch, SchedulingModel, "step")
        runs[backend] = simulate_scheduling(net, "greedy-age", [1, 2, 3], 60, max_age=3, core=backend)
    assert runs["numpy"].saturated > 0
    for f in RUN_FIELDS:
        assert np.array_equal(getattr(runs["numpy"], f), getattr(runs["numba"], f)), f


class ShiftedMATBP(SCHEDULERS["matbp"]):
    """A user's subclass that changes the scores: it has no rule, so it runs slot by slot."""

    def scores(self, age, rngs):
        return super().scores(age + 1, rngs)


def test_a_subclass_that_changes_scores_runs_slot_by_slot():
    net = make_network(n_agents=40, capacity_ratio=0.2, erasure_prob=0.2)
    assert ShiftedMATBP(net).score_rule() is None
    assert SCHEDULERS["matbp-wc"](net).score_rule().idle == 0.5  # a subclass keeping its parent's scores
    runs = [simulate_scheduling(net, ShiftedMATBP(net), [4, 5], 50, core=b) for b in ("numpy", "numba")]
    assert np.array_equal(runs[0].mean_cost, runs[1].mean_cost)
    plain = simulate_scheduling(net, "matbp", [4, 5], 50, core="numba")
    assert not np.array_equal(plain.mean_cost, runs[1].mean_cost)  # the subclass's scores did count


GAME_FIELDS = (
    "mean_cost",
    "mean_cost_by_type",
    "attempts_per_slot",
    "deliveries_per_slot",
    "run_max_attempts",
)


def game_rollouts(monkeypatch, network, scheduler, controller, seeds, slots, burn_in=0):
    """The numpy reference's rollout and the compiled one (which must not step slot by slot)."""
    out = {}
    for backend in ("numpy", "numba"):
        model = ConsensusModel(network, make_scheduler(scheduler, network), core=backend)
        with monkeypatch.context() as m:
            if backend == "numba":
                _no_slot_loop(m, ConsensusModel, "observe")
            out[backend] = model.rollout(controller, slots, list(seeds), burn_in=burn_in)
    return out["numpy"], out["numba"]


def assert_same_runs(a, b):
    for f in GAME_FIELDS:
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert a.max_attempts == b.max_attempts


@pytest.mark.parametrize("case", ["scalar", "matrix"])
@pytest.mark.parametrize("scheduler", ANY_N)
@pytest.mark.parametrize("ratio", [0.1, 0.8])
@pytest.mark.parametrize("p", [0.0, 0.2])
@pytest.mark.parametrize("seeds", [(5,), (0, 1, 2)])
def test_compiled_game_rollout_matches(monkeypatch, case, scheduler, ratio, p, seeds):
    if case == "scalar":
        net = make_network(n_agents=45, capacity_ratio=ratio, erasure_prob=p)
    else:
        net = matrix_network(p, capacity=max(1, round(ratio * 40)))
    slots = 70  # past two noise blocks
    ref, fast = game_rollouts(monkeypatch, net, scheduler, mfe_for(case), seeds, slots, burn_in=5)
    assert_same_runs(ref, fast)


@functools.cache
def mfe_for(case):
    """The MFE controller of the case's types over 75 slots (it depends on neither C nor p)."""
    net = make_network(n_agents=45, capacity_ratio=0.5) if case == "scalar" else matrix_network()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        return make_controller("mfe", net, 75)


@pytest.mark.parametrize("case", ["scalar", "matrix"])
def test_compiled_game_rollout_with_zero_control_and_saturation(monkeypatch, case):
    # an unstable plant under U = 0 runs into the state bound: the clip must agree too
    if case == "scalar":
        types = [AgentType(A=40.0, share=0.5), AgentType(A=0.3, B=0.0, share=0.5)]
        net = make_network(n_agents=20, capacity=3, erasure_prob=0.5, agent_types=types)
    else:
        net = matrix_network(0.5)
    ctl = make_controller("zero", net, 90)
    ref, fast = game_rollouts(monkeypatch, net, "greedy-age", ctl, [1, 2], 90)
    if case == "scalar":
        assert ref.mean_cost_by_type[:, 0].max() > 1e190  # the cost of states at the bound
    assert_same_runs(ref, fast)


def test_compiled_game_rollout_refuses_a_horizon_beyond_the_equilibrium():
    net = make_network(n_agents=30, capacity_ratio=0.3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        ctl = make_controller("mfe", net, 20)
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numba")
    with pytest.raises(ValueError, match="beyond the equilibrium's horizon 20"):
        model.rollout(ctl, 22, [0])


def test_harness_consensus_compiled_matches(monkeypatch):
    net = make_network(n_agents=90, capacity_ratio=0.45, erasure_prob=0.2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        ref = simulate_consensus(net, "matbp", "mfe", range(6), 40, burn_in=3, core="numpy")
        _no_slot_loop(monkeypatch, ConsensusModel, "observe")
        fast = simulate_consensus(net, "matbp", "mfe", range(6), 40, burn_in=3, core="numba")
    assert_same_runs(ref, fast)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(256, 4000),
    cap_frac=st.floats(0.01, 0.99),
    levels=st.integers(1, 6),
    age_top=st.integers(1, 6),
    seed=st.integers(0, 2**32 - 1),
)
def test_selection_of_large_rows_matches_reference(n, cap_frac, levels, age_top, seed):
    """Rows long enough for the sampled bracket around the C-th key (and its fallback)."""
    rng = np.random.default_rng(seed)
    capacity = min(max(1, int(cap_frac * n)), n - 1)
    scores = (rng.integers(-1, levels + 1, (2, n)) / levels).astype(np.float32)
    age = rng.integers(0, age_top, (2, n))
    raw = rng.integers(0, 2**64 - 1, (2, n), dtype=np.uint64, endpoint=True)
    model = SchedulingModel(make_network(n_agents=n, capacity=capacity, erasure_prob=0.25), core="numpy")
    ref = select_attempts(scores, age, model.capacity, None, model.age_bits, raw)
    _, sent, _, _, _ = kernels.scheduling_slot(
        age,
        scores,
        raw,
        model.capacity,
        model.age_bits,
        model.erasure_cuts,
        model.max_age,
        model.cost_table.reshape(-1),
        model.type_index * (model.max_age + 1),
        True,
    )
    assert np.array_equal(sent, ref)


def test_runs_sharing_a_generator_step_slot_by_slot():
    # one noise generator for two runs: the draws interleave slot by slot, so the whole-run
    # kernel (each run apart) would not give the reference's bits; the model falls back
    net = make_network(n_agents=30, capacity_ratio=0.3, erasure_prob=0.2)
    ctl = make_controller("zero", net, 20)

    def streams():
        shared = np.random.default_rng(9)
        return [(channel_rng(s), scheduler_rng(s), shared) for s in (1, 2)]

    runs = [
        ConsensusModel(net, make_scheduler("matbp", net), core=b).rollout(ctl, 20, streams=streams())
        for b in ("numpy", "numba")
    ]
    assert_same_runs(*runs)
    model = SchedulingModel(net, core="numba")
    shared = [channel_rng(1)] * 2
    with pytest.raises(ValueError, match="none shared"):
        model.rollout_rule(make_scheduler("matbp", net).score_rule(), shared, [scheduler_rng(1), scheduler_rng(2)], 5)


@pytest.mark.parametrize("name", ["matbp", "whittle", "greedy-cost"])
def test_compiled_rollouts_with_a_link_per_type(monkeypatch, name):
    # one erasure probability per type: the kernels read a threshold per agent
    net = make_network(n_agents=60, capacity_ratio=0.3, erasure_prob=(0.05, 0.3, 0.6))
    assert len(set(SchedulingModel(net).erasure_cuts.tolist())) == 3
    ref = simulate_scheduling(net, name, [1, 2], 60, core="numpy")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        ctl = make_controller("mfe", net, 40)
    ref_game, fast_game = game_rollouts(monkeypatch, net, name, ctl, [3, 4], 40)
    _no_slot_loop(monkeypatch, SchedulingModel, "step")
    fast = simulate_scheduling(net, name, [1, 2], 60, core="numba")
    for f in RUN_FIELDS:
        assert np.array_equal(getattr(ref, f), getattr(fast, f)), f
    assert_same_runs(ref_game, fast_game)
