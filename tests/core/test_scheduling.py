"""The batched scheduling core: the AoI cap, one slot against a by-hand count, the tie-break."""

from __future__ import annotations

import pickle
import re

import numpy as np
import pytest

from matbp_envs.core.backend import numba_available
from matbp_envs.core.scheduling import SchedulingModel, aoi_cap, select_attempts
from matbp_envs.core.streams import RawStream, channel_rng, scheduler_rng
from matbp_envs.model import AgentType, Network
from matbp_envs.policies.schedulers import make_scheduler

# both cores against the same by-hand outcomes (the numpy one runs select_attempts itself)
CORES = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(not numba_available(), reason="needs numba"))]

HUGE = AgentType(A=1e200, share=0.5, name="huge")
CALM = AgentType(A=0.5, share=0.5, name="calm")


FAST = AgentType(A=3.0, share=0.5, name="fast")


def first_above(limit):
    """The first tau with c(tau) = tau sum_{l<tau} 9^l above ``limit`` (type FAST): a direct scan."""
    return next(t for t in range(1, 2000) if t * sum(9.0**l for l in range(t)) > limit)


@pytest.mark.parametrize("counts", [(5, 5), (0, 10)], ids=["with agents", "without agents"])
def test_the_overflow_messages_in_full(counts):
    absent = " (it has no agents: leave it out of agent_types)" if counts[0] == 0 else ""
    # A = 1e200: c(1) = C_W = 1 but the closed form is NaN from a^tau = inf, not a number either
    net = Network(types=(HUGE, CALM), counts=counts, capacity=2, erasure_prob=0.1)
    expected = (
        f"the slot cost c(tau) of type 0 (huge){absent} exceeds 1e+100 from tau = 1, "
        "so no AoI cap (max_age) keeps the costs finite"
    )
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
        aoi_cap(net)
    net = Network(types=(FAST, CALM), counts=counts, capacity=2, erasure_prob=0.1)
    cap, tau = first_above(1e100) - 1, first_above(1e300)
    assert aoi_cap(net) == cap
    expected = (
        f"max_age = {tau} is too large: the slot cost c(tau) of type 0 (fast){absent} exceeds 1e+300 "
        f"from tau = {tau}; use at most {cap}"
    )
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
        aoi_cap(net, tau)
    assert aoi_cap(net, tau - 1) == tau - 1


def test_an_explicit_cap_without_a_fallback_suggests_none():
    steep = AgentType(A=1.0, C_W=1e295, share=0.5, name="steep")  # c(tau) = 1e295 tau^2
    net = Network(types=(steep, CALM), counts=(3, 3), capacity=2, erasure_prob=0.1)
    tau = next(t for t in range(1, 2000) if 1e295 * t * t > 1e300)
    with pytest.raises(ValueError, match=rf"exceeds 1e\+300 from tau = {tau}$"):
        aoi_cap(net, tau)


def test_a_cost_equal_to_the_explicit_limit_is_allowed():
    # A = 1: w(tau) = C_W tau exactly, so c(1) = C_W = 1e300 sits on the limit and c(2) = 4e300 above
    edge = AgentType(A=1.0, C_W=1e300, share=1.0, name="edge")
    net = Network(types=(edge,), counts=(4,), capacity=1, erasure_prob=0.0)
    assert aoi_cap(net, 1) == 1
    with pytest.raises(ValueError, match="from tau = 2"):
        aoi_cap(net, 2)


@pytest.mark.parametrize("bad", [0, -1, 1 << 16])
def test_explicit_cap_range(bad):
    net = Network(types=(CALM,), counts=(4,), capacity=1, erasure_prob=0.0)
    with pytest.raises(ValueError, match=rf"^max_age must be in \[1, 65535\], got {bad}$"):
        aoi_cap(net, bad)
    assert aoi_cap(net, 65535) == 65535 and aoi_cap(net, 1) == 1


def test_the_numpy_core_runs_without_importing_numba(run_script, tmp_path):
    # numba is imported only when the compiled core is asked for (a lazy import: seconds saved)
    script = tmp_path / "probe.py"
    script.write_text(
        "import sys\n"
        "import numpy as np\n"
        "from matbp_envs.core.scheduling import SchedulingModel\n"
        "from matbp_envs.core.streams import channel_rng\n"
        "from matbp_envs.model import make_network\n"
        "model = SchedulingModel(make_network(n_agents=6, capacity=2), core='numpy')\n"
        "age = model.initial_age(2)\n"
        "for _ in range(3):\n"
        "    age, _ = model.step(age, np.ones((2, 6), np.float32), [channel_rng(0), channel_rng(1)])\n"
        "print('numba' in sys.modules)\n"
    )
    done = run_script(str(script))
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"


class FixedDraws(RawStream):
    """A stream whose every slot gives the same chosen raw draws (R, N)."""

    def __init__(self, raw):
        self.raw = np.asarray(raw, dtype=np.uint64)
        self.width = self.raw.shape[1]

    def next(self):
        return self.raw


@pytest.mark.parametrize("core", CORES)
def test_one_slot_by_hand(core):
    t0, t1 = AgentType(A=1.0, C_W=2.0, name="a"), AgentType(A=0.5, name="b")
    net = Network(types=(t0, t1), counts=(3, 3), capacity=3, erasure_prob=0.25)
    model = SchedulingModel(net, max_age=4, core=core)
    # erased iff the low 32 bits are below p 2**32 = 2**30; high bits only break ties
    cut = 1 << 30
    low = [cut - 1, cut, 0, (1 << 32) - 1, cut + 5, 7]
    raw = [[v + (h << 40) for v, h in zip(low, (1, 2, 3, 4, 5, 6))]]
    age = np.array([[4, 0, 2, 3, 4, 1]])
    scores = np.array([[0.9, -1.0, 0.5, 0.5, 0.2, 0.1]], dtype=np.float32)
    next_age, out = model.step(age, scores, FixedDraws(raw))
    # 5 request, C = 3: scores 0.9, 0.5, 0.5 win; agent 0 (low < cut) is erased, 2 is erased (0 < cut), 3 delivered
    sent = [True, False, True, True, False, False]
    delivered = [False, False, False, True, False, False]
    assert out.sent.tolist() == [sent] and out.delivered.tolist() == [delivered]
    assert next_age.tolist() == [[4, 1, 3, 0, 4, 2]]  # min(age + 1, 4), 0 after the delivery
    assert out.requests.tolist() == [5] and out.attempts.tolist() == [3] and out.deliveries.tolist() == [1]
    assert out.saturated.tolist() == [2]
    # c(tau) = tau w(tau): type a w = 2 tau, type b w = (1 - 0.25**tau) / 0.75
    wb = lambda tau: (1 - 0.25**tau) / 0.75
    by_hand = [4 * 8, 0, 2 * 4, 3 * wb(3), 4 * wb(4), 1 * wb(1)]
    assert out.cost[0] == pytest.approx(sum(by_hand) / 6, rel=1e-14)
    again, quiet = model.step(age, scores, FixedDraws(raw), with_cost=False)
    assert quiet.cost is None and np.array_equal(again, next_age)


@pytest.mark.parametrize("core", CORES)
def test_a_draw_on_the_erasure_cut_is_delivered(core):
    for p, low in ((0.0, 0), (0.5, 1 << 31)):
        net = Network(types=(AgentType(A=0.5),), counts=(3,), capacity=2, erasure_prob=p)
        model = SchedulingModel(net, core=core)
        _, out = model.step(np.zeros((1, 3), dtype=np.int64), np.ones((1, 3), np.float32), FixedDraws([[low] * 3]))
        assert out.delivered.sum() == 2, p


def test_the_numba_backend_runs_the_compiled_slot(monkeypatch):
    pytest.importorskip("numba")
    from matbp_envs.core import kernels

    calls = []
    compiled = kernels.scheduling_slot
    monkeypatch.setattr(kernels, "scheduling_slot", lambda *a: calls.append(1) or compiled(*a))
    net = Network(types=(AgentType(A=0.5),), counts=(4,), capacity=2, erasure_prob=0.1)
    for backend, expected in (("numba", 1), ("numpy", 0)):
        calls.clear()
        model = SchedulingModel(net, core=backend)
        model.step(model.initial_age(1), np.ones((1, 4), np.float32), [channel_rng(0)])
        assert len(calls) == expected, backend


def test_a_default_cap_of_one():
    # c(1) = C_W = 1, c(2) = 2 (1 + 1e120) > 1e100: only tau = 1 keeps the cost below the ceiling
    net = Network(types=(AgentType(A=1e60),), counts=(3,), capacity=1, erasure_prob=0.0)
    assert aoi_cap(net) == 1 and SchedulingModel(net).max_age == 1


@pytest.mark.parametrize("core", CORES)
def test_ties_read_every_random_bit_left_in_the_key(core):
    # max_age = 1 takes one age bit, so 64 - 30 - 1 = 33 top bits of the draw break ties: two
    # agents equal in score and age whose draws differ only in bit 31 are ordered by it
    net = Network(types=(AgentType(A=0.5),), counts=(3,), capacity=1, erasure_prob=0.0)
    model = SchedulingModel(net, max_age=1, core=core)
    top = 12345 << 32
    for winner in (0, 1):
        raw = [[top + (winner == 0) * (1 << 31), top + (winner == 1) * (1 << 31), 0]]
        scores = np.array([[0.5, 0.5, 0.25]], dtype=np.float32)
        _, out = model.step(np.zeros((1, 3), dtype=np.int64), scores, FixedDraws(raw))
        assert out.sent[0].tolist() == [winner == 0, winner == 1, False]


def test_an_explicit_cap_suggests_a_fallback_of_one():
    # A = 1e150: w(1) = 1, w(2) = 1 + 1e300 (a^2 = 1e600 overflows to inf in the closed form), so
    # the default cap is 1 and an explicit cap of 2 meets an infinite c(2)
    net = Network(types=(AgentType(A=1e150, name="wild"),), counts=(3,), capacity=1, erasure_prob=0.0)
    assert aoi_cap(net) == 1
    expected = (
        "max_age = 2 is too large: the slot cost c(tau) of type 0 (wild) exceeds 1e+300 from tau = 2; use at most 1"
    )
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
        aoi_cap(net, 2)


def test_a_non_integer_cap_is_named():
    net = Network(types=(CALM,), counts=(4,), capacity=1, erasure_prob=0.0)
    with pytest.raises(TypeError, match=r"^max_age must be an integer, got 2\.5$"):
        aoi_cap(net, 2.5)
    assert aoi_cap(net, 3.0) == 3


def test_the_highest_scores_win_across_the_whole_float32_range():
    # scores from 2**-126 to 1: the order of the 64-bit keys must be that of the scores
    rng = np.random.default_rng(5)
    levels = np.float32([1.0, 0.5, 0.3, 1e-3, 2.0**-63, 2.0**-64, 1e-20, 1e-30, 1e-37, 2.0**-126])
    for _ in range(20):
        scores = rng.permutation(levels)[None, :]
        age = rng.integers(0, 1000, size=(1, levels.size))
        for capacity in (1, 3, 6):
            sent = select_attempts(scores, age, capacity, None, 10, np.zeros((1, levels.size), np.uint64))
            expected = scores[0] >= np.sort(scores[0])[-capacity]
            assert sent[0].tolist() == expected.tolist()


def test_one_ulp_of_score_beats_any_age():
    x = np.float32(0.5)
    above = np.nextafter(x, np.float32(1.0))
    scores = np.array([[x, above, -1.0]], dtype=np.float32)
    age = np.array([[1024, 0, 0]])  # age_bits = 11: the largest ages use the field's top bit
    sent = select_attempts(scores, age, 1, None, 11, np.zeros((1, 3), np.uint64))
    assert sent.tolist() == [[False, True, False]]


def test_rows_below_capacity_send_their_requesters_only_when_others_overflow():
    # R = 4 runs of N = 3 agents, C = 1: three runs overflow, the last has no requester
    scores = np.array([[0.9, 0.5, 0.2], [0.1, 0.8, 0.3], [0.4, 0.6, 0.7], [-1.0, -1.0, -1.0]], dtype=np.float32)
    age = np.zeros((4, 3), dtype=np.int64)
    sent = select_attempts(scores, age, 1, None, 4, np.zeros((4, 3), np.uint64))
    assert sent.tolist() == [[True, False, False], [False, True, False], [False, False, True], [False] * 3]


@pytest.mark.parametrize("core", CORES)
@pytest.mark.parametrize("max_age", [1, 1000])
def test_agents_tied_to_the_last_bit_go_by_index(max_age, core):
    # equal score, age and draw: nothing random is left, the lower index is sent
    net = Network(types=(AgentType(A=0.5),), counts=(4,), capacity=2, erasure_prob=0.0)
    model = SchedulingModel(net, max_age=max_age, core=core)
    draws = FixedDraws([[0xDEADBEEF12345678] * 4])
    scores = np.array([[0.5, 0.5, 0.5, 0.5]], dtype=np.float32)
    _, out = model.step(np.zeros((1, 4), dtype=np.int64), scores, draws)
    assert out.sent.tolist() == [[True, True, False, False]]


def slot_by_slot_totals(network, name, seeds, horizon, max_age):
    """The sums a rollout without burn-in returns, from the numpy core's step, slot by slot."""
    scheduler = make_scheduler(name, network)
    scheduler.reset(len(seeds))
    model = SchedulingModel(network, max_age=max_age, core="numpy")
    channel = [channel_rng(s) for s in seeds]
    sched = RawStream([scheduler_rng(s) for s in seeds], network.n_agents)
    age = model.initial_age(len(seeds))
    cost, attempts, top, saturated = 0.0, 0, 0, 0
    for _ in range(horizon):
        age, out = model.step(age, scheduler.scores(age, sched), channel)
        cost, attempts = cost + out.cost, attempts + out.attempts
        top, saturated = np.maximum(top, out.attempts), saturated + out.saturated
    return cost, attempts, top, saturated


def test_a_rollout_counts_every_slot_by_default():
    pytest.importorskip("numba")
    # "random" requests for every agent from slot 0 on, so slot 0's C attempts count
    net = Network(types=(AgentType(A=0.5),), counts=(12,), capacity=3, erasure_prob=0.4)
    seeds = (5, 6)
    model = SchedulingModel(net, max_age=6, core="numba")
    rule = make_scheduler("random", net).score_rule()
    got = model.rollout_rule(rule, [channel_rng(s) for s in seeds], [scheduler_rng(s) for s in seeds], 15)
    cost, attempts, top, saturated = slot_by_slot_totals(net, "random", seeds, 15, max_age=6)
    assert got.attempts.tolist() == attempts.tolist() == [15 * 3] * 2
    assert np.allclose(got.cost, cost, rtol=1e-12, atol=0)
    assert got.max_attempts.tolist() == top.tolist()
    assert got.saturated.tolist() == saturated.tolist() and saturated.min() > 0


def test_a_rollout_names_its_core_and_its_generators():
    net = Network(types=(AgentType(A=0.5),), counts=(6,), capacity=2, erasure_prob=0.1)
    rule = make_scheduler("matbp", net).score_rule()
    expected = "rollout_rule runs on the numba core, this model's core is 'numpy'"
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
        SchedulingModel(net, core="numpy").rollout_rule(rule, [channel_rng(1)], [scheduler_rng(1)], 5)
    pytest.importorskip("numba")
    model = SchedulingModel(net, core="numba")
    expected = (
        "channel_rngs and scheduler_rngs must hold one generator per run each, none shared "
        "(runs run apart, each drawing from its own)"
    )
    shared = channel_rng(1)
    # one generator in both lists (each list alone holds distinct ones), and unequal lengths
    for channel, sched in (([shared, channel_rng(2)], [shared, scheduler_rng(2)]), ([channel_rng(1)], [])):
        with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
            model.rollout_rule(rule, channel, sched, 5)


@pytest.mark.parametrize("core", ["numpy", "numba"])
@pytest.mark.parametrize("name", ["matbp", "random", "greedy-cost"])
def test_the_rollout_of_any_scheduler_sums_the_slots_of_step(core, name):
    if core == "numba":
        pytest.importorskip("numba")
    net = Network(types=(AgentType(A=0.5), AgentType(A=1.2)), counts=(5, 4), capacity=3, erasure_prob=(0.1, 0.4))
    seeds, horizon, burn_in = (3, 8), 9, 4
    runs = SchedulingModel(net, max_age=7, core=core).rollout(
        make_scheduler(name, net, max_age=7), horizon, seeds, burn_in=burn_in
    )
    # an independent loop: burn_in + horizon slots, the sums of the last horizon ones
    cost, attempts, top, saturated = slot_by_slot_totals(net, name, seeds, burn_in + horizon, max_age=7)
    cost0, attempts0, _, _ = slot_by_slot_totals(net, name, seeds, burn_in, max_age=7)
    assert np.allclose(runs.mean_cost, (cost - cost0) / horizon, rtol=1e-12, atol=0)
    assert runs.attempts_per_slot.tolist() == ((attempts - attempts0) / horizon).tolist()
    assert runs.run_max_attempts.tolist() == top.tolist() and runs.max_attempts == top.max()
    assert runs.run_saturated.tolist() == saturated.tolist() and runs.saturated == saturated.sum()
    assert runs.seeds.tolist() == list(seeds) and runs.enforces_capacity


def test_the_rollout_shows_every_slot_and_keeps_its_bits():
    net = Network(types=(AgentType(A=0.5),), counts=(6,), capacity=2, erasure_prob=0.3)
    model = SchedulingModel(net, max_age=5, core="numpy")
    seen = []
    runs = model.rollout(
        make_scheduler("random", net, max_age=5), 6, [1, 2], on_slot=lambda k, a: seen.append((k, a.copy()))
    )
    assert [k for k, _ in seen] == list(range(6))
    scheduler = make_scheduler("random", net, max_age=5)
    channel, sched = [channel_rng(s) for s in (1, 2)], RawStream([scheduler_rng(s) for s in (1, 2)], 6)
    age = model.initial_age(2)
    for _, got in seen:
        age, _ = model.step(age, scheduler.scores(age, sched), channel)
        assert np.array_equal(got, age)
    plain = model.rollout(make_scheduler("random", net, max_age=5), 6, [1, 2])
    assert np.array_equal(plain.mean_cost, runs.mean_cost)


def test_the_rollout_refuses_a_scheduler_of_the_other_capacity_rule_and_no_seeds():
    net = Network(types=(AgentType(A=0.5),), counts=(6,), capacity=2, erasure_prob=0.3)
    with pytest.raises(ValueError, match="has enforces_capacity=False, this model enforce_capacity=True"):
        SchedulingModel(net).rollout(make_scheduler("relaxed", net), 5, [1])
    with pytest.raises(ValueError, match="seeds must not be empty"):
        SchedulingModel(net).rollout(make_scheduler("matbp", net), 5, [])
    with pytest.raises(ValueError, match="horizon"):
        SchedulingModel(net).rollout(make_scheduler("matbp", net), 0, [1])


def test_an_unpickled_model_keeps_its_compiled_work_arrays(monkeypatch):
    pytest.importorskip("numba")
    from matbp_envs.core import kernels

    seen = []
    compiled = kernels.scheduling_slot
    monkeypatch.setattr(kernels, "scheduling_slot", lambda *a: seen.append(a[-1]) or compiled(*a))
    net = Network(types=(AgentType(A=0.5),), counts=(5,), capacity=2, erasure_prob=0.1)
    model = SchedulingModel(net, core="numba")
    model.step(model.initial_age(2), np.ones((2, 5), np.float32), [channel_rng(0), channel_rng(1)])
    copy = pickle.loads(pickle.dumps(model))
    for _ in range(2):
        copy.step(copy.initial_age(2), np.ones((2, 5), np.float32), [channel_rng(0), channel_rng(1)])
    # the copy starts with no work arrays of its own (not the original's) and keeps the ones it makes
    assert all(isinstance(w, dict) for w in seen) and seen[1] is seen[2] and seen[1] is not seen[0]
    assert list(seen[1]) == [(2, 5)]


class NoFancyIndex(np.ndarray):
    """Draws that refuse to be picked by an index array (row or agent selection)."""

    def __getitem__(self, index):
        parts = index if isinstance(index, tuple) else (index,)
        if any(isinstance(i, (np.ndarray, list)) for i in parts):
            raise AssertionError(f"indexed by {index!r}")
        return super().__getitem__(index)


def test_rows_that_all_overflow_are_selected_whole_and_without_the_collision_pass():
    # every run overflows and the draws differ at the boundary: no row picks, no collision pass
    rng = np.random.default_rng(3)
    scores = np.float32(rng.choice([0.25, 0.5, 1.0], size=(4, 20)))
    age = rng.integers(0, 3, size=(4, 20))
    raw = rng.integers(0, 2**63, size=(4, 20), dtype=np.uint64) * np.uint64(2)
    assert len({int(v) >> 41 for v in raw.ravel()}) == raw.size  # the key's random bits are distinct
    sent = select_attempts(scores, age, 5, None, 11, raw.view(NoFancyIndex))
    # lexicographic (score, age, draw) by a sort of Python tuples
    for r in range(4):
        best = sorted(range(20), key=lambda i: (scores[r, i], age[r, i], int(raw[r, i])), reverse=True)[:5]
        assert np.flatnonzero(sent[r]).tolist() == sorted(best)


@pytest.mark.parametrize("core", CORES)
@pytest.mark.parametrize("max_age", [1, 1000])
def test_each_tie_break_bit_of_the_draw_counts(max_age, core):
    # equal score and age; the draws differ in one bit b: the draw with b set is sent when b is
    # one of bits 32-63 (bit 31 too when max_age = 1 leaves 33 random bits in the key), and
    # bits below go by index (they are the erasure's)
    net = Network(types=(AgentType(A=0.5),), counts=(3,), capacity=1, erasure_prob=0.0)
    model = SchedulingModel(net, max_age=max_age, core=core)
    lowest = 31 if max_age == 1 else 32
    base = 0x5A5A5A5A5A5A5A5A
    scores = np.array([[0.5, 0.5, 0.25]], dtype=np.float32)
    for b in range(64):
        cleared, set_ = base & ~(1 << b), base | (1 << b)
        _, out = model.step(np.ones((1, 3), dtype=np.int64), scores, FixedDraws([[cleared, set_, base]]))
        assert out.sent[0].tolist() == ([False, True, False] if b >= lowest else [True, False, False]), b


def test_one_run_of_zero_ages_by_default():
    net = Network(types=(CALM,), counts=(4,), capacity=1, erasure_prob=0.0)
    age = SchedulingModel(net, core="numpy").initial_age()
    assert age.shape == (1, 4) and age.dtype == np.int64 and not age.any()


@pytest.mark.parametrize("capacity", [0, -3])
def test_select_attempts_refuses_a_capacity_below_one(capacity):
    scores = np.array([[-1.0, -1.0, -1.0]], np.float32)  # nobody requests: still refused
    age = np.zeros((1, 3), np.int64)
    with pytest.raises(ValueError, match=rf"^capacity must be None or at least 1, got {capacity}$"):
        select_attempts(scores, age, capacity, None, 10, np.zeros((1, 3), np.uint64))


def test_the_old_name_of_the_erasure_cuts_still_reads_them_with_a_warning():
    net = Network(types=(AgentType(A=0.5), AgentType(A=1.2)), counts=(2, 3), capacity=2, erasure_prob=(0.25, 0.5))
    model = SchedulingModel(net, core="numpy")
    assert model.erasure_cuts.tolist() == [2**30] * 2 + [2**31] * 3  # p * 2**32, one per agent
    with pytest.warns(DeprecationWarning, match="erasure_cuts"):
        assert model.erasure_thresholds is model.erasure_cuts
