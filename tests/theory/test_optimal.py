"""The exact optimum of (P1): the symmetric reduction against a plain brute force, the RVI
bracket, the truncation bound and the relaxed bound."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from matbp_envs import make_network
from matbp_envs.model import AgentType
from matbp_envs.theory.aoi import cost
from matbp_envs.theory.optimal import count_states, excess_per_visit, optimal_solution
from matbp_envs.theory.relaxed import relaxed_solution


def brute_force_gain(net, max_age, tol=1e-10):
    """Value iteration over every joint age vector, every subset of at most C agents attempted.

    Nothing is reduced: no symmetry, no restriction of the actions. Slot order as in the envs:
    pay c(tau), attempt, erase, then tau -> 0 if delivered else min(tau + 1, max_age).
    Returns the (min, max) of the last increment, which bracket the optimal gain.
    """
    n, cap = net.n_agents, net.capacity
    ps = net.agent_erasure_probs
    tix = net.type_index
    table = [cost(t, np.arange(max_age + 1)) for t in net.types]
    states = list(itertools.product(range(max_age + 1), repeat=n))
    index = {s: i for i, s in enumerate(states)}
    stage = np.array([sum(table[tix[i]][s[i]] for i in range(n)) / n for s in states])
    subsets = [a for r in range(cap + 1) for a in itertools.combinations(range(n), r)]
    trans = np.zeros((len(subsets), len(states), len(states)))
    for si, s in enumerate(states):
        for ai, att in enumerate(subsets):
            for bits in itertools.product((0, 1), repeat=len(att)):
                prob = 1.0
                nxt = [min(t + 1, max_age) for t in s]
                for b, i in zip(bits, att):
                    prob *= (1 - ps[i]) if b else ps[i]
                    if b:
                        nxt[i] = 0
                trans[ai, si, index[tuple(nxt)]] += prob
    h = np.zeros(len(states))
    for _ in range(100_000):
        q = np.stack([0.5 * (p @ h) for p in trans])  # lazy chain: aperiodic
        new = stage + q.min(axis=0) + 0.5 * h
        d = new - h
        h = new - new[0]
        if d.max() - d.min() < tol:
            return d.min(), d.max()
    raise AssertionError("brute force did not converge")


CASES = [
    (dict(n_agents=2, capacity=1, erasure_prob=0.2), 7),
    (dict(n_agents=3, capacity=1, erasure_prob=0.2), 6),
    (dict(n_agents=3, capacity=2, erasure_prob=0.3), 5),
    (dict(n_agents=3, capacity=1, erasure_prob=(0.1, 0.2, 0.4)), 6),
    (dict(n_agents=3, capacity=1, erasure_prob=0.2, counts=(0, 0, 3)), 6),  # one type: all exchangeable
]


@pytest.mark.parametrize(("kwargs", "max_age"), CASES)
def test_reduction_equals_brute_force(kwargs, max_age):
    net = make_network(**kwargs)
    lo, hi = brute_force_gain(net, max_age)
    sol = optimal_solution(net, max_age=max_age, tol=1e-11)
    assert sol.bounds[0] <= sol.average_cost <= sol.bounds[1]
    assert sol.average_cost == pytest.approx(0.5 * (lo + hi), rel=1e-9)
    assert sol.n_states <= count_states(net.counts, net.capacity, max_age)


@settings(max_examples=12, deadline=None)
@given(
    n=st.integers(2, 3),
    data=st.data(),
    p=st.floats(0.0, 0.6),
    max_age=st.integers(2, 5),
)
def test_reduction_equals_brute_force_property(n, data, p, max_age):
    cap = data.draw(st.integers(1, n - 1))
    a = data.draw(st.sampled_from([0.5, 1.0, 1.15]))
    types = [AgentType(A=a, share=0.5), AgentType(A=1.05, C_W=2.0, share=0.5)]
    net = make_network(n, capacity=cap, erasure_prob=p, agent_types=types)
    lo, hi = brute_force_gain(net, max_age)
    sol = optimal_solution(net, max_age=max_age, tol=1e-11)
    assert sol.average_cost == pytest.approx(0.5 * (lo + hi), rel=1e-8, abs=1e-9)


@pytest.mark.parametrize("erasure_prob", [0.2, (0.1, 0.2, 0.4)])
def test_truncation_brackets_larger_caps(erasure_prob):
    # g_M <= g_M' <= upper bound at M, for every M' >= M; and the bound shrinks with M
    net = make_network(4, capacity=1, erasure_prob=erasure_prob)
    small, big = optimal_solution(net, max_age=9), optimal_solution(net, max_age=13)
    assert small.bounds[0] <= big.bounds[1]
    assert big.bounds[0] <= small.upper_bound
    assert big.truncation_bound < small.truncation_bound
    assert small.upper_bound == small.bounds[1] + small.truncation_bound


@pytest.mark.parametrize(
    "kwargs",
    [dict(n_agents=3, capacity=1), dict(n_agents=4, capacity=1), dict(n_agents=4, capacity=2, erasure_prob=0.4)],
)
def test_optimum_above_relaxed_bound(kwargs):
    net = make_network(**kwargs)
    sol = optimal_solution(net, max_age=10)
    assert sol.bounds[0] >= relaxed_solution(net).lower_bound


def test_excess_per_visit_against_direct_sum():
    # D = G_0 + G_1 with G_0 ~ Geom(0.8), G_1 ~ Geom(0.7): sum P(D > s) (c(min(M+s, M')) - c(M))
    t = AgentType(A=1.15)
    m, m_env = 5, 40
    got = excess_per_visit(t, 0.2, 0.3, 1, m, m_env)
    d = np.arange(1, 400)
    pmf = np.zeros(400)
    for g0 in d:
        for g1 in range(1, 400 - g0):
            pmf[g0 + g1] += 0.8 * 0.2 ** (g0 - 1) * 0.7 * 0.3 ** (g1 - 1)
    surv = 1.0 - np.cumsum(pmf)  # P(D > s)
    c = cost(t, np.minimum(m + np.arange(400), m_env))
    want = float(np.sum(surv * (c - c[0])))
    assert got == pytest.approx(want, rel=1e-9)
    assert got >= 0


def test_default_cap_and_fields():
    net = make_network(3, capacity=1)
    sol = optimal_solution(net)
    assert sol.max_age >= 8 and sol.env_max_age == 790
    assert sol.actions.shape[1] == net.n_types and np.all(sol.actions.sum(axis=1) == 1)
    assert sol.policy.shape == sol.keys.shape == (sol.n_states,)
    assert np.all(np.diff(sol.keys) > 0)
    assert sol.iterations > 0 and sol.bounds[1] - sol.bounds[0] < 1e-8 * sol.average_cost


def test_validation():
    net = make_network(3, capacity=1)
    with pytest.raises(TypeError, match="Network"):
        optimal_solution("net")
    with pytest.raises(ValueError, match=r"has at least \d+ reduced states, more than max_states = 100"):
        optimal_solution(net, max_age=8, max_states=100)
    with pytest.raises(ValueError, match="exceeds env_max_age"):
        optimal_solution(net, max_age=50, env_max_age=40)
    with pytest.raises(ValueError, match="max_age must be >= 2"):
        optimal_solution(net, max_age=1)
    with pytest.raises(ValueError, match="tol"):
        optimal_solution(net, tol=0.0)
    with pytest.raises(ValueError, match="did not reach"):
        optimal_solution(net, max_age=6, max_iter=2)
    with pytest.raises(ValueError, match="reduced states"):
        optimal_solution(make_network(100, capacity=25))


def brute_force_policy_cost(net, max_age, choose):
    """Exact average cost of the stationary policy ``choose(ages) -> attempted agents`` on the
    full joint chain capped at ``max_age``: its stationary law from (P^T - I) pi = 0, sum pi = 1,
    over the states reachable from every age 0."""
    n = net.n_agents
    ps = net.agent_erasure_probs
    tix = net.type_index
    table = [cost(t, np.arange(max_age + 1)) for t in net.types]
    start = (0,) * n
    index, order, edges = {start: 0}, [start], []
    for s in order:  # grows while it is read: a breadth-first search
        att = choose(np.array(s))
        for bits in itertools.product((0, 1), repeat=len(att)):
            prob = 1.0
            nxt = [min(t + 1, max_age) for t in s]
            for b, i in zip(bits, att):
                prob *= (1 - ps[i]) if b else ps[i]
                if b:
                    nxt[i] = 0
            nxt = tuple(nxt)
            if nxt not in index:
                index[nxt] = len(order)
                order.append(nxt)
            edges.append((index[s], index[nxt], prob))
    m = len(order)
    p = np.zeros((m, m))
    for i, j, w in edges:
        p[i, j] += w
    a = np.vstack([p.T - np.eye(m), np.ones(m)])
    pi = np.linalg.lstsq(a, np.r_[np.zeros(m), 1.0], rcond=None)[0]
    stage = np.array([sum(table[tix[i]][s[i]] for i in range(n)) / n for s in order])
    return float(pi @ stage)


def scheduler_choice(scheduler):
    return lambda ages: np.flatnonzero(scheduler.scores(ages[None], None)[0] > 0)


@pytest.mark.parametrize(
    "kwargs", [dict(n_agents=3, capacity=1), dict(n_agents=3, capacity=1, erasure_prob=(0.1, 0.2, 0.4))]
)
def test_shipped_policy_within_bounds_on_larger_cap(kwargs):
    # pi+ (what the scheduler runs) on the unreduced chain with a larger cap M' costs at most the
    # upper bound; the optimum there (brute force) is at least the lower bound
    from matbp_envs.policies.schedulers import OptimalScheduler

    net = make_network(**kwargs)
    m, m_env = 5, 9
    sol = optimal_solution(net, max_age=m, env_max_age=m_env, tol=1e-11)
    assert sol.truncation_bound > 1e-3  # a cap that matters
    pi_plus = brute_force_policy_cost(net, m_env, scheduler_choice(OptimalScheduler(net, m_env, solution=sol)))
    opt_lo, opt_hi = brute_force_gain(net, m_env)
    assert sol.bounds[0] <= opt_lo + 1e-9
    assert opt_hi - 1e-9 <= pi_plus <= sol.upper_bound + 1e-9
    # the truncated policy on its own chain costs g_M
    exact = brute_force_policy_cost(net, m, lambda ages: _truncated_choice(sol, net, ages))
    assert exact == pytest.approx(sol.average_cost, rel=1e-9)


def _truncated_choice(sol, net, ages):
    blocks = np.concatenate(([0], np.cumsum(net.counts)))
    order = [lo + np.argsort(-ages[lo:hi], kind="stable") for lo, hi in zip(blocks[:-1], blocks[1:])]
    canon = np.concatenate([ages[o] for o in order])[None]
    idx, found = sol.lookup(canon)
    assert found[0]
    take = sol.actions[sol.truncated_policy[idx[0]]]
    return np.concatenate([o[:k] for o, k in zip(order, take)]).astype(int)


def test_rvi_bracket_contains_the_gain():
    # a loose tolerance stops early: the bracket is wide and still holds the (brute-force) gain
    net = make_network(3, capacity=1, erasure_prob=(0.1, 0.2, 0.4))
    lo, hi = brute_force_gain(net, 6)
    loose = optimal_solution(net, max_age=6, tol=1e-3)
    assert loose.bounds[1] - loose.bounds[0] > 1e-6
    assert loose.bounds[0] <= lo and hi <= loose.bounds[1]


def test_excess_per_visit_without_erasures():
    # p = 0: D = K + 1 slots exactly, X = sum_{s<=K} (c(M + s) - c(M))
    t = AgentType(A=1.0)
    c = cost(t, np.arange(5, 12))
    assert excess_per_visit(t, 0.0, 0.0, 3, 5, 40) == pytest.approx(float(np.sum(c[1:4] - c[0])), rel=1e-12)


@pytest.mark.parametrize("limit", [400_000, 2_000_000])
def test_the_default_cap_is_the_largest_that_fits_down_to_half_of_four_n_over_c(limit):
    from matbp_envs.theory.optimal import default_cap, fitting_cap

    small = make_network(4, capacity=1)
    assert fitting_cap(small, limit) == default_cap(small) == 4 * 4 // 1 + 8
    net = make_network(6, capacity=2)
    cap = fitting_cap(net, limit)
    assert 20 // 2 <= cap < default_cap(net) == 20
    assert count_states(net.counts, 2, cap) <= limit < count_states(net.counts, 2, cap + 1)
    # nothing fits: the default, which the solver refuses naming its size
    big = make_network(40, capacity=10)
    assert fitting_cap(big, limit) == default_cap(big)
