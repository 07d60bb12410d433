"""Reference schedulers and the selection rule that turns scores into attempts."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from matbp_envs import SCHEDULERS, make_network, make_scheduler, relaxed_solution
from matbp_envs.core.scheduling import SchedulingModel, select_attempts
from matbp_envs.model import AgentType
from matbp_envs.theory.aoi import default_max_age

ALL = sorted(set(SCHEDULERS) - {"optimal"})  # optimal: small networks only (test_optimal_scheduler.py)


@pytest.fixture(scope="module")
def net():
    return make_network(100, capacity=25, erasure_prob=0.2)


def random_ages(rng, shape, high):
    """Ages with plenty of small values (near the thresholds) and some large ones."""
    small = rng.integers(0, 12, size=shape)
    big = rng.integers(0, high + 1, size=shape)
    return np.where(rng.random(shape) < 0.8, small, big)


def rngs(seed, n):
    return [np.random.default_rng([seed, r]) for r in range(n)]


def check_selection_order(sent, request, scores, age):
    """Every sent agent beats every unsent requester in (score, age) lexicographic order."""
    for r in range(sent.shape[0]):
        s, u = np.flatnonzero(sent[r]), np.flatnonzero(request[r] & ~sent[r])
        if s.size == 0 or u.size == 0:
            continue
        # worst sent agent vs best unsent agent, lexicographically
        worst = min(zip(scores[r, s], age[r, s]))
        best = max(zip(scores[r, u], age[r, u]))
        assert worst >= best, (r, worst, best)


# --------------------------------------------------------------------------- all schedulers


@pytest.mark.parametrize("name", ALL)
def test_scores_float32_in_range(net, name):
    sched = make_scheduler(name, net)
    sched.reset(3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        age = random_ages(rng, (3, net.n_agents), sched.max_age)
        sc = sched.scores(age, rngs(1, 3))
        assert sc.dtype == np.float32 and sc.shape == (3, net.n_agents)
        assert np.all(np.isfinite(sc)) and np.all(sc >= -1) and np.all(sc <= 1)
    # the single-env entry point: observation rows (AoI, one-hot type)
    obs = np.zeros((net.n_agents, 1 + net.n_types), np.float32)
    obs[:, 0] = random_ages(rng, (net.n_agents,), sched.max_age)
    a = sched.act(obs, np.random.default_rng(3))
    assert a.dtype == np.float32 and a.shape == (net.n_agents,)
    assert np.all((a >= -1) & (a <= 1))


def test_unknown_scheduler():
    with pytest.raises(ValueError, match="unknown scheduler"):
        make_scheduler("nope", make_network(10, capacity=2))


def test_max_age_default_matches_model(net):
    assert make_scheduler("matbp", net).max_age == default_max_age(net.types)
    assert SchedulingModel(net).max_age == default_max_age(net.types)
    assert not make_scheduler("relaxed", net).enforces_capacity
    assert make_scheduler("matbp", net).enforces_capacity


# --------------------------------------------------------------------------- MATB-P


def test_matbp_requests_follow_relaxed_policy(net):
    sol = relaxed_solution(net)
    kappa = sol.thresholds[net.type_index]
    sched = make_scheduler("matbp", net)
    rng = np.random.default_rng(5)
    R = 200
    age = rng.integers(0, 12, size=(R, net.n_agents))
    sc = sched.scores(age, rngs(6, R))
    req = sc > 0
    assert set(np.unique(sc)) <= {np.float32(1), np.float32(-1)}
    assert np.all(req[age > kappa]) and not np.any(req[age < kappa])
    for i in range(net.n_types):
        at = (age == sol.thresholds[i]) & (net.type_index == i)[None]
        if sol.boundary_prob[i] == 1:
            assert np.all(req[at])
        else:  # randomised boundary: request frequency eta, binomial standard error
            e, n = float(sol.boundary_prob[i]), int(at.sum())
            assert n > 500
            assert abs(req[at].mean() - e) <= 4 * math.sqrt(e * (1 - e) / n)


@pytest.mark.parametrize("name", ["matbp", "matbp-wc"])
def test_matbp_sending(net, name):
    sched = make_scheduler(name, net)
    rng = np.random.default_rng(11)
    R = 64
    base = make_scheduler("matbp", net)
    regimes = set()
    for trial in range(10):
        # per-run age spreads from "just delivered" to "long overdue": both regimes occur
        upper = rng.integers(1, 16, size=(R, 1))
        age = (rng.random((R, net.n_agents)) * upper).astype(np.int64)
        sc = sched.scores(age, rngs(100 + trial, R))
        # matbp-wc requests exactly where matbp does (same RNG stream), idle agents score 0.5
        req = base.scores(age, rngs(100 + trial, R)) > 0
        sent = select_attempts(sc, age, net.capacity, rngs(200 + trial, R))
        n_req, n_sent = req.sum(1), sent.sum(1)
        regimes |= set(np.sign(n_req - net.capacity))
        if name == "matbp":
            assert not np.any(sent & ~req)  # never a non-requester
            assert np.array_equal(n_sent, np.minimum(n_req, net.capacity))
            check_selection_order(sent, req, np.zeros_like(sc), age)  # largest AoI first
        else:
            assert np.all(n_sent == net.capacity)  # fills C (always possible: N > C)
            # requesters first: if fewer than C request, all of them are sent ...
            few = n_req <= net.capacity
            assert np.all((sent | ~req)[few])
            # ... the others fill by largest AoI; if more than C request, it is MATB-P
            idle = ~req & sent
            check_selection_order(idle, ~req, np.zeros_like(sc), age)
            assert not np.any((sent & ~req)[~few])
            check_selection_order(sent, req, np.zeros_like(sc), age)
    assert {-1, 1} <= regimes  # both fewer and more requests than C occurred


def test_matbp_leaves_capacity_idle_when_few_request(net):
    sched = make_scheduler("matbp", net)
    age = np.zeros((1, net.n_agents), dtype=np.int64)
    age[0, :5] = 50  # five type-0 agents far beyond their threshold; the rest just delivered
    sent = select_attempts(sched.scores(age, rngs(0, 1)), age, net.capacity, rngs(1, 1))
    assert sent.sum() == 5 and sent[0, :5].all()
    wc = make_scheduler("matbp-wc", net)
    sent = select_attempts(wc.scores(age, rngs(0, 1)), age, net.capacity, rngs(1, 1))
    assert sent.sum() == net.capacity and sent[0, :5].all()


@pytest.fixture(scope="module")
def exact_fit():
    """N = 10 agents with A = 1, C = 5, p = 0. By hand: R(kappa) = 1 / (1 + kappa) at p = 0, and
    10 R(kappa) = 5 = C exactly at kappa = 1, so the relaxed policy is the plain threshold
    1{tau >= 1}, no boundary randomisation."""
    return make_network(10, capacity=5, erasure_prob=0.0, agent_types=[AgentType(A=1.0)])


@pytest.mark.parametrize("name", ["matbp", "relaxed"])
def test_matbp_plain_threshold_on_an_exact_fit(exact_fit, name):
    sol = relaxed_solution(exact_fit)
    assert sol.thresholds.tolist() == [1] and sol.boundary_prob.tolist() == [1.0]
    sched = make_scheduler(name, exact_fit)
    age = np.array([[0, 1, 0, 2, 0, 0, 1, 0, 0, 7], [1, 1, 1, 1, 1, 1, 1, 1, 1, 1], [0, 0, 0, 0, 0, 0, 0, 0, 0, 0]])
    # 1{tau >= 1}: the agents with age 1 request as well as the older ones
    expected = age >= 1
    sc = sched.scores(age, rngs(0, 3))
    assert np.array_equal(sc > 0, expected), f"requests {np.flatnonzero(sc[0] > 0)} at ages {age[0]}"
    # row 0: four requests <= C, all sent; row 1: ten requests, C = 5 sent; row 2: nobody
    sent = select_attempts(sc, age, exact_fit.capacity, rngs(1, 3))
    assert np.flatnonzero(sent[0]).tolist() == [1, 3, 6, 9], np.flatnonzero(sent[0])
    assert sent[1].sum() == 5 and not sent[2].any()


def test_matbp_exact_fit_schedule_alternates(exact_fit):
    """From all ages 0 under 1{tau >= 1} with p = 0: slot 0 is idle; slot 1 sends 5 of the 10
    (all at age 1); from then on the 5 at age 2 request and are sent, the 5 just delivered wait,
    so every slot k >= 1 sends exactly 5 and each agent is sent every other slot."""
    sched = make_scheduler("matbp", exact_fit)
    model = SchedulingModel(exact_fit)
    age = model.initial_age(2)
    chan = rngs(3, 2)
    history = []
    for _ in range(12):
        age, out = model.step(age, sched.scores(age, rngs(4, 2)), chan)
        history.append(out.sent.copy())
    sent = np.stack(history)  # (slot, run, agent)
    per_slot = sent.sum(axis=2).tolist()
    assert per_slot == [[0, 0]] + [[5, 5]] * 11, f"attempts per slot (2 runs): {per_slot}"
    assert np.array_equal(sent[1:-1] ^ sent[2:], np.ones_like(sent[2:]))  # alternation


# --------------------------------------------------------------------------- the others


def test_greedy_age_picks_largest_ages(net):
    sched = make_scheduler("greedy-age", net)
    rng = np.random.default_rng(3)
    R = 50
    age = random_ages(rng, (R, net.n_agents), 100)
    sent = select_attempts(sched.scores(age, rngs(0, R)), age, net.capacity, rngs(1, R))
    assert np.all(sent.sum(1) == net.capacity)
    for r in range(R):
        assert age[r, sent[r]].min() >= age[r, ~sent[r]].max()
        # the multiset of sent ages is the C largest ages
        assert sorted(age[r, sent[r]]) == sorted(age[r])[-net.capacity :]


def direct_c(t, n):
    """c(0..n-1) = tau w(tau), w(tau) = sum_{l<tau} tr((A^l)^T A^l C_W), from the defining sum."""
    w, P, out = 0.0, np.eye(t.state_dim), np.zeros(n)
    for tau in range(1, n):
        w += np.trace(P.T @ P @ t.C_W)
        P = t.A @ P
        out[tau] = tau * w
    return out


def whittle_by_definition(c, p, n_index):
    """W(0..n_index-1) as defined: the price lam at which attempting and waiting tie at tau.

    Single agent, average cost c(tau) + lam a, ages 0..M (M = c.size - 1 keeps its age when it
    waits). Parametric policy iteration: on a stretch of prices the optimal policy is fixed and
    its relative values h (h(0) = 0) are affine in lam; Q(s, 1) - Q(s, 0) = lam - (1-p) h(s+1)
    is then affine too, and the next price where it reaches 0 for an attempting state s is where
    s turns to waiting: its index. No threshold structure and no renewal formula is used.
    """
    M = c.size - 1
    nxt = np.minimum(np.arange(M + 1) + 1, M)
    attempt = np.ones(M + 1, bool)  # optimal at lam = 0: h increases with the age
    W = np.full(n_index, np.nan)
    lam = 0.0
    while np.isnan(W).any():
        P = np.zeros((M + 1, M + 1))
        P[np.arange(M + 1), nxt] = np.where(attempt, p, 1.0)
        P[attempt, 0] += 1.0 - p
        L = np.eye(M + 1) - P
        L[:, 0] = 1.0  # unknowns (g, h(1), ..., h(M))
        h0, h1 = np.linalg.solve(L, np.stack([c, attempt.astype(float)], axis=1)).T
        slope, off = 1.0 - (1.0 - p) * h1[nxt], (1.0 - p) * h0[nxt]
        with np.errstate(divide="ignore", invalid="ignore"):
            root = np.where(slope != 0.0, off / slope, np.inf)
        ahead = root > lam * (1 - 1e-13)
        turn_off = attempt & (slope > 0) & ahead
        turn_on = ~attempt & (slope < 0) & ahead
        cand = np.where(turn_off | turn_on, root, np.inf)
        cand[M] = np.inf  # the last age keeps attempting (the chain stays unichain)
        lam = cand.min()
        flip = cand <= lam * (1 + 1e-12)
        assert np.isfinite(lam) and not np.any(flip & turn_on), "not indexable"
        W[np.flatnonzero(flip[:n_index])] = lam
        attempt &= ~flip
    return W


@pytest.fixture(scope="module")
def whittle_tables(net):
    # M = 120: a wait beyond age 60 + j has weight (p A^2)^j <= 0.27^j, 1e-35 at j = 60;
    # measured against the closed form: 2e-14 relative
    return [whittle_by_definition(direct_c(t, 121), net.erasure_prob, 61) for t in net.types]


@pytest.mark.parametrize("name", ["greedy-cost", "whittle"])
def test_index_schedulers_pick_largest_value(net, name, request):
    if name == "greedy-cost":
        table = [direct_c(t, 61) for t in net.types]
    else:
        table = request.getfixturevalue("whittle_tables")
    sched = make_scheduler(name, net)
    rng = np.random.default_rng(8)
    R = 40
    age = rng.integers(0, 61, size=(R, net.n_agents))
    v = np.stack([table[i][age[:, j]] for j, i in enumerate(net.type_index)], axis=1)
    sc = sched.scores(age, rngs(0, R))
    assert np.all(sc > 0)  # everyone requests
    sent = select_attempts(sc, age, net.capacity, rngs(1, R))
    assert np.all(sent.sum(1) == net.capacity)
    for r in range(R):
        # the C largest values (up to exact ties in value) are sent
        assert v[r, sent[r]].min() >= v[r, ~sent[r]].max() * (1 - 1e-12)


def test_whittle_scores_order_across_types_at_large_ages():
    """The float32 score must keep the order of W across types, even at ages near the cap."""
    net = make_network(100, capacity=25)
    sched = make_scheduler("whittle", net)
    cap = sched.max_age
    p, a, terms = net.erasure_prob, 1.0 / (1.0 - net.erasure_prob), 300
    W = []
    for t in net.types:
        # W(tau) solves J(tau; lam) = J(tau + 1; lam), J(k; lam) = (S(k) + lam a) / (k + a), with
        # S(k) = sum_{t<k} c(t) + sum_{j<300} p^j c(k+j) summed directly (tail below 0.27^300)
        c = direct_c(t, cap + 2 + terms)
        prefix = np.concatenate(([0.0], np.cumsum(c)))
        pw = p ** np.arange(terms)
        S = np.array([prefix[k] + pw @ c[k : k + terms] for k in range(cap + 2)])
        tau = np.arange(cap + 1)
        W.append((S[1:] * (tau + a) - S[:-1] * (tau + 1 + a)) / a)
    rng = np.random.default_rng(0)
    age = rng.integers(0, cap + 1, size=(20, net.n_agents))
    sc = sched.scores(age, rngs(0, 20))
    w = np.stack([W[i][age[:, j]] for j, i in enumerate(net.type_index)], axis=1)
    # wherever W differs by more than 1e-6 relative, the score order must agree (not invert)
    for r in range(20):
        i, j = np.triu_indices(net.n_agents, 1)
        big = w[r, i] > w[r, j] * (1 + 1e-6)
        assert np.all(sc[r, i][big] >= sc[r, j][big])


def test_round_robin_cycles_through_all_agents():
    for n, c in ((10, 3), (12, 4), (7, 6)):
        net = make_network(n, capacity=c)
        sched = make_scheduler("round-robin", net)
        sched.reset(2)
        age = np.zeros((2, n), dtype=np.int64)
        chosen = []
        for s in range(n):
            sc = sched.scores(age, rngs(0, 2))
            assert np.array_equal(sc[0], sc[1])  # runs share the cyclic order
            req = np.flatnonzero(sc[0] > 0)
            assert req.size == c
            assert set(req) == {(s * c + j) % n for j in range(c)}
            chosen.extend(req)
        # over N slots, every agent gets exactly C turns
        assert np.array_equal(np.bincount(chosen, minlength=n), np.full(n, c))
        sched.reset(2)
        assert set(np.flatnonzero(sched.scores(age, rngs(0, 2))[0] > 0)) == set(range(c))


def test_random_scheduler_is_uniform():
    n, c, T = 12, 4, 6000
    net = make_network(n, capacity=c)
    sched = make_scheduler("random", net)
    rs, ch = [np.random.default_rng(21)], [np.random.default_rng(22)]
    age = np.zeros((1, n), dtype=np.int64)
    counts = np.zeros(n)
    for _ in range(T):
        sent = select_attempts(sched.scores(age, rs), age, c, ch)
        assert sent.sum() == c
        counts += sent[0]
    p = c / n
    z = (counts - T * p) / math.sqrt(T * p * (1 - p))
    assert np.all(np.abs(z) < 4.5), z


# --------------------------------------------------------------------------- select_attempts

SCORE_VALUES = np.array([-1.0, -0.3, 0.0, 1e-30, 0.2, 0.5, 0.5000001, 1.0], dtype=np.float32)


@st.composite
def selection_case(draw):
    R = draw(st.integers(1, 4))
    N = draw(st.integers(2, 40))
    C = draw(st.integers(1, N - 1))
    age_bits = draw(st.integers(1, 16))
    tie_heavy = draw(st.booleans())
    if tie_heavy:
        sc = draw(st.lists(st.sampled_from(list(SCORE_VALUES)), min_size=R * N, max_size=R * N))
        ages = draw(st.lists(st.integers(0, min(3, (1 << age_bits) - 1)), min_size=R * N, max_size=R * N))
    else:
        sc = draw(st.lists(st.floats(-1, 1, width=32), min_size=R * N, max_size=R * N))
        ages = draw(st.lists(st.integers(0, (1 << age_bits) - 1), min_size=R * N, max_size=R * N))
    seed = draw(st.integers(0, 2**32 - 1))
    return (np.array(sc, np.float32).reshape(R, N), np.array(ages, np.int64).reshape(R, N), C, age_bits, seed)


@settings(max_examples=150, deadline=None)
@given(selection_case())
def test_select_attempts_properties(case):
    scores, age, C, age_bits, seed = case
    R = scores.shape[0]
    sent = select_attempts(scores, age, C, rngs(seed, R), age_bits)
    request = scores > 0
    assert sent.dtype == bool and sent.shape == scores.shape
    assert np.all(sent.sum(1) <= C)
    assert np.array_equal(sent.sum(1), np.minimum(request.sum(1), C))
    assert not np.any(sent & ~request)
    check_selection_order(sent, request, scores, age)
    # no capacity: every request is sent
    assert np.array_equal(select_attempts(scores, age, None, rngs(seed, R), age_bits), request)


def test_select_attempts_deterministic_given_rng():
    rng = np.random.default_rng(0)
    scores = rng.choice(SCORE_VALUES, size=(3, 30)).astype(np.float32)
    age = rng.integers(0, 4, size=(3, 30))
    a = select_attempts(scores, age, 5, rngs(9, 3))
    b = select_attempts(scores, age, 5, rngs(9, 3))
    assert np.array_equal(a, b)


def test_select_attempts_run_independent_of_batch():
    """A run's selection depends only on its own row and its own generator."""
    rng = np.random.default_rng(1)
    scores = rng.choice(SCORE_VALUES, size=(4, 30)).astype(np.float32)
    age = rng.integers(0, 4, size=(4, 30))
    batched = select_attempts(scores, age, 5, rngs(9, 4))
    gens = rngs(9, 4)
    for r in range(4):
        alone = select_attempts(scores[r : r + 1], age[r : r + 1], 5, [gens[r]])
        assert np.array_equal(alone[0], batched[r])


@pytest.mark.parametrize("age_bits", [1, 11, 16])
def test_ties_uniform_over_subsets(age_bits):
    """All 4 agents tie in (score, age); C = 2: each of the 6 pairs equally likely (chi-square)."""
    n, c, T = 4, 2, 12000
    rng = [np.random.default_rng(123 + age_bits)]
    scores = np.ones((1, n), np.float32)
    age = np.full((1, n), 3)
    pairs = {pair: 0 for pair in itertools.combinations(range(n), c)}
    for _ in range(T):
        sent = select_attempts(scores, age, c, rng, age_bits)
        pairs[tuple(np.flatnonzero(sent[0]))] += 1
    assert sum(pairs.values()) == T
    assert stats.chisquare(list(pairs.values())).pvalue > 1e-4


def test_ties_partial_uniform_and_priority_respected():
    """Two clear winners; the remaining slot is shared uniformly among a tie of five."""
    T = 10000
    rng = [np.random.default_rng(7)]
    scores = np.array([[1.0, 0.9, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, -1.0, 0.4]], np.float32)
    age = np.array([[0, 0, 2, 2, 2, 2, 2, 1, 9, 9]])  # agent 7 ties in score but has lower AoI
    counts = np.zeros(scores.shape[1])
    for _ in range(T):
        sent = select_attempts(scores, age, 3, rng)
        assert sent[0, 0] and sent[0, 1] and not sent[0, 7:].any()
        counts += sent[0]
    tied = counts[2:7]
    assert tied.sum() == T
    assert stats.chisquare(tied).pvalue > 1e-4


def test_ties_by_age_then_score_order():
    scores = np.array([[0.5, 0.5, 0.5, 0.7, 0.1]], np.float32)
    age = np.array([[5, 9, 7, 0, 100]])
    sent = select_attempts(scores, age, 3, [np.random.default_rng(0)])
    assert sent[0].tolist() == [False, True, True, True, False]


# per-type links: each type's p differs, and the schedulers must use each type's own
PER_TYPE = (0.1, 0.2, 0.4)


@pytest.fixture(scope="module")
def per_type_net():
    return make_network(12, capacity=3, erasure_prob=PER_TYPE)


def _lagrangian_thresholds(network, lam, ps):
    """Per type, the smallest k minimising the type's Lagrangian cycle cost at ``lam`` (p of
    ``ps``): the relaxed policy's threshold, computed type by type."""
    from matbp_envs.theory.aoi import lagrangian_cost

    out = []
    for t, p in zip(network.types, ps):
        costs = np.array([lagrangian_cost(t, p, k, lam) for k in range(1, 40)])
        out.append(1 + int(np.flatnonzero(costs <= costs.min() * (1 + 1e-12))[0]))
    return np.array(out)


@pytest.mark.parametrize("name", ["matbp", "matbp-wc", "relaxed"])
def test_threshold_schedulers_use_each_types_own_link(per_type_net, name):
    net = per_type_net
    lam = relaxed_solution(net).multiplier
    kappa = _lagrangian_thresholds(net, lam, PER_TYPE)
    assert not np.array_equal(kappa, _lagrangian_thresholds(net, lam, PER_TYPE[::-1]))  # p matters here
    sched = make_scheduler(name, net)
    eta = relaxed_solution(net).boundary_prob
    per_agent = kappa[net.type_index]
    idle = {"matbp": -1.0, "relaxed": -1.0, "matbp-wc": 0.5}[name]
    below = sched.scores((per_agent - 1)[None], rngs(0, 1))[0]
    above = sched.scores((per_agent + 1)[None], rngs(0, 1))[0]
    assert below.tolist() == [idle] * net.n_agents and above.tolist() == [1.0] * net.n_agents
    at = sched.scores(per_agent[None], rngs(0, 1))[0]
    sure = eta[net.type_index] == 1.0  # at the threshold: always for a type not randomised
    assert np.all(at[sure] == 1.0)


def test_whittle_uses_each_types_own_link(per_type_net):
    from matbp_envs.theory.whittle import whittle_index

    net = per_type_net
    sched = make_scheduler("whittle", net)
    rng = np.random.default_rng(7)
    for _ in range(50):
        age = rng.integers(0, 15, size=(1, net.n_agents))
        expected = np.array(
            [
                whittle_index(net.types[k], PER_TYPE[k], sched.max_age)[a]
                for k, a in zip(net.type_index, age[0], strict=True)
            ]
        )
        scores = sched.scores(age, rngs(0, 1))[0]
        # the scores order the agents as the indices of their own type and link do
        for i, j in itertools.combinations(range(net.n_agents), 2):
            if expected[i] > expected[j] * (1 + 1e-9) + 1e-12:
                assert scores[i] >= scores[j], (i, j, expected[i], expected[j])
            elif expected[j] > expected[i] * (1 + 1e-9) + 1e-12:
                assert scores[j] >= scores[i], (i, j, expected[i], expected[j])
    # and the link matters: type 0's index with type 2's p is another index
    assert not np.allclose(whittle_index(net.types[0], 0.1, 20), whittle_index(net.types[0], 0.4, 20))


@pytest.mark.parametrize("name", ["greedy-age", "greedy-cost", "round-robin", "random"])
def test_link_blind_schedulers_decide_as_on_a_uniform_network(per_type_net, name):
    """These never look at p: on per-type links they score exactly as with one p for all."""
    from matbp_envs.theory.aoi import cost

    uniform = make_network(12, capacity=3, erasure_prob=0.2)
    a, b = make_scheduler(name, per_type_net), make_scheduler(name, uniform)
    age = np.random.default_rng(3).integers(0, 15, size=(2, 12))
    sa, sb = a.scores(age, rngs(5, 2)), b.scores(age, rngs(5, 2))
    assert np.array_equal(sa, sb)
    if name == "greedy-cost":  # increasing in each agent's own slot cost c(tau)
        c = np.array([cost(per_type_net.types[k], age[0, i]) for i, k in enumerate(per_type_net.type_index)])
        order = np.argsort(c, kind="stable")
        assert np.all(np.diff(sa[0][order]) >= 0)
