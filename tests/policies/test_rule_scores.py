"""rule_scores, the numpy evaluator of a ScoreRule, against a plain per-agent loop, and the
reference schedulers whose scores it computes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from matbp_envs import SCHEDULERS, make_network, make_scheduler
from matbp_envs.core.scheduling import ScoreRule, rule_scores
from matbp_envs.core.streams import RawStream, scheduler_rng
from matbp_envs.policies.schedulers import RuleScheduler

NAMES = sorted(set(SCHEDULERS) - {"optimal"})  # optimal is no rule
PER_TYPE = make_network(n_agents=12, capacity=3, erasure_prob=(0.1, 0.3, 0.5))
NETWORKS = {
    "per-type links": PER_TYPE,
    "one link": make_network(40, capacity=10, erasure_prob=0.2),
    "p = 0": make_network(10, capacity=5, erasure_prob=0.0),  # plain thresholds: nothing randomised
}


def loop_scores(rule: ScoreRule, age: np.ndarray, raw: list | None, pointer: list | None):
    """The rule written out agent by agent with Python ints and floats: (scores, next pointer).

    ``raw``: each run's N raw draws (Python ints), for the randomised kinds."""
    n_runs, n = age.shape
    out = np.empty((n_runs, n), dtype=np.float32)
    width = None if rule.table is None else rule.table.shape[1]
    for r in range(n_runs):
        chosen = {(pointer[r] + j) % n for j in range(rule.capacity)} if rule.kind == "round-robin" else set()
        for i in range(n):
            a = int(age[r, i])
            if rule.kind == "table":
                value = float(rule.table[int(rule.offset[i]) // width, a])
            elif rule.kind == "threshold":
                k = int(rule.kappa[i])
                if rule.randomised:
                    hit = a > k or (a == k and raw[r][i] // 2**11 < int(rule.eta_int[i]))
                else:
                    hit = a >= k
                value = 1.0 if hit else rule.idle
            elif rule.kind == "random":
                value = (raw[r][i] // 2**40 + 1) / 2**24
            else:
                value = 1.0 if i in chosen else -1.0
            out[r, i] = value
    if rule.kind == "round-robin":
        pointer = [(p + rule.capacity) % n for p in pointer]
    return out, pointer


def draws_of(rule: ScoreRule) -> bool:
    return rule.kind == "random" or (rule.kind == "threshold" and rule.randomised)


def check_against_loop(rule, age_slots, seeds):
    """Slot after slot from fresh generators: bits, pointer and the draws consumed."""
    n = age_slots[0].shape[1]
    gens = [scheduler_rng(s) for s in seeds]
    twins = [scheduler_rng(s) for s in seeds]
    pointer, loop_pointer = None, [0] * len(seeds)
    for age in age_slots:
        raw = [[int(v) for v in g.bit_generator.random_raw(n)] for g in twins] if draws_of(rule) else None
        got, pointer = rule_scores(rule, age, gens, pointer)
        want, loop_pointer = loop_scores(rule, age, raw, loop_pointer)
        assert got.dtype == np.float32 and got.shape == age.shape
        assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
        if rule.kind == "round-robin":
            assert pointer.tolist() == loop_pointer
        else:
            assert pointer is None
        # one raw draw per agent for a randomised kind, none otherwise: the streams stay in step
        assert [g.bit_generator.state for g in gens] == [g.bit_generator.state for g in twins]


def ages(rng, net, n_runs, n_slots):
    """Ages mostly near the thresholds (0..15), some anywhere up to the cap."""
    cap = make_scheduler("matbp", net).max_age
    out = []
    for _ in range(n_slots):
        small = rng.integers(0, 16, size=(n_runs, net.n_agents))
        out.append(np.where(rng.random(small.shape) < 0.8, small, rng.integers(0, cap + 1, size=small.shape)))
    return out


# --------------------------------------------------------------------------- each kind


@pytest.mark.parametrize("label", sorted(NETWORKS))
@pytest.mark.parametrize("name", NAMES)
def test_reference_rules_against_the_loop(name, label):
    net = NETWORKS[label]
    rule = make_scheduler(name, net).score_rule()
    check_against_loop(rule, ages(np.random.default_rng(len(name)), net, 4, 7), seeds=[3, 4, 5, 6])


def test_the_networks_cover_every_kind_and_both_thresholds():
    rules = [make_scheduler(n, net).score_rule() for n in NAMES for net in NETWORKS.values()]
    assert {r.kind for r in rules} == {"table", "threshold", "random", "round-robin"}
    assert {r.randomised for r in rules if r.kind == "threshold"} == {True, False}


def test_table_rows_follow_the_agents_type_and_its_link():
    # Whittle on per-type links: agents of one type share a row, the types' rows differ
    sched = make_scheduler("whittle", PER_TYPE)
    age = np.tile(np.arange(1, 13), (2, 1))
    age[1] = 5
    sc, _ = rule_scores(sched.score_rule(), age)
    for t in range(PER_TYPE.n_types):
        members = np.flatnonzero(PER_TYPE.type_index == t)
        assert np.all(sc[1, members] == sc[1, members[0]])
    assert len(set(sc[1].tolist())) == PER_TYPE.n_types
    assert np.array_equal(sc[0], sched.score_rule().table[PER_TYPE.type_index, np.arange(1, 13)])


@pytest.mark.parametrize("randomised", [True, False])
@pytest.mark.parametrize("idle", [-1.0, 0.5, 0.0])
def test_threshold_rule_against_the_loop(randomised, idle):
    rng = np.random.default_rng(7)
    n = 9
    rule = ScoreRule(
        "threshold",
        kappa=rng.integers(0, 4, size=n),
        eta_int=np.round(rng.random(n) * 2.0**53).astype(np.uint64),
        randomised=randomised,
        idle=idle,
    )
    slots = [rng.integers(0, 6, size=(3, n)) for _ in range(6)]
    check_against_loop(rule, slots, seeds=[1, 2, 3])


def test_randomised_threshold_requests_at_the_boundary_with_frequency_eta():
    n, runs, eta = 50, 400, 0.3
    rule = ScoreRule(
        "threshold", kappa=np.full(n, 2), eta_int=np.full(n, round(eta * 2**53), np.uint64), randomised=True
    )
    sc, _ = rule_scores(rule, np.full((runs, n), 2), [scheduler_rng(s) for s in range(runs)])
    freq, se = float((sc > 0).mean()), (eta * (1 - eta) / (n * runs)) ** 0.5
    assert abs(freq - eta) < 4 * se


@pytest.mark.parametrize("n, capacity", [(7, 3), (12, 3), (5, 1), (6, 5)])
def test_round_robin_over_several_slots(n, capacity):
    rule = ScoreRule("round-robin", capacity=capacity)
    slots = [np.zeros((3, n), dtype=np.int64) for _ in range(2 * n + 1)]
    check_against_loop(rule, slots, seeds=[0, 1, 2])
    # over n slots every agent gets its turn exactly capacity times (each slot has capacity turns)
    pointer, turns = None, np.zeros(n, dtype=np.int64)
    for _ in range(n):
        sc, pointer = rule_scores(rule, np.zeros((1, n), dtype=np.int64), None, pointer)
        turns += (sc[0] > 0).astype(np.int64)
    assert np.all(turns == capacity) and pointer.tolist() == [0]


def test_round_robin_runs_keep_their_own_pointer():
    rule = ScoreRule("round-robin", capacity=2)
    sc, pointer = rule_scores(rule, np.zeros((3, 5), dtype=np.int64), None, np.array([0, 1, 4]))
    assert pointer.tolist() == [2, 3, 1]
    assert [np.flatnonzero(row > 0).tolist() for row in sc] == [[0, 1], [1, 2], [0, 4]]


def test_a_raw_stream_gives_the_bits_of_the_generators():
    rule = make_scheduler("random", PER_TYPE).score_rule()
    stream = RawStream([scheduler_rng(s) for s in (8, 9)], PER_TYPE.n_agents, block=4)
    gens = [scheduler_rng(s) for s in (8, 9)]
    for age in ages(np.random.default_rng(0), PER_TYPE, 2, 9):
        assert np.array_equal(rule_scores(rule, age, stream)[0], rule_scores(rule, age, gens)[0])


def test_bad_rules_and_pointers_are_refused():
    age = np.zeros((2, 4), dtype=np.int64)
    with pytest.raises(ValueError, match="rule.kind must be"):
        rule_scores(ScoreRule("lottery"), age)
    with pytest.raises(ValueError, match=r"pointer must have shape \(2,\)"):
        rule_scores(ScoreRule("round-robin", capacity=1), age, None, np.zeros(3, dtype=np.int64))


# --------------------------------------------------------------------------- the schedulers


@pytest.mark.parametrize("name", NAMES)
def test_scheduler_scores_are_their_rule_over_slots_and_resets(name):
    sched = make_scheduler(name, PER_TYPE)
    rule = sched.score_rule()
    assert isinstance(sched, RuleScheduler) and sched.raw_stream_scores
    rng = np.random.default_rng(1)
    for n_runs in (3, 1):  # a reset to another batch starts the rule afresh
        sched.reset(n_runs)
        gens, twins = [scheduler_rng(s) for s in range(n_runs)], [scheduler_rng(s) for s in range(n_runs)]
        loop_pointer = [0] * n_runs
        for age in ages(rng, PER_TYPE, n_runs, 5):
            raw = [[int(v) for v in g.bit_generator.random_raw(12)] for g in twins] if draws_of(rule) else None
            want, loop_pointer = loop_scores(rule, age, raw, loop_pointer)
            assert np.array_equal(sched.scores(age, gens).view(np.uint32), want.view(np.uint32))


def test_round_robin_restarts_for_another_batch_and_on_reset():
    sched = make_scheduler("round-robin", PER_TYPE)
    age = np.zeros((3, 12), dtype=np.int64)
    first = sched.scores(age, None)
    assert not np.array_equal(sched.scores(age, None), first)  # the turn moved on
    assert np.array_equal(sched.scores(age[:2], None), first[:2])  # two runs, not three: a fresh start
    sched.reset(2)
    assert np.array_equal(sched.scores(age[:2], None), first[:2])


def test_a_subclass_that_defines_only_its_rule_is_scored_by_it():
    class Oldest(RuleScheduler):
        def _score_rule(self):
            table = np.tile(np.arange(self.max_age + 1) * 2.0**-10, (3, 1)).astype(np.float32)  # exact
            return ScoreRule("table", table=table, offset=self.type_index * (self.max_age + 1))

    sched = Oldest(PER_TYPE)
    age = np.arange(12)[None]
    assert sched.score_rule().kind == "table"
    assert np.array_equal(sched.scores(age, None), np.float32(age * 2.0**-10))

    class Shifted(Oldest):
        def scores(self, age, rngs):
            return super().scores(age + 1, rngs)

    assert Shifted(PER_TYPE).score_rule() is None  # its scores are not the rule's


# --------------------------------------------------------------------------- property


@st.composite
def rules_and_ages(draw):
    n = draw(st.integers(1, 9))
    n_runs = draw(st.integers(1, 3))
    n_types = draw(st.integers(1, 3))
    width = draw(st.integers(1, 6))
    kind = draw(st.sampled_from(["table", "threshold", "random", "round-robin"]))
    types = np.array(draw(st.lists(st.integers(0, n_types - 1), min_size=n, max_size=n)))
    ints = st.lists(st.integers(0, width - 1), min_size=n, max_size=n)
    floats = st.floats(-1, 1, width=32)
    rule = ScoreRule(
        kind,
        table=np.array(draw(st.lists(floats, min_size=n_types * width, max_size=n_types * width)), np.float32).reshape(
            n_types, width
        ),
        offset=types * width,
        kappa=np.array(draw(ints)),
        eta_int=np.array(draw(st.lists(st.integers(0, 2**53), min_size=n, max_size=n)), np.uint64),
        randomised=draw(st.booleans()),
        idle=draw(st.sampled_from([-1.0, 0.5, 0.0])),
        capacity=draw(st.integers(1, n)),
    )
    slots = [np.array(draw(st.lists(ints, min_size=n_runs, max_size=n_runs))) for _ in range(draw(st.integers(1, 4)))]
    return rule, slots, draw(st.integers(0, 2**32))


@settings(max_examples=150, deadline=None)
@given(rules_and_ages())
def test_rule_scores_is_the_loop(case):
    rule, slots, seed = case
    check_against_loop(rule, slots, seeds=[seed + r for r in range(slots[0].shape[0])])
    sc, _ = rule_scores(rule, slots[0], [scheduler_rng(seed + r) for r in range(slots[0].shape[0])])
    assert np.all((sc >= -1) & (sc <= 1))
    if rule.kind == "round-robin":
        assert np.all((sc > 0).sum(axis=1) == rule.capacity)
