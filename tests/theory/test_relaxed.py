"""The relaxed problem: optimal thresholds, bisection, randomisation, the lower bound."""

from __future__ import annotations

import numpy as np
import pytest

from matbp_envs import make_network, make_scheduler, relaxed_solution
from matbp_envs.core.scheduling import SchedulingModel
from matbp_envs.core.streams import channel_rng, scheduler_rng
from matbp_envs.model import AgentType, paper_types
from matbp_envs.theory.aoi import lagrangian_cost
from matbp_envs.theory.relaxed import optimal_threshold, randomised_threshold_stats

CW2 = np.array([[2.0, 0.5], [0.5, 1.0]])


def mtype(A, C_W=CW2, share=1.0):
    n = np.shape(A)[0]
    return AgentType(A=A, B=np.ones((n, 1)), C_W=C_W, Q=np.eye(n), x0_cov=np.eye(n), share=share)


# --------------------------------------------------------------------------- direct helpers


def direct_c(t, n):
    """c(0..n-1) = tau w(tau) with w from the defining sum."""
    A, C_W = t.A, t.C_W
    w, P, out = 0.0, np.eye(A.shape[0]), np.zeros(n)
    for tau in range(1, n):
        w += np.trace(P.T @ P @ C_W)
        P = A @ P
        out[tau] = tau * w
    return out


def direct_S(t, p, K, terms=300):
    """S(k) = sum_{t<k} c(t) + sum_{j<terms} p^j c(k+j), k = 0..K."""
    c = direct_c(t, K + terms + 1)
    pw = p ** np.arange(terms)
    prefix = np.concatenate(([0.0], np.cumsum(c)))
    return np.array([prefix[k] + pw @ c[k : k + terms] for k in range(K + 1)])


def dual_function(S_list, counts, C, p, lams):
    """g(lam) = (1/N)[sum_i N_i min_kappa J_i(kappa; lam) - lam C], brute force over kappa."""
    a = 1 / (1 - p)
    lams = np.asarray(lams, float)
    total = -lams * C
    for S, n in zip(S_list, counts):
        k = np.arange(S.size)
        J = (S[None, :] + lams[:, None] * a) / (k[None, :] + a)
        total = total + n * J.min(axis=1)
    return total / sum(counts)


def brute_rate(S_list, counts, p, lam):
    a = 1 / (1 - p)
    out = 0.0
    for S, n in zip(S_list, counts):
        k = np.arange(S.size)
        kappa = int(np.argmin((S + lam * a) / (k + a)))
        out += n / (1 + kappa * (1 - p))
    return out


def simulate_chain(t, p, kappa, eta, n_agents, burn_in, slots, seed):
    rng = np.random.default_rng(seed)
    c = direct_c(t, kappa + 400)
    tau = np.zeros(n_agents, dtype=np.int64)
    cost_sum = np.zeros(n_agents)
    att_sum = np.zeros(n_agents)
    for k in range(burn_in + slots):
        attempt = (tau > kappa) | ((tau == kappa) & (rng.random(n_agents) < eta))
        delivered = attempt & (rng.random(n_agents) >= p)
        if k >= burn_in:
            cost_sum += c[tau]
            att_sum += attempt
        tau = np.where(delivered, 0, tau + 1)
    return cost_sum / slots, att_sum / slots


def mean_se(x):
    x = np.asarray(x, float)
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(x.size))


# --------------------------------------------------------------------------- optimal_threshold

THRESHOLD_TYPES = [
    ("A=0.5", AgentType(A=0.5, C_W=5.0), 0.2),
    ("A=1", AgentType(A=1.0, C_W=5.0), 0.2),
    ("A=1.15", AgentType(A=1.15, C_W=5.0), 0.2),
    ("A=1.15 p=0.5", AgentType(A=1.15, C_W=5.0), 0.5),
    ("A=0.9 p=0", AgentType(A=0.9, C_W=1.0), 0.0),
    ("non-normal", mtype([[0.9, 2.0], [0.0, 0.7]]), 0.3),
    ("eig-one", mtype([[1.0, 1.0], [0.0, 0.5]]), 0.4),
]


@pytest.mark.parametrize("label, t, p", THRESHOLD_TYPES, ids=[x[0] for x in THRESHOLD_TYPES])
def test_optimal_threshold_is_brute_force_argmin(label, t, p):
    kappas = range(201)
    # J(kappa; lam) is affine in lam: two evaluations per kappa give it at every price.
    J0 = np.array([lagrangian_cost(t, p, k, 0.0) for k in kappas])
    J1 = np.array([lagrangian_cost(t, p, k, 1.0) for k in kappas])
    spot = [lagrangian_cost(t, p, k, 123.0) for k in (0, 7, 150)]
    np.testing.assert_allclose(spot, J0[[0, 7, 150]] + 123.0 * (J1 - J0)[[0, 7, 150]], rtol=1e-9)
    checked = 0
    for lam in np.concatenate(([0.0], np.logspace(-1, 5, 60))):
        J = J0 + lam * (J1 - J0)
        best = int(np.argmin(J))  # smallest minimiser on ties
        if best >= 190:
            continue  # the brute-force range is not wide enough for this price
        assert optimal_threshold(t, p, float(lam)) == best, lam
        checked += 1
    assert checked >= 20


def test_optimal_threshold_on_exact_ties_takes_smaller():
    # A = 1, p = 0: S(k) = sum_{t<=k} 5 t^2 and J(k; lam) = (S(k) + lam)/(k+1). J(0) = J(1) at
    # lam = S(1) * 1 - S(0) * 2 ... solve (S0 + lam)/1 = (S1 + lam)/2 -> lam = S1 - 2 S0 = 5.
    t = AgentType(A=1.0, C_W=5.0)
    assert optimal_threshold(t, 0.0, 5.0) == 0
    assert optimal_threshold(t, 0.0, 5.0 + 1e-9) == 1
    with pytest.raises(ValueError):
        optimal_threshold(t, 0.2, -1.0)
    with pytest.raises(ValueError):
        optimal_threshold(t, 0.2, float("nan"))


def test_optimal_threshold_is_monotone_in_price():
    t = AgentType(A=1.15, C_W=5.0)
    ks = [optimal_threshold(t, 0.2, lam) for lam in np.logspace(-2, 8, 200)]
    assert all(np.diff(ks) >= 0) and ks[0] == 0 and ks[-1] > 10


def test_optimal_threshold_beyond_initial_table():
    # Slowly growing cost and a high price: the minimiser lies beyond the default table size 64.
    t = AgentType(A=0.5, C_W=1.0)
    lam = 2e5
    k = optimal_threshold(t, 0.2, lam)
    assert k > 64
    J = lambda kk: lagrangian_cost(t, 0.2, kk, lam)
    assert J(k) <= J(k - 1) and J(k) <= J(k + 1)
    assert all(J(k) <= J(kk) for kk in range(0, 3 * k, 7))


# --------------------------------------------------------------------------- bisection and LB

NETWORKS = {
    "paper N=100 C=25": lambda: make_network(100, capacity=25, erasure_prob=0.2),
    "paper N=900 alpha=.45": lambda: make_network(900, capacity_ratio=0.45, erasure_prob=0.2),
    "paper N=30 C=1": lambda: make_network(30, capacity=1, erasure_prob=0.2),
    "paper N=30 C=29": lambda: make_network(30, capacity=29, erasure_prob=0.2),
    "paper p=0.5": lambda: make_network(60, capacity=20, erasure_prob=0.5),
    "paper p=0": lambda: make_network(60, capacity=10, erasure_prob=0.0),
    "matrix mix": lambda: make_network(
        50,
        capacity=12,
        erasure_prob=0.3,
        agent_types=[
            mtype([[0.9, 2.0], [0.0, 0.7]], share=0.4),
            mtype([[1.0, 1.0], [0.0, 0.5]], share=0.4),
            AgentType(A=1.15, C_W=5.0, share=0.2),
        ],
    ),
    # sum of rates hits C exactly at kappa = 1 (N/2 = C): a flat dual, eta at an end point
    "exact fit": lambda: make_network(10, capacity=5, erasure_prob=0.0, agent_types=[AgentType(A=1.0, C_W=5.0)]),
    # two copies of one type switch at the same price
    "duplicate types": lambda: make_network(
        40,
        capacity=9,
        erasure_prob=0.2,
        agent_types=[AgentType(A=1.15, C_W=5.0, share=0.5), AgentType(A=1.15, C_W=5.0, share=0.5)],
    ),
}


@pytest.fixture(scope="module", params=sorted(NETWORKS))
def solved(request):
    net = NETWORKS[request.param]()
    return net, relaxed_solution(net)


@pytest.fixture(scope="module")
def direct_tables(solved):
    """Direct S(k) per type, for k well beyond the largest threshold the solution uses."""
    net, sol = solved
    K = max(200, int(1.5 * sol.thresholds.max()) + 20)
    return [direct_S(t, net.erasure_prob, K) for t in net.types]


def test_expected_attempts_equal_capacity(solved):
    net, sol = solved
    assert sol.expected_attempts == pytest.approx(net.capacity, rel=0, abs=1e-9)
    # per-type rates agree with the renewal formula of the randomised policy
    for i, t in enumerate(net.types):
        kappa, eta = int(sol.thresholds[i]), float(sol.boundary_prob[i])
        assert 0.0 <= eta <= 1.0
        length = kappa + 1 + (1 - eta * (1 - net.erasure_prob)) / (1 - net.erasure_prob)
        assert sol.attempt_rates[i] == pytest.approx(1 / ((1 - net.erasure_prob) * length), rel=1e-12)


def test_relaxed_cost_equals_lower_bound(solved):
    _, sol = solved
    assert sol.relaxed_cost == pytest.approx(sol.lower_bound, rel=1e-9)
    assert sol.lower_bound > 0 and sol.multiplier > 0


def test_lower_bound_is_dual_maximum(solved, direct_tables):
    net, sol = solved
    p, C = net.erasure_prob, net.capacity
    S_list = direct_tables
    K = S_list[0].size - 1
    # At a price where the brute-force total rate is <= C the dual's slope is <= 0, and it stays
    # so beyond (rates do not increase with the price): the maximiser lies in [0, hi].
    hi = 1.0
    while brute_rate(S_list, net.counts, p, hi) > C:
        hi *= 2
    assert all(np.argmin((S + hi / (1 - p)) / (np.arange(S.size) + 1 / (1 - p))) < K - 10 for S in S_list)
    lams = np.linspace(0.0, hi, 20001)
    h = lams[1] - lams[0]
    g = np.concatenate([dual_function(S_list, net.counts, C, p, chunk) for chunk in np.array_split(lams, 20)])
    scale = max(1.0, abs(sol.lower_bound))
    assert np.all(g <= sol.lower_bound + 1e-9 * scale)
    # the dual is concave piecewise linear with slope in [-C/N, 1 - C/N]: the grid max is within h
    assert sol.lower_bound - g.max() <= h * max(C, net.n_agents - C) / net.n_agents + 1e-9 * scale
    # and lam* attains it
    g_star = dual_function(S_list, net.counts, C, p, [sol.multiplier])[0]
    assert g_star == pytest.approx(sol.lower_bound, rel=1e-9)


def test_thresholds_are_optimal_at_multiplier(solved, direct_tables):
    net, sol = solved
    p, lam = net.erasure_prob, sol.multiplier
    a = 1 / (1 - p)
    for i, t in enumerate(net.types):
        S = direct_tables[i]
        J = (S + lam * a) / (np.arange(S.size) + a)
        k = int(sol.thresholds[i])
        assert J[k] == pytest.approx(J.min(), rel=1e-9)
        if sol.boundary_prob[i] < 1.0:  # mixing kappa and kappa + 1: both optimal at lam*
            assert J[k + 1] == pytest.approx(J.min(), rel=1e-9)


def test_lower_bound_decreases_with_capacity():
    lbs = [relaxed_solution(make_network(60, capacity=c)).lower_bound for c in range(1, 60, 4)]
    assert all(np.diff(lbs) < 0)


def test_million_agents_solves():
    types = paper_types()
    net = make_network(10**6, capacity_ratio=0.25, agent_types=types)
    sol = relaxed_solution(net)
    assert sol.expected_attempts == pytest.approx(250_000, rel=1e-12)
    assert sol.relaxed_cost == pytest.approx(sol.lower_bound, rel=1e-9)
    # The per-agent problem depends on N only through C/N (0.25 for both) and the shares s
    # (333334/10^6 against 1/3). LB(s) = max_lam [sum_i s_i J*_i(lam) - lam C/N] is a maximum of
    # functions affine in s, so LB(s') - LB(s) lies between (s' - s) . J*(lam*(s)) and
    # (s' - s) . J*(lam*(s')), J*_i(lam) = min_k J_i(k; lam) from the direct series (measured:
    # both ends within 1.2e-15 of the difference, -1.8e-5).
    small_net = make_network(300, capacity_ratio=0.25, agent_types=types)
    small = relaxed_solution(small_net)
    a = 1 / (1 - 0.2)
    tables = [direct_S(t, 0.2, 200) for t in types]
    j_star = lambda lam: np.array([((S + lam * a) / (np.arange(S.size) + a)).min() for S in tables])
    ds = np.array(net.counts) / net.n_agents - np.array(small_net.counts) / small_net.n_agents
    diff = sol.lower_bound - small.lower_bound
    ends = sorted([ds @ j_star(small.multiplier), ds @ j_star(sol.multiplier)])
    assert ends[0] - 1e-12 <= diff <= ends[1] + 1e-12, (diff, ends)


# --------------------------------------------------------------------------- randomisation


RANDOMISED = [
    ("A=1.15", AgentType(A=1.15, C_W=5.0), 0.2, 2, 0.3),
    ("A=0.5", AgentType(A=0.5, C_W=5.0), 0.5, 5, 0.7),
    ("non-normal", mtype([[0.9, 2.0], [0.0, 0.7]]), 0.3, 3, 0.5),
    ("kappa=0", AgentType(A=1.0, C_W=5.0), 0.2, 0, 0.4),
]


@pytest.mark.parametrize("label, t, p, kappa, eta", RANDOMISED, ids=[x[0] for x in RANDOMISED])
def test_randomised_threshold_stats_monte_carlo(label, t, p, kappa, eta):
    rate, avg = randomised_threshold_stats(t, p, kappa, eta)
    costs, atts = simulate_chain(t, p, kappa, eta, n_agents=2000, burn_in=100, slots=1500, seed=4242 + kappa)
    m, se = mean_se(atts)
    assert abs(m - rate) <= 4 * se
    m, se = mean_se(costs)
    assert abs(m - avg) <= 4 * se


@pytest.mark.parametrize("label, t, p, kappa, eta", RANDOMISED, ids=[x[0] for x in RANDOMISED])
def test_randomised_threshold_end_points(label, t, p, kappa, eta):
    """eta = 1 is threshold kappa, eta = 0 is threshold kappa + 1 (renewal formulas)."""
    S = direct_S(t, p, kappa + 2)
    for e, k in ((1.0, kappa), (0.0, kappa + 1)):
        rate, avg = randomised_threshold_stats(t, p, kappa, e)
        assert rate == pytest.approx(1 / (1 + k * (1 - p)), rel=1e-12)
        assert avg == pytest.approx(S[k] / (k + 1 / (1 - p)), rel=1e-10)
    with pytest.raises(ValueError):
        randomised_threshold_stats(t, p, kappa, 1.5)


# --------------------------------------------------------------------------- Monte Carlo


def run_batched(net, name, enforce, n_runs, burn_in, slots, seed):
    """Per-run averages (cost per agent and slot, attempts per slot) of a scheduler."""
    model = SchedulingModel(net, enforce_capacity=enforce)
    sched = make_scheduler(name, net)
    sched.reset(n_runs)
    ch = [channel_rng(seed + r) for r in range(n_runs)]
    sc = [scheduler_rng(seed + r) for r in range(n_runs)]
    age = model.initial_age(n_runs)
    cost = np.zeros(n_runs)
    att = np.zeros(n_runs)
    max_att = 0
    for k in range(burn_in + slots):
        age, out = model.step(age, sched.scores(age, sc), ch)
        if k >= burn_in:
            cost += out.cost
            att += out.attempts
        max_att = max(max_att, int(out.attempts.max()))
    return cost / slots, att / slots, max_att


@pytest.fixture(scope="module")
def paper_net():
    return make_network(100, capacity=25, erasure_prob=0.2)


def test_relaxed_policy_monte_carlo_matches_bound(paper_net):
    sol = relaxed_solution(paper_net)
    assert np.any(sol.boundary_prob < 1)  # the randomisation is exercised
    cost, att, max_att = run_batched(paper_net, "relaxed", False, n_runs=60, burn_in=200, slots=2000, seed=2024)
    m, se = mean_se(cost)
    assert abs(m - sol.lower_bound) <= 4 * se, (m, se, sol.lower_bound)
    m, se = mean_se(att)
    assert abs(m - paper_net.capacity) <= 4 * se, (m, se)
    assert max_att > paper_net.capacity  # the relaxed policy does exceed C in some slots


@pytest.mark.parametrize("name", ["matbp", "matbp-wc", "whittle", "greedy-age"])
def test_feasible_policies_cost_at_least_bound(paper_net, name):
    lb = relaxed_solution(paper_net).lower_bound
    cost, att, max_att = run_batched(paper_net, name, True, n_runs=20, burn_in=200, slots=1000, seed=77)
    assert max_att <= paper_net.capacity
    m, se = mean_se(cost)
    assert m + 4 * se >= lb, (name, m, se, lb)


def test_exact_fit_multiplier_is_the_lowest_price_that_fits():
    """N = 10, C = 5, p = 0, A = 1: threshold 1 (one attempt every 2 slots) fits exactly.

    By hand, with a = 1/(1-p) = 1: S(0) = 0, S(1) = c(1) = C_W, so J(0; lam) = lam and
    J(1; lam) = (C_W + lam) / 2 tie at lam = C_W, the lowest price at which kappa = 1 is optimal;
    the relaxed cost is S(1) / 2 = C_W / 2. C_W = 0.5 puts lam* below the first bracket [0, 1].
    """
    from matbp_envs.model import Network

    t = AgentType(A=1.0, B=1.0, C_W=0.5, Q=1.0, R=1.0, share=1.0)
    sol = relaxed_solution(Network(types=(t,), counts=(10,), capacity=5, erasure_prob=0.0))
    assert sol.multiplier == pytest.approx(0.5, rel=1e-12)
    assert sol.thresholds.tolist() == [1] and sol.boundary_prob.tolist() == [1.0]
    assert sol.thresholds.dtype.kind == "i" and sol.capacity == 5
    assert sol.lower_bound == pytest.approx(0.25, rel=1e-12)


def test_empty_type_with_a_diverging_tail_is_ignored():
    from matbp_envs.model import Network

    ok = paper_types()[0]
    bad = AgentType(A=3.0, B=1.0, C_W=1.0, Q=1.0, R=1.0, name="bad")  # p rho^2 = 1.8 >= 1
    sol = relaxed_solution(Network(types=(ok, bad), counts=(20, 0), capacity=5, erasure_prob=0.2))
    alone = relaxed_solution(Network(types=(ok,), counts=(20,), capacity=5, erasure_prob=0.2))
    assert sol.lower_bound == alone.lower_bound and sol.multiplier == alone.multiplier
    # no agents: no cost, reported at threshold 0 (attempt every slot)
    assert sol.type_costs[1] == 0.0 and sol.thresholds[1] == 0 and sol.attempt_rates[1] == 1.0


def test_optimal_threshold_messages():
    t = paper_types()[0]
    with pytest.raises(ValueError, match=r"^lam must be finite and >= 0, got -1.0$"):
        optimal_threshold(t, 0.2, -1.0)
    with pytest.raises(ValueError, match=r"^eta must be in \[0, 1\], got 1.5$"):
        randomised_threshold_stats(t, 0.2, 3, 1.5)
    # c(tau) ~ 1e6^tau overflows float64 before tau = 64 (p rho^2 = 0.1 keeps the tail finite)
    steep = AgentType(A=1e3, B=1.0, C_W=1.0, Q=1.0, R=1.0, name="steep")
    with pytest.raises(
        ValueError,
        match=r"^type steep: at price lam = 1 its optimal threshold exceeds "
        r"the largest tau with a finite c\(tau\) in float64; the capacity "
        r"is far too small for this network \(costs overflow float64\)$",
    ):
        optimal_threshold(steep, 1e-7, 1.0)
