"""AoI maths: w, c, the tail T(k), S(kappa), R(kappa), against direct sums and Monte Carlo."""

from __future__ import annotations

import re

import numpy as np
import pytest

from matbp_envs.model import AgentType, paper_types
from matbp_envs.theory.aoi import (
    CostTable,
    attempt_rate,
    cost,
    cycle_cost,
    default_max_age,
    lagrangian_cost,
    tail_cost,
    weight,
)


def mtype(A, C_W):
    n = np.shape(A)[0]
    return AgentType(A=A, B=np.ones((n, 1)), C_W=C_W, Q=np.eye(n), x0_cov=np.eye(n))


CW2 = np.array([[2.0, 0.5], [0.5, 1.0]])
NON_NORMAL = mtype([[0.9, 2.0], [0.0, 0.7]], CW2)  # A A^T != A^T A
EIG_ONE = mtype([[1.0, 1.0], [0.0, 0.5]], CW2)  # eigenvalues 1 and 0.5
JORDAN_ONE = mtype([[1.0, 1.0], [0.0, 1.0]], np.eye(2))  # defective, double eigenvalue 1
ROTATION = mtype([[0.0, -1.1], [1.1, 0.0]], CW2)  # complex eigenvalues, |lambda| = 1.1
MATRIX_TYPES = {"non-normal": NON_NORMAL, "eig-one": EIG_ONE, "jordan": JORDAN_ONE, "rotation": ROTATION}
SCALARS = [0.5, 1.15, -0.8, 0.0, 1.0, -1.0]


# --------------------------------------------------------------------------- direct sums


def direct_w(A, C_W, tau):
    """w(tau) = sum_{l=1..tau} tr((A^{l-1})^T A^{l-1} C_W), one matrix power at a time."""
    A, C_W = np.atleast_2d(np.asarray(A, float)), np.atleast_2d(np.asarray(C_W, float))
    total, P = 0.0, np.eye(A.shape[0])
    for _ in range(tau):
        total += np.trace(P.T @ P @ C_W)
        P = A @ P
    return total


def direct_c_table(A, C_W, n):
    """c(0..n-1) = tau w(tau), built incrementally (same formula, no shortcut)."""
    A, C_W = np.atleast_2d(np.asarray(A, float)), np.atleast_2d(np.asarray(C_W, float))
    w, P, out = 0.0, np.eye(A.shape[0]), np.zeros(n)
    for tau in range(1, n):
        w += np.trace(P.T @ P @ C_W)
        P = A @ P
        out[tau] = tau * w
    return out


def direct_tail(A, C_W, p, k, terms):
    c = direct_c_table(A, C_W, k + terms)
    j = np.arange(terms)
    return float(np.sum(p**j * c[k + j]))


def terms_for(p, rho):
    """Series length so that (p rho^2)^J (with polynomial factors) is far below 1e-16."""
    q = max(p * max(rho, 1.0) ** 2, 1e-3)
    return int(np.ceil(60 / -np.log10(q))) + 60 if p > 0 else 1


# --------------------------------------------------------------------------- w and c


@pytest.mark.parametrize("A", SCALARS)
def test_scalar_weight_and_cost_against_direct_sum(A):
    t = AgentType(A=A, C_W=3.0)
    taus = np.arange(0, 60)
    expected_w = np.array([direct_w(A, 3.0, k) for k in taus])
    np.testing.assert_allclose(weight(t, taus), expected_w, rtol=1e-12, atol=0)
    np.testing.assert_allclose(cost(t, taus), taus * expected_w, rtol=1e-12, atol=0)
    assert float(weight(t, 0)) == 0.0 and float(cost(t, 0)) == 0.0
    assert float(weight(t, 1)) == pytest.approx(3.0, rel=1e-14)  # w(1) = tr(C_W)


def test_scalar_weight_closed_form():
    # w = C_W (1 - A^{2 tau}) / (1 - A^2), and C_W tau at A^2 = 1 (docs/theory.md §1.4).
    taus = np.arange(30)
    np.testing.assert_allclose(weight(AgentType(A=0.5, C_W=5.0), taus), 5 * (1 - 0.25**taus) / 0.75, rtol=1e-13)
    np.testing.assert_allclose(weight(AgentType(A=1.0, C_W=5.0), taus), 5.0 * taus, rtol=0)


@pytest.mark.parametrize("name", sorted(MATRIX_TYPES))
def test_matrix_weight_and_cost_against_direct_sum(name):
    t = MATRIX_TYPES[name]
    taus = np.arange(0, 50)
    expected_w = np.array([direct_w(t.A, t.C_W, k) for k in taus])
    np.testing.assert_allclose(weight(t, taus), expected_w, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cost(t, taus), taus * expected_w, rtol=1e-12, atol=1e-12)
    # shape of the input is kept, unordered input works
    sample = np.array([[3, 0], [7, 1]])
    np.testing.assert_allclose(cost(t, sample), sample * expected_w[sample], rtol=1e-12)


@pytest.mark.parametrize("t", [AgentType(A=0.5), NON_NORMAL], ids=["scalar", "matrix"])
def test_weight_and_cost_of_no_ages_are_empty(t):
    for f in (weight, cost):
        out = f(t, np.array([], dtype=np.int64))
        assert out.shape == (0,)


def test_jordan_weight_is_cubic():
    # A = [[1,1],[0,1]], C_W = I: tr((A^l)^T A^l) = 2 + l^2, so w(tau) = 2 tau + (tau-1)tau(2tau-1)/6.
    taus = np.arange(40)
    expected = 2 * taus + (taus - 1) * taus * (2 * taus - 1) / 6
    np.testing.assert_allclose(weight(JORDAN_ONE, taus), expected, rtol=1e-12)


def test_weight_rejects_negative_age():
    with pytest.raises(ValueError, match=r"^tau must be >= 0, got min -3$"):
        weight(AgentType(A=0.5), np.array([1, -1, -3]))
    assert weight(AgentType(A=0.5), np.array([0]))[0] == 0.0


def test_scalar_weight_saturates_at_inf_silently():
    import warnings

    # a = 1.15^2: a^tau overflows float64 from tau ~ 2540 (log(1.79e308) / log(1.3225) = 2538.6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        w = weight(AgentType(A=1.15, C_W=2.0), np.array([10, 5000]))
    assert w[0] == pytest.approx(direct_w(1.15, 2.0, 10), rel=1e-12)
    assert w[1] == np.inf


def test_cost_overflows_to_inf_silently():
    import warnings

    # A = 1: w(tau) = C_W tau is finite at tau = 100 (1e308), c(100) = 100 w(100) is not
    t = AgentType(A=1.0, C_W=1e306)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        c = cost(t, np.array([0, 1, 100]))
    assert c.tolist() == [0.0, 1e306, np.inf]


def test_cost_is_nondecreasing():
    for t in list(paper_types()) + list(MATRIX_TYPES.values()):
        c = cost(t, np.arange(200))
        assert np.all(np.diff(c) >= 0)


# --------------------------------------------------------------------------- tail T(k)


@pytest.mark.parametrize("A", [0.5, 1.15, -0.8, 0.0, 1.0, -1.0])
@pytest.mark.parametrize("p", [0.0, 0.2, 0.6])
@pytest.mark.parametrize("k", [0, 1, 5, 17])
def test_scalar_tail_against_series(A, p, k):
    if p * A * A >= 1:
        pytest.skip("infinite")
    t = AgentType(A=A, C_W=5.0)
    expected = direct_tail(A, 5.0, p, k, terms_for(p, abs(A)))
    assert tail_cost(t, p, k) == pytest.approx(expected, rel=1e-10, abs=1e-12)


def test_scalar_tail_closed_forms_written_out():
    # The closed forms of docs/theory.md §3.2 (Appendix A with the p/(1-p)^2 correction).
    p, cw = 0.2, 5.0
    for k in (0, 3, 9):
        # A^2 = 1: sum_j p^j (k+j)^2 cw
        expected = cw * sum(p**j * (k + j) ** 2 for j in range(400))
        assert tail_cost(AgentType(A=1.0, C_W=cw), p, k) == pytest.approx(expected, rel=1e-12)
        # A^2 = a != 1: cw/(1-a) [sum p^j (k+j) - a^k sum (pa)^j (k+j)]
        a = 1.15**2
        s1 = k / (1 - p) + p / (1 - p) ** 2
        s2 = k / (1 - p * a) + p * a / (1 - p * a) ** 2
        expected = cw / (1 - a) * (s1 - a**k * s2)
        assert tail_cost(AgentType(A=1.15, C_W=cw), p, k) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("name", sorted(MATRIX_TYPES))
@pytest.mark.parametrize("p", [0.0, 0.2, 0.5])
@pytest.mark.parametrize("k", [0, 1, 4, 12])
def test_matrix_tail_against_series(name, p, k):
    t = MATRIX_TYPES[name]
    rho = max(abs(np.linalg.eigvals(t.A)))
    if p * rho**2 >= 1:
        pytest.skip("infinite")
    expected = direct_tail(t.A, t.C_W, p, k, terms_for(p, rho) + 60)
    assert tail_cost(t, p, k) == pytest.approx(expected, rel=1e-10, abs=1e-12)


@pytest.mark.parametrize("A", [0.9, 1.15, -0.8, 0.0, 1.0])
def test_no_erasure_tail_is_the_slot_cost_itself(A):
    # p = 0: T(k) = sum_j 0^j c(k + j) = c(k), to the last bit (no series is summed)
    t = AgentType(A=A, C_W=5.0)
    for k in (0, 1, 2, 7):
        assert tail_cost(t, 0.0, k) == float(cost(t, k))


def test_tail_diverges_error():
    expected = "type A=1.15: p * rho(A)^2 = 1.058 >= 1, so sum_j p^j c(k + j) diverges and the relaxed cost is infinite"
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):  # 0.8 * 1.15^2 = 1.058
        tail_cost(AgentType(A=1.15), 0.8, 3)
    with pytest.raises(ValueError, match="infinite"):
        tail_cost(ROTATION, 1 / 1.21, 0)  # p rho^2 == 1 exactly (rotation: eigenvalues +-1.1i)
    with pytest.raises(ValueError, match="infinite"):
        # 0.25 * 2^2 = 1 in binary floating point too: p^j c(k + j) ~ (k + j) / 3 does not decay
        tail_cost(AgentType(A=2.0), 0.25, 0)
    with pytest.raises(ValueError, match="infinite"):
        CostTable.build(AgentType(A=2.0), 0.3, 10)


# --------------------------------------------------------------------------- S, R, J


def test_cycle_cost_and_lagrangian_against_direct():
    for t, p in ((AgentType(A=1.15, C_W=5.0), 0.2), (NON_NORMAL, 0.3), (EIG_ONE, 0.4)):
        c = direct_c_table(t.A, t.C_W, 400)
        for kappa in (0, 1, 3, 8):
            S = c[:kappa].sum() + sum(p**j * c[kappa + j] for j in range(300))
            assert cycle_cost(t, p, kappa) == pytest.approx(S, rel=1e-10)
            a = 1 / (1 - p)
            for lam in (0.0, 7.5, 300.0):
                assert lagrangian_cost(t, p, kappa, lam) == pytest.approx((S + lam * a) / (kappa + a), rel=1e-10)


def test_attempt_rate_formula():
    kappa = np.arange(10)
    np.testing.assert_allclose(attempt_rate(kappa, 0.2), 1 / (1 + 0.8 * kappa))
    assert attempt_rate(0, 0.7) == 1.0
    # The paper's R_0 at p = 0.2, kappa = 1 was 0.479; the renewal value is 1/1.8.
    assert attempt_rate(1, 0.2) == pytest.approx(1 / 1.8)


# --------------------------------------------------------------------------- Monte Carlo


def simulate_threshold_chain(A, C_W, p, kappa, n_agents, burn_in, slots, seed, eta=1.0):
    """Simulate a = 1{tau > kappa} or (w.p. eta) 1{tau == kappa}, independently per agent.

    Returns per-agent time averages of cost and attempts over ``slots`` slots after ``burn_in``.
    """
    rng = np.random.default_rng(seed)
    c = direct_c_table(A, C_W, kappa + 400)
    tau = np.zeros(n_agents, dtype=np.int64)
    cost_sum = np.zeros(n_agents)
    att_sum = np.zeros(n_agents)
    for k in range(burn_in + slots):
        attempt = tau > kappa
        at_b = tau == kappa
        if eta >= 1.0:
            attempt |= at_b
        elif eta > 0.0:
            attempt |= at_b & (rng.random(n_agents) < eta)
        delivered = attempt & (rng.random(n_agents) >= p)
        if k >= burn_in:
            cost_sum += c[tau]
            att_sum += attempt
        tau = np.where(delivered, 0, tau + 1)
    return cost_sum / slots, att_sum / slots


def mean_se(x):
    return float(np.mean(x)), float(np.std(x, ddof=1) / np.sqrt(len(x)))


CHAIN_CASES = [
    ("A=1.15", AgentType(A=1.15, C_W=5.0), 0.2, 2),
    ("A=0.5", AgentType(A=0.5, C_W=5.0), 0.5, 6),
    ("A=1", AgentType(A=1.0, C_W=5.0), 0.2, 0),
    ("non-normal", NON_NORMAL, 0.3, 3),
    ("eig-one", EIG_ONE, 0.4, 4),
]


@pytest.mark.parametrize("label, t, p, kappa", CHAIN_CASES, ids=[c[0] for c in CHAIN_CASES])
def test_threshold_policy_monte_carlo(label, t, p, kappa):
    seed = 1000 + CHAIN_CASES.index((label, t, p, kappa))
    avg_cost, rate = simulate_threshold_chain(t.A, t.C_W, p, kappa, n_agents=2000, burn_in=100, slots=1500, seed=seed)
    m, se = mean_se(rate)
    assert abs(m - float(attempt_rate(kappa, p))) <= 4 * se + 1e-12, (m, se)
    length = kappa + 1 / (1 - p)
    m, se = mean_se(avg_cost)
    assert abs(m - cycle_cost(t, p, kappa) / length) <= 4 * se, (m, se)


@pytest.mark.parametrize("label, t, p, kappa", CHAIN_CASES, ids=[c[0] for c in CHAIN_CASES])
def test_cycle_cost_monte_carlo_iid_cycles(label, t, p, kappa):
    """Cycles drawn directly: kappa silent slots, then G ~ Geometric(1-p) attempts."""
    rng = np.random.default_rng(77 + kappa)
    n = 200_000
    G = rng.geometric(1 - p, size=n)
    c = direct_c_table(t.A, t.C_W, kappa + G.max() + 1)
    cum = np.concatenate(([0.0], np.cumsum(c[kappa:])))
    samples = c[:kappa].sum() + cum[G]
    m, se = mean_se(samples)
    assert abs(m - cycle_cost(t, p, kappa)) <= 4 * se
    m, se = mean_se(G)
    assert abs(m - 1 / (1 - p)) <= 4 * se
    m, se = mean_se(G + kappa)  # cycle length
    assert abs(m - 1 / ((1 - p) * attempt_rate(kappa, p))) <= 4 * se


def test_no_erasure_is_deterministic():
    t = AgentType(A=1.15, C_W=5.0)
    c = direct_c_table(t.A, t.C_W, 10)
    for kappa in range(5):
        assert cycle_cost(t, 0.0, kappa) == pytest.approx(c[: kappa + 1].sum(), rel=1e-13)
        assert attempt_rate(kappa, 0.0) == pytest.approx(1 / (kappa + 1))


# --------------------------------------------------------------------------- CostTable


@pytest.mark.parametrize(
    "t, p", [(AgentType(A=1.15, C_W=5.0), 0.2), (AgentType(A=1.0), 0.6), (NON_NORMAL, 0.3), (JORDAN_ONE, 0.5)]
)
def test_cost_table_consistency(t, p):
    size = 40
    table = CostTable.build(t, p, size)
    assert table.size == size
    direct_c = direct_c_table(t.A, t.C_W, size + 1)
    np.testing.assert_allclose(table.c, direct_c, rtol=1e-12)
    np.testing.assert_allclose(table.prefix, np.concatenate(([0.0], np.cumsum(direct_c[:-1]))), rtol=1e-12)
    rho = max(abs(np.linalg.eigvals(t.A)))
    terms = terms_for(p, rho) + 60
    S = np.array([direct_c[:k].sum() + direct_tail(t.A, t.C_W, p, k, terms) for k in range(size + 1)])
    np.testing.assert_allclose(table.S, S, rtol=1e-13)  # measured: 4e-16, rounding only
    a = 1 / (1 - p)
    for lam in (0.0, 1.0, 1e3):
        J = (S + lam * a) / (np.arange(size + 1) + a)
        np.testing.assert_allclose(table.lagrangian(lam), J, rtol=1e-13)
        # floor_beyond bounds J(kappa) for every kappa beyond the table
        floor = table.floor_beyond()
        beyond = [lagrangian_cost(t, p, k, lam) for k in range(size + 1, size + 60)]
        assert floor <= min(beyond) * (1 + 1e-12)
    # and it is the bound sum_{t<kappa} c(t) / (kappa + a) itself at kappa = size + 1, by direct sums
    assert table.floor_beyond() == pytest.approx(direct_c.sum() / (size + 1 + a), rel=1e-13)
    for arr in (table.c, table.prefix, table.S):
        assert not arr.flags.writeable
    assert table.agent_type is t and table.erasure_prob == p


def test_cost_table_overflow():
    with pytest.raises(OverflowError, match=r"^c\(tau\) overflows before tau = 400 for type A=10$"):
        CostTable.build(AgentType(A=10.0), 0.001, 400)  # 100^400 overflows float64


def test_default_max_age_is_last_finite_enough_age():
    types = paper_types()
    m = default_max_age(types)
    worst = lambda tau: max(float(direct_c_table(t.A, t.C_W, tau + 1)[tau]) for t in types)
    assert 1 <= m <= 1000
    assert worst(m) <= 1e100 < worst(m + 1)
    assert default_max_age([AgentType(A=0.5)]) == 1000  # c grows linearly: the limit applies


def test_weight_of_an_exploding_matrix_type_saturates_at_inf_silently():
    import warnings

    # |lambda| = 1.1: tr(A^l C_W A^l^T) ~ 1.21^l overflows float64 near l = 3700
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        w = weight(ROTATION, np.array([10, 5000]))
    assert w[0] == pytest.approx(direct_w(ROTATION.A, ROTATION.C_W, 10), rel=1e-12)
    assert w[1] == np.inf


def test_default_max_age_keeps_a_cost_equal_to_the_ceiling():
    # A = 0: w(tau) = C_W for tau >= 1, so c(1) = 1e100 exactly and c(2) = 2e100
    t = AgentType(A=0.0, B=1.0, C_W=1e100, Q=1.0, R=1.0)
    assert default_max_age([t]) == 1


def test_default_max_age_at_the_limit():
    t = paper_types()[2]
    c, tau = 0.0, 0
    while c <= 1e100:  # the first tau whose cost passes the ceiling, by the direct sum
        tau += 1
        c = float(direct_c_table(t.A, t.C_W, tau + 1)[tau])
    assert default_max_age([t], limit=tau) == tau - 1
    assert default_max_age([t], limit=tau - 1) == tau - 1
    assert default_max_age([t], limit=tau + 5) == tau - 1
