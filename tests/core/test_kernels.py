"""The compiled kernels' Python wrappers: which loop runs, the arguments they accept, the
scratch they keep and the notices they silence (bits against the numpy reference)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("numba")

import numba  # noqa: E402

from matbp_envs.core import kernels  # noqa: E402
from matbp_envs.core.consensus import ConsensusModel  # noqa: E402
from matbp_envs.core.scheduling import SchedulingModel, select_attempts  # noqa: E402
from matbp_envs.core.streams import RawStream, channel_rng, scheduler_rng  # noqa: E402
from matbp_envs.model import AgentType, make_network  # noqa: E402
from matbp_envs.policies.controllers import make_controller  # noqa: E402
from matbp_envs.policies.schedulers import make_scheduler  # noqa: E402
from matbp_envs.theory.mfe import AssumptionWarning  # noqa: E402


def record_calls(monkeypatch, *names):
    """Wrap the module's kernels ``names`` so that each call is recorded (then runs as before)."""
    seen = []
    for name in names:
        kernel = getattr(kernels, name)

        def wrapper(*args, _kernel=kernel, _name=name):
            seen.append(_name)
            return _kernel(*args)

        monkeypatch.setattr(kernels, name, wrapper)
    return seen


def slot_inputs(n_runs, n_agents, capacity, seed=0):
    rng = np.random.default_rng(seed)
    model = SchedulingModel(make_network(n_agents=n_agents, capacity=capacity, erasure_prob=0.3), core="numpy")
    age = rng.integers(0, 12, (n_runs, n_agents))
    scores = rng.uniform(-1, 1, (n_runs, n_agents)).astype(np.float32)
    raw = rng.integers(0, 2**64 - 1, (n_runs, n_agents), dtype=np.uint64, endpoint=True)
    return model, age, scores, raw


def compiled_slot(model, age, scores, raw, with_cost=True, scratch=None, capacity="model"):
    return kernels.scheduling_slot(
        age,
        scores,
        raw,
        model.capacity if capacity == "model" else capacity,
        model.age_bits,
        model.erasure_cuts,
        model.max_age,
        model.cost_table.reshape(-1),
        model.type_index * (model.max_age + 1),
        with_cost,
        scratch,
    )


@pytest.mark.parametrize("offset, expected", [(0, "_schedule_parallel"), (1, "_schedule_serial")])
def test_scheduling_slot_threads_from_parallel_min_agent_slots(monkeypatch, offset, expected):
    model, age, scores, raw = slot_inputs(3, 50, 7)
    monkeypatch.setattr(kernels, "PARALLEL_MIN", 3 * 50 + offset)  # R * N agent-slots at the boundary
    seen = record_calls(monkeypatch, "_schedule_serial", "_schedule_parallel")
    next_age, sent, delivered, costs, counts = compiled_slot(model, age, scores, raw)
    assert seen == [expected]
    sel = select_attempts(scores, age, model.capacity, None, model.age_bits, raw)
    assert np.array_equal(sent, sel)
    erased = (raw & np.uint64(0xFFFFFFFF)) < model.erasure_cuts
    assert np.array_equal(delivered, sel & ~erased)
    assert np.array_equal(next_age, np.where(delivered, 0, np.minimum(age + 1, model.max_age)))
    assert np.array_equal(costs, model.slot_cost(age).mean(axis=1))
    assert np.array_equal(counts[:, 1], sel.sum(axis=1))


GAME_KERNELS = ("_observe_serial", "_observe_parallel", "_apply_serial", "_apply_parallel", "_fill_normal_runs")


@pytest.mark.parametrize(
    "n_runs, parallel_min, expected",
    [
        # 20 agents, 1 state dimension: R * 20 agent-slots a slot, R * 32 * 20 noise draws a block
        (2, 40, ["_observe_parallel", "_fill_normal_runs", "_apply_parallel"]),
        (2, 41, ["_observe_serial", "_fill_normal_runs", "_apply_serial"]),
        (2, 1280, ["_observe_serial", "_fill_normal_runs", "_apply_serial"]),
        (2, 1281, ["_observe_serial", "_apply_serial"]),
        (1, 1, ["_observe_serial", "_apply_serial"]),  # one run: no threads; it draws its noise in place
    ],
)
def test_game_slot_threads_from_parallel_min(monkeypatch, n_runs, parallel_min, expected):
    net = make_network(n_agents=20, capacity=4, erasure_prob=0.3)
    ctl = make_controller("zero", net, 5)
    seeds = list(range(n_runs))
    ref = ConsensusModel(net, make_scheduler("greedy-age", net), core="numpy")
    ref_state = ref.reset(seeds)
    monkeypatch.setattr(kernels, "PARALLEL_MIN", parallel_min)
    seen = record_calls(monkeypatch, *GAME_KERNELS)
    model = ConsensusModel(net, make_scheduler("greedy-age", net), core="numba")
    state = model.reset(seeds)
    for k in range(2):  # the noise block is drawn at slot 0 only
        cost, _ = model.step(state, ctl)
        ref_cost, _ = ref.step(ref_state, ctl)
        assert np.array_equal(cost, ref_cost)
        assert np.array_equal(state.X, ref_state.X)
        assert np.array_equal(state.Z, ref_state.Z)
    assert seen == expected + [name for name in expected if name != "_fill_normal_runs"]


def test_scheduling_slot_keeps_its_work_arrays_by_batch_shape():
    model, age, scores, raw = slot_inputs(2, 40, 6)
    scratch = {}
    first = compiled_slot(model, age, scores, raw, scratch=scratch)
    (work,) = scratch.values()
    second = compiled_slot(model, age, scores, raw, scratch=scratch)
    fresh = compiled_slot(model, age, scores, raw)
    (again,) = scratch.values()
    assert all(x is y for x, y in zip(work, again))  # reused, not reallocated
    for a, b, c in zip(first, second, fresh):
        assert np.array_equal(a, b) and np.array_equal(a, c)
    _, age1, scores1, raw1 = slot_inputs(3, 40, 6)  # another batch shape: its own arrays
    compiled_slot(model, age1, scores1, raw1, scratch=scratch)
    assert len(scratch) == 2
    assert any(x is work for x in scratch.values())


def noisy(monkeypatch, name):
    """Make kernel ``name`` emit numba's notice on list arguments (as a first call compiling it does)."""
    kernel = getattr(kernels, name)

    def wrapper(*args):
        warnings.warn("reflected list argument", numba.NumbaPendingDeprecationWarning, stacklevel=2)
        return kernel(*args)

    monkeypatch.setattr(kernels, name, wrapper)


def test_rollouts_silence_numbas_list_notice(monkeypatch):
    net = make_network(n_agents=30, capacity=5, erasure_prob=0.2)
    ctl = make_controller("zero", net, 12)
    for name in ("_scheduling_rollout", "_game_rollout", "_fill_normal_runs"):
        noisy(monkeypatch, name)
    monkeypatch.setattr(kernels, "PARALLEL_MIN", 1)  # the noise too is drawn by the threaded kernel
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = SchedulingModel(net, core="numba")
        totals = model.rollout_rule(
            make_scheduler("matbp", net).score_rule(),
            [channel_rng(1), channel_rng(2)],
            [scheduler_rng(1), scheduler_rng(2)],
            12,
        )
        game = ConsensusModel(net, make_scheduler("matbp", net), core="numba")
        runs = game.rollout(ctl, 12, [1, 2])
        state = game.reset([1, 2])
        game.step(state, ctl)  # draws the noise block of two runs
    assert totals.attempts.shape == (2,) and runs.mean_cost.shape == (2,)


def test_rollouts_let_other_warnings_through(monkeypatch):
    # only numba's list notice is silenced: a warning of another kind still reaches the caller
    net = make_network(n_agents=30, capacity=5, erasure_prob=0.2)
    ctl = make_controller("zero", net, 12)
    for name in ("_scheduling_rollout", "_game_rollout", "_fill_normal_runs"):
        kernel = getattr(kernels, name)

        def wrapper(*args, _kernel=kernel, _name=name):
            warnings.warn(f"from {_name}", UserWarning, stacklevel=2)
            return _kernel(*args)

        monkeypatch.setattr(kernels, name, wrapper)
    monkeypatch.setattr(kernels, "PARALLEL_MIN", 1)
    model = SchedulingModel(net, core="numba")
    rule = make_scheduler("matbp", net).score_rule()
    with pytest.warns(UserWarning, match="from _scheduling_rollout"):
        model.rollout_rule(rule, [channel_rng(1), channel_rng(2)], [scheduler_rng(1), scheduler_rng(2)], 12)
    game = ConsensusModel(net, make_scheduler("matbp", net), core="numba")
    with pytest.warns(UserWarning, match="from _game_rollout"):
        game.rollout(ctl, 12, [1, 2])
    state = game.reset([1, 2])
    with pytest.warns(UserWarning, match="from _fill_normal_runs"):
        game.step(state, ctl)


def test_scheduling_slot_converts_scores_to_float32():
    model, age, scores, raw = slot_inputs(2, 60, 9)
    wide = scores.astype(np.float64)[:, ::-1].copy()[:, ::-1]  # float64 and not contiguous
    assert wide.dtype == np.float64 and not wide.flags.c_contiguous
    next_age, sent, delivered, costs, counts = compiled_slot(model, age, wide, raw)
    assert np.array_equal(sent, select_attempts(scores, age, model.capacity, None, model.age_bits, raw))
    assert counts.shape == (2, 4) and counts.dtype == np.int64  # requests, attempts, deliveries, saturated
    assert np.array_equal(counts[:, 0], (scores > 0).sum(axis=1))
    assert np.array_equal(counts[:, 3], (next_age == model.max_age).sum(axis=1))


def test_scheduling_slot_without_cost_or_capacity():
    model, age, scores, raw = slot_inputs(2, 60, 9)
    next_age, sent, delivered, costs, counts = compiled_slot(model, age, scores, raw, with_cost=False, capacity=None)
    assert costs is None
    assert np.array_equal(sent, scores > 0)  # no capacity: every requester attempts
    assert next_age.dtype == age.dtype and sent.dtype == delivered.dtype == np.bool_


def streams_of(seeds):
    return [channel_rng(s) for s in seeds], [scheduler_rng(s) for s in seeds]


def other_streams(seeds, bit_generator):
    return [np.random.Generator(bit_generator(s)) for s in seeds], [
        np.random.Generator(bit_generator(100 + s)) for s in seeds
    ]


def slot_by_slot_totals(net, name, seeds, burn_in, horizon, max_age=None, bit_generator=None):
    """The numpy reference stepped slot by slot: the sums a compiled scheduling rollout returns
    (on the runs' streams, or on Generators of ``bit_generator`` seeded s and 100 + s)."""
    scheduler = make_scheduler(name, net, max_age)
    model = SchedulingModel(net, max_age=max_age, enforce_capacity=scheduler.enforces_capacity, core="numpy")
    scheduler.reset(len(seeds))
    chan, gens = other_streams(seeds, bit_generator) if bit_generator else streams_of(seeds)
    channel = model.channel_stream(chan)
    sched = RawStream(gens, net.n_agents)
    age = model.initial_age(len(seeds))
    cost, attempts = np.zeros(len(seeds)), np.zeros(len(seeds), np.int64)
    most, saturated = np.zeros(len(seeds), np.int64), np.zeros(len(seeds), np.int64)
    for k in range(burn_in + horizon):
        age, out = model.step(age, scheduler.scores(age, sched), channel)
        if k >= burn_in:
            cost += out.cost
            attempts += out.attempts
        most = np.maximum(most, out.attempts)
        saturated += out.saturated
    return model, cost, attempts, most, saturated


@pytest.mark.parametrize("name", ["matbp", "greedy-age", "relaxed", "round-robin"])
def test_scheduling_rollout_sums_the_slots(name):
    net = make_network(n_agents=40, capacity=5, erasure_prob=0.4)
    seeds, burn_in, horizon = [3, 4], 6, 30
    model, cost, attempts, most, saturated = slot_by_slot_totals(net, name, seeds, burn_in, horizon, max_age=6)
    compiled = SchedulingModel(net, max_age=6, core="numba")
    scheduler = make_scheduler(name, net, 6)
    for threshold in (compiled.erasure_cuts, int(compiled.erasure_cuts[0])):  # one p: a scalar serves
        age = compiled.initial_age(len(seeds))
        totals = kernels.scheduling_rollout(
            scheduler.score_rule(),
            [channel_rng(s) for s in seeds],
            [scheduler_rng(s) for s in seeds],
            age,
            compiled.capacity if scheduler.enforces_capacity else None,
            compiled.age_bits,
            threshold,
            compiled.max_age,
            compiled.cost_table.reshape(-1),
            compiled.type_index * (compiled.max_age + 1),
            burn_in,
            horizon,
        )
        assert np.array_equal(totals[0], cost)
        assert np.array_equal(totals[1], attempts)
        assert np.array_equal(totals[2], most) and totals[2].dtype.kind == "i"
        assert np.array_equal(totals[3], saturated) and totals[3].dtype.kind == "i"
    assert saturated.min() > 0  # the small AoI cap is reached


def test_sum_like_numpy_sums_in_float64():
    # float32 input: summed as float64 values (a float32 accumulator would round at every step)
    a = (np.random.default_rng(5).standard_normal(1001) * 1e3).astype(np.float32)
    assert kernels.sum_like_numpy(a) == a.astype(np.float64).sum()
    assert kernels.sum_like_numpy(a) != a.sum(dtype=np.float32)


def bits(a):
    return np.ascontiguousarray(a).view(np.uint8)


def signed_zero_network():
    # A < 0 and no input: an undelivered estimate at 0.0 advances to -0.0 in the reference
    return make_network(
        n_agents=20, capacity=2, erasure_prob=0.5, agent_types=[AgentType(A=-0.5, B=0.0, x0_mean=0.0, share=1.0)]
    )


def test_decoder_keeps_the_references_signed_zeros():
    net = signed_zero_network()
    ctl = make_controller("zero", net, 5)
    models = {b: ConsensusModel(net, make_scheduler("greedy-age", net), core=b) for b in ("numpy", "numba")}
    states = {b: m.reset([7]) for b, m in models.items()}
    negative_zeros = 0
    for _ in range(3):
        for b, m in models.items():
            m.step(states[b], ctl)
        ref, fast = states["numpy"].Z, states["numba"].Z
        assert np.array_equal(bits(ref), bits(fast))  # bit for bit, signs of zero too
        negative_zeros += np.signbit(ref[ref == 0]).sum()
    assert negative_zeros > 0


def compiled_rollout_state(monkeypatch, model, controller, horizon, seeds, burn_in=0):
    """A compiled game rollout's runs and the state it advanced (it must run whole)."""
    states = []
    kernel = kernels.game_rollout

    def keep_state(rule, feedback, state, *args):
        states.append(state)
        return kernel(rule, feedback, state, *args)

    with monkeypatch.context() as m:
        m.setattr(kernels, "game_rollout", keep_state)
        runs = model.rollout(controller, horizon, seeds, burn_in=burn_in)
    (state,) = states
    return runs, state


def test_compiled_rollout_keeps_the_references_signed_zeros(monkeypatch):
    net = signed_zero_network()
    ctl = make_controller("zero", net, 5)
    ref_model = ConsensusModel(net, make_scheduler("greedy-age", net), core="numpy")
    ref = ref_model.reset([7])
    for _ in range(2):  # Z_1 = A Z_0: -0.0 where undelivered
        ref_model.step(ref, ctl)
    assert np.signbit(ref.Z[ref.Z == 0]).any()
    model = ConsensusModel(net, make_scheduler("greedy-age", net), core="numba")
    _, state = compiled_rollout_state(monkeypatch, model, ctl, 2, [7])
    assert np.array_equal(bits(state.Z), bits(ref.Z))


@pytest.mark.parametrize("inline_pcg", [True, False])  # False: the kernel calling the bit generators
@pytest.mark.parametrize("controller", ["zero", "mfe"])
def test_game_rollout_leaves_the_slot_loops_state(monkeypatch, controller, inline_pcg):
    if not inline_pcg:
        monkeypatch.setattr(kernels, "_pcg_states", lambda *gens: None)
    net = make_network(n_agents=24, capacity=5, erasure_prob=0.3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        ctl = make_controller(controller, net, 20)
    seeds, burn_in, horizon = [5, 6], 4, 16
    ref_model = ConsensusModel(net, make_scheduler("matbp", net), core="numpy")
    ref_runs = ref_model.rollout(ctl, horizon, seeds, burn_in=burn_in)
    ref_state = ref_model.reset(seeds)
    for _ in range(burn_in + horizon):
        ref_model.step(ref_state, ctl)
    model = ConsensusModel(net, make_scheduler("matbp", net), core="numba")
    runs, state = compiled_rollout_state(monkeypatch, model, ctl, horizon, seeds, burn_in)
    for name in ("X", "Z", "U_prev", "age"):  # bit for bit (signed zeros of the zero control too)
        assert np.array_equal(bits(getattr(state, name)), bits(getattr(ref_state, name))), name
    for f in ("mean_cost", "mean_cost_by_type", "attempts_per_slot", "deliveries_per_slot", "run_max_attempts"):
        assert np.array_equal(getattr(runs, f), getattr(ref_runs, f)), f
    assert runs.run_max_attempts.dtype == ref_runs.run_max_attempts.dtype


def test_scheduling_rollout_reads_thresholds_as_integers():
    # a delivery compares the draw's low 32 bits with an integer threshold: a fractional one
    # acts as its integer part (agent 0 sends in slot 0 under round robin; its draw is the first)
    net = make_network(n_agents=10, capacity=3, erasure_prob=0.5)
    model = SchedulingModel(net, core="numba")
    rule = make_scheduler("round-robin", net).score_rule()
    low = int(channel_rng(3).bit_generator.random_raw()) & 0xFFFFFFFF
    ages = []
    for threshold in (np.full(10, low, np.uint64), np.full(10, low + 0.5)):
        age = model.initial_age(1)
        kernels.scheduling_rollout(
            rule,
            [channel_rng(3)],
            [scheduler_rng(3)],
            age,
            model.capacity,
            model.age_bits,
            threshold,
            model.max_age,
            model.cost_table.reshape(-1),
            model.type_index * (model.max_age + 1),
            0,
            1,
        )
        ages.append(age.copy())
    assert ages[0][0, 0] == 0  # the draw equals the threshold: delivered
    assert np.array_equal(ages[0], ages[1])


def test_game_rollout_reads_thresholds_as_integers(monkeypatch):
    # as in the scheduling rollout: agent 0 sends in slot 0 under round robin, its draw is the first
    net = make_network(n_agents=10, capacity=3, erasure_prob=0.5)
    ctl = make_controller("zero", net, 1)
    low = int(channel_rng(3).bit_generator.random_raw()) & 0xFFFFFFFF
    kernel = kernels.game_rollout
    ages = []
    for threshold in (np.full(10, low, np.uint64), np.full(10, low + 0.5)):

        def with_threshold(rule, feedback, state, capacity, age_bits, _, *rest, _threshold=threshold):
            return kernel(rule, feedback, state, capacity, age_bits, _threshold, *rest)

        monkeypatch.setattr(kernels, "game_rollout", with_threshold)
        model = ConsensusModel(net, make_scheduler("round-robin", net), core="numba")
        _, state = compiled_rollout_state(monkeypatch, model, ctl, 1, [3])
        ages.append(state.age.copy())
    assert ages[0][0, 0] == 0  # the draw equals the threshold: delivered
    assert np.array_equal(ages[0], ages[1])


@pytest.mark.parametrize("n", [1, 7, 8, 900, 100_003])
def test_inline_pcg64_gives_numpys_draws_and_state(n):
    gen = np.random.Generator(np.random.PCG64(np.random.SeedSequence(n)))
    streams = kernels._pcg_states([gen])
    st = streams[0, 0]
    raw = np.empty(n, np.uint64)
    kernels._pcg_fill(st, raw)
    assert np.array_equal(raw, gen.bit_generator.random_raw(n))
    assert np.array_equal(st, kernels._pcg_states([gen])[0, 0])
    normals, buf, xs = np.empty(n), np.empty(n, np.uint64), np.empty(n)
    for _ in range(3):  # the ziggurat's rare branches run thousands of times at n = 100_003
        kernels._pcg_normals(st, buf, xs, np.empty(n, np.int64), normals)
        assert np.array_equal(normals.view(np.uint64), gen.standard_normal(n).view(np.uint64))
        assert np.array_equal(st, kernels._pcg_states([gen])[0, 0])
    copy = np.random.Generator(np.random.PCG64(0))
    kernels._set_pcg_states(streams, [copy])
    assert np.array_equal(copy.bit_generator.random_raw(5), gen.bit_generator.random_raw(5))


def test_rollouts_leave_the_generators_as_the_slot_loop_does():
    net = make_network(n_agents=40, capacity=9, erasure_prob=0.3)
    rule = make_scheduler("matbp", net).score_rule()
    fresh = [(channel_rng(s), scheduler_rng(s)) for s in (3, 4)]
    rolled = [(channel_rng(s), scheduler_rng(s)) for s in (3, 4)]
    model = SchedulingModel(net, core="numba")
    model.rollout_rule(rule, [c for c, _ in rolled], [s for _, s in rolled], 30, burn_in=5)
    for (c0, s0), (c1, s1) in zip(fresh, rolled):  # 35 slots of N draws from each stream
        c0.bit_generator.advance(35 * 40)
        s0.bit_generator.advance(35 * 40)
        assert c0.bit_generator.state == c1.bit_generator.state
        assert s0.bit_generator.state == s1.bit_generator.state


@pytest.mark.parametrize("bit_generator", [np.random.PCG64, np.random.Philox])
def test_rollouts_take_other_bit_generators(bit_generator):
    # PCG64 is stepped inline; another bit generator runs on the kernel that calls it
    net = make_network(n_agents=30, capacity=5, erasure_prob=0.2)
    seeds, burn_in, horizon = [1, 2], 3, 20
    model, cost, attempts, most, saturated = slot_by_slot_totals(
        net, "matbp", seeds, burn_in, horizon, None, bit_generator
    )
    chan, gens = other_streams(seeds, bit_generator)
    compiled = SchedulingModel(net, core="numba")
    totals = compiled.rollout_rule(make_scheduler("matbp", net).score_rule(), chan, gens, horizon, burn_in)
    assert np.array_equal(totals.cost, cost) and np.array_equal(totals.attempts, attempts)
    assert np.array_equal(totals.max_attempts, most) and np.array_equal(totals.saturated, saturated)


needs_two_threads = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba has one thread here")


class FakeKernel:
    signatures = ["loaded"]  # compiled already: its timing is kept


class Clock:
    """A perf_counter that only the fake runs advance."""

    def __init__(self):
        self.now = 0.0

    def perf_counter(self):
        return self.now


def timed_runs(monkeypatch, speedup, per_run=1.0):
    """A rollout's run(lo, hi) that records its calls and takes per_run seconds (of a fake
    clock) a run alone, per_run / speedup a run on the threads."""
    clock = Clock()
    monkeypatch.setattr(kernels, "time", clock)
    calls = []

    def run(lo, hi):
        threads = numba.get_num_threads()
        calls.append((lo, hi, threads))
        clock.now += (hi - lo) * per_run / (speedup if threads > 1 else 1)

    return run, calls


@needs_two_threads
def test_rollout_threads_follow_their_measured_gain(monkeypatch):
    monkeypatch.setattr(kernels, "usable_cores", lambda: 2)
    monkeypatch.setattr(kernels, "_GAIN", {})
    big, small = kernels.PROBE_MIN, kernels.PROBE_MIN - 1
    gaining, losing = FakeKernel(), FakeKernel()
    run, calls = timed_runs(monkeypatch, speedup=4.0)
    kernels._run_measured(gaining, run, 20, big)  # one run alone, the others on the threads
    assert calls == [(0, 1, 1), (1, 20, 2)]
    assert kernels.rollout_threads()["threads"] == 2 and kernels.rollout_threads()["gain"] > 2
    run, calls = timed_runs(monkeypatch, speedup=0.5)
    kernels._run_measured(losing, run, 20, big)
    assert kernels.rollout_threads()["gain"] < kernels.GAIN_MIN
    calls.clear()
    kernels._run_measured(losing, run, 20, big)  # then one thread, but for 2 runs per thread
    assert calls == [(0, 16, 1), (16, 20, 2)] and kernels.rollout_threads()["threads"] == 1
    calls.clear()
    kernels._run_measured(losing, run, 20, small)  # too short to time: the last gain decides
    assert calls == [(0, 20, 1)]
    run, calls = timed_runs(monkeypatch, speedup=4.0)
    kernels._run_measured(gaining, run, 20, small)
    assert calls == [(0, 20, 2)]
    kernels._run_measured(gaining, run, 2, 10**9)  # two runs: too few to time both ways
    assert calls[-1] == (0, 2, 2)


@needs_two_threads
def test_rollouts_measured_in_parts_keep_the_bits(monkeypatch):
    # the runs spread over one thread and two in every way the measurement may choose
    monkeypatch.setattr(kernels, "usable_cores", lambda: 2)
    monkeypatch.setattr(kernels, "PROBE_MIN", 1)
    net = make_network(n_agents=40, capacity=7, erasure_prob=0.3)
    seeds, burn_in, horizon = [1, 2, 3, 4, 5, 6], 3, 25
    model, cost, attempts, most, saturated = slot_by_slot_totals(net, "matbp", seeds, burn_in, horizon)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        ctl = make_controller("mfe", net, burn_in + horizon)
    ref_runs = ConsensusModel(net, make_scheduler("matbp", net), core="numpy").rollout(
        ctl, horizon, seeds, burn_in=burn_in
    )
    game = ConsensusModel(net, make_scheduler("matbp", net), core="numba")
    for gain in (None, 0.5, 2.0):
        monkeypatch.setattr(kernels, "_GAIN", {} if gain is None else {kernels._scheduling_rollout: gain})
        chan, gens = streams_of(seeds)
        totals = SchedulingModel(net, core="numba").rollout_rule(
            make_scheduler("matbp", net).score_rule(), chan, gens, horizon, burn_in
        )
        assert np.array_equal(totals.cost, cost) and np.array_equal(totals.attempts, attempts)
        assert np.array_equal(totals.max_attempts, most) and np.array_equal(totals.saturated, saturated)
        if gain is not None:
            kernels._GAIN[kernels._game_rollout] = gain
        runs = game.rollout(ctl, horizon, seeds, burn_in=burn_in)
        for f in ("mean_cost", "mean_cost_by_type", "attempts_per_slot", "deliveries_per_slot", "run_max_attempts"):
            assert np.array_equal(getattr(runs, f), getattr(ref_runs, f)), (gain, f)


NOTE_SCRIPT = """
import sys
sys.path.insert(0, sys.argv[1])
from matbp_envs.core.kernels import note_cold_cache
import tiny_kernel
for kernel in (tiny_kernel.plus_one, tiny_kernel.plus_one, tiny_kernel.plus_two):
    note_cold_cache(kernel)
    assert kernel(1) > 1
"""


@pytest.mark.parametrize("cache", [True, False])
def test_one_line_before_a_compile_into_an_empty_cache(tmp_path, cache):
    """An empty cache: one line on stderr, once in the process, naming the cache; the same
    kernels again from that cache in a new process: nothing. No cache at all: nothing."""
    import subprocess
    import sys

    (tmp_path / "tiny_kernel.py").write_text(
        "from numba import njit\n"
        f"@njit(cache={cache})\ndef plus_one(x):\n    return x + 1\n"
        f"@njit(cache={cache})\ndef plus_two(x):\n    return x + 2\n"
    )
    env = {**__import__("os").environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    runs = [
        subprocess.run(
            [sys.executable, "-c", NOTE_SCRIPT, str(tmp_path)], env=env, capture_output=True, text=True, timeout=300
        )
        for _ in range(2)
    ]
    assert [r.returncode for r in runs] == [0, 0], runs[0].stderr
    if cache:
        lines = runs[0].stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith("matbp-envs: compiling numba kernels"), runs[0].stderr
        assert str(tmp_path / "cache") in lines[0]
    else:
        assert runs[0].stderr == ""
    assert runs[1].stderr == ""
