"""Exploitability of the MFE policy: sign, decay in N, brute force, identities, Monte Carlo."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.optimize

from matbp_envs.model import AgentType, Network, make_network, paper_types
from matbp_envs.theory.mfe import AssumptionWarning, dare_gains, mean_field_equilibrium
from matbp_envs.theory.nash import (
    DeliveryMoments,
    best_response,
    centralised_exploitability,
    delivery_moments_from_ages,
    exploitability,
    full_information_moments,
    policy_cost,
    relaxed_delivery_moments,
)
from matbp_envs.theory.relaxed import relaxed_solution

pytestmark = pytest.mark.usefixtures("quiet_assumption")


@pytest.fixture(scope="module")
def paper_tables():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        net = make_network(900, capacity_ratio=0.45, erasure_prob=0.2)
        eq = mean_field_equilibrium(paper_types(), 500)
        return {
            info: exploitability(net, (9, 30, 90, 300, 900), 500, information=info, equilibrium=eq)
            for info in ("full", "decoder")
        }


@pytest.mark.parametrize("info", ["full", "decoder"])
def test_nonnegative_and_decreasing_on_paper_preset(paper_tables, info):
    ex = paper_tables[info]
    assert ex.epsilon.shape == (5, 3) and np.all(np.isfinite(ex.epsilon))
    assert np.all(ex.epsilon >= -1e-10 * ex.cost_mfe)
    assert np.all(np.diff(ex.epsilon, axis=0) < 0)
    assert np.all(ex.cost_br <= ex.cost_mfe + 1e-9)
    # full information: eps ~ N^-2 (paper's bound: N^-1/2)
    assert np.all((ex.slopes > -2.2) & (ex.slopes < -1.8))
    assert "slope" in ex.table()


def test_terminal_none_is_nonnegative_but_keeps_a_horizon_effect():
    types = paper_types()
    ex = exploitability(types, (9, 90, 900), 100, terminal="none")
    val = exploitability(types, (9, 90, 900), 100)
    assert np.all(ex.epsilon >= -1e-10 * ex.cost_mfe)
    # an end-of-window effect that does not vanish with N
    assert np.all(ex.epsilon[-1] > 100 * val.epsilon[-1])
    assert np.all(ex.epsilon[-1] > 0.5 * ex.epsilon[1])


# ------------------------------------------------------------------------------ brute force


def _scalar_dare(a, b, q, r):
    c1 = r - a * a * r - q * b * b
    return (-c1 + math.sqrt(c1 * c1 + 4 * b * b * q * r)) / (2 * b * b)


@pytest.mark.parametrize("terminal", ["value", "none"])
def test_brute_force_two_agents_one_scalar_type(terminal):
    """N = 2, one scalar type, full information: optimise agent 1's time-varying linear feedback
    and offsets by BFGS against an independent exact mean/variance recursion; compare with the
    module's best response (eps = J(MFE) - J(BR))."""
    A, B, CW, Q, R, x0, v0, T = 1.15, 0.5, 1.0, 2.0, 1.0, 3.0, 0.5, 10
    t = AgentType(A=A, B=B, C_W=CW, Q=Q, R=R, x0_mean=x0, x0_cov=v0)
    # the MFE, independently: one type, rho = 1/A, mu_k = x0 rho^k, g_k = -Q mu_k / (1 - a rho)
    K = _scalar_dare(A, B, Q, R)
    a = A * R / (R + B * B * K)
    K2 = B / (R + B * B * K)
    K1 = K2 * K * A
    rho = 1 / A
    mu = x0 * rho ** np.arange(T + 2)
    g = -Q * mu / (1 - a * rho)
    # agent 1's problem: weight Q' = Q/4, reference the other's mean mu
    Qp = Q / 4
    Kp = _scalar_dare(A, B, Qp, R)
    ap = A * R / (R + B * B * Kp)
    gpT = -Qp * mu[T] / (1 - ap * rho)

    def cost(params):
        L, v = params[:T], params[T:]
        m, s, J = x0, v0, 0.0
        for k in range(T):
            J += Qp * ((m - mu[k]) ** 2 + s) + R * ((L[k] * m + v[k]) ** 2 + L[k] ** 2 * s)
            c = A - B * L[k]
            m, s = c * m - B * v[k], c * c * s + CW
        if terminal == "value":
            J += Kp * (s + m * m) + 2 * gpT * m
        return J

    mfe = np.concatenate([np.full(T, K1), K2 * g[1 : T + 1]])
    res = scipy.optimize.minimize(cost, mfe, method="BFGS", options={"gtol": 1e-10, "maxiter": 5000})
    eps_bf = (cost(mfe) - res.fun) / T
    assert eps_bf > 1e-4  # a real gain to find
    ex = exploitability([t], (2,), T, terminal=terminal)
    assert ex.epsilon[0, 0] == pytest.approx(eps_bf, rel=1e-6)
    if terminal == "value":  # the BR is stationary: K'_1
        Kp1 = B * Kp * A / (R + B * B * Kp)
        np.testing.assert_allclose(res.x[:T], Kp1, rtol=1e-5)


# ------------------------------------------------------------------------------ identities


def test_performance_difference_identity():
    """T eps = sum_k E||U^MFE_k - U^BR(Z_k)||^2_H, H = R + B^T K' B, under the MFE's law."""
    types = paper_types()
    N, T, j = 9, 120, 2
    eq = mean_field_equilibrium(types, T)
    net = Network(types=types, counts=(3, 3, 3), capacity=4, erasure_prob=0.2)
    sol = relaxed_solution(net)
    t = types[j]
    mom = relaxed_delivery_moments(t, 0.2, int(sol.thresholds[j]), float(sol.boundary_prob[j]), T)
    ex = exploitability(net, (N,), T, information="decoder", equilibrium=eq)
    others = np.array([3.0, 3.0, 3.0])
    others[j] -= 1
    Qp = (1 - 1 / N) ** 2 * t.Q
    r = np.einsum("p,kpi->ki", others, eq.xbar) / (N - 1)
    gp = dare_gains(t.A, t.B, Qp, t.R)
    # g'_T = -sum_i (A'_cl^T)^i Q' r_{T+i}, r beyond T from the stacked form
    x, gT = eq.xbar[T].reshape(-1), np.zeros(1)
    Cw = others[None, :] / (N - 1)
    for i in range(3000):
        gT = gT - np.linalg.matrix_power(gp.A_cl.T, i) @ Qp @ (Cw @ x)
        x = eq.F @ x
    L, v = best_response(t.A, t.B, Qp, t.R, r, (gp.K, gT))
    np.testing.assert_allclose(L, np.broadcast_to(gp.K_1, L.shape), atol=1e-9)
    K1, off = eq.gains[j].K_1, eq.offsets[:T, j]
    H = t.R + t.B.T @ gp.K @ t.B
    m, S, total = t.x0_mean.copy(), mom.D[0].copy(), 0.0
    for k in range(T):
        dL, dv = K1 - L[k], off[k] - v[k]
        du = dL @ m + dv
        total += du @ H @ du + np.trace(dL.T @ H @ dL @ S)
        m = eq.gains[j].A_cl @ m - t.B @ off[k]
        S = eq.gains[j].A_cl @ S @ eq.gains[j].A_cl.T + mom.D[k + 1]
    assert ex.epsilon[0, j] == pytest.approx(total / T, rel=1e-7)


def test_full_information_moments_are_the_p0_always_attempt_chain():
    t = paper_types()[2]
    a = full_information_moments(t, 30)
    b = relaxed_delivery_moments(t, 0.0, 0, 1.0, 30)
    np.testing.assert_allclose(a.D, b.D, atol=1e-12)
    np.testing.assert_allclose(a.E, b.E, atol=1e-12)


def test_relaxed_moments_on_a_long_horizon_reach_the_stationary_renewal_values():
    """A = 1.15: A^k overflows past k ~ 2540, but a never-delivered agent is then long gone.

    Stationary, the age is a renewal chain: pi(t) ~ prod_{s<t} (1 - succ(s)), and the innovation
    covariance is D = sum_t pi(t) succ(t) P(t+1), E = sum_t pi(t) (1 - succ(t)) P(t+1), with the
    scalar P(a) = C_W sum_{l<a} A^(2l). Terms decay like (p A^2)^t = 0.26^t: 400 ages suffice.
    """
    t = paper_types()[2]
    p, kappa, eta, T = 0.2, 3, 0.4, 4000
    mom = relaxed_delivery_moments(t, p, kappa, eta, T)
    assert np.all(np.isfinite(mom.D)) and np.all(np.isfinite(mom.E))
    a, cw = float(t.A[0, 0]), float(t.C_W[0, 0])
    ages = np.arange(400)
    succ = np.where(ages > kappa, 1 - p, np.where(ages == kappa, eta * (1 - p), 0.0))
    pi = np.concatenate(([1.0], np.cumprod(1 - succ)[:-1]))
    pi /= pi.sum()
    P_next = cw * np.array([sum(a ** (2 * l) for l in range(k + 1)) for k in ages])
    # the chain forgets its start geometrically: by slot 4000 only rounding is left
    assert mom.D[T, 0, 0] == pytest.approx((pi * succ * P_next).sum(), rel=1e-10)
    assert mom.E[T, 0, 0] == pytest.approx((pi * (1 - succ) * P_next).sum(), rel=1e-10)


def _simulate_relaxed_ages(net, T, R, seed):
    """Post-delivery ages tau_{k+1} (R, N, T+1) under the relaxed policy, own implementation."""
    sol = relaxed_solution(net)
    kap = sol.thresholds[net.type_index]
    eta = sol.boundary_prob[net.type_index]
    rng = np.random.default_rng(seed)
    tau = np.zeros((R, net.n_agents), dtype=np.int64)
    out = np.empty((R, net.n_agents, T + 1), dtype=np.int64)
    delivered = np.empty_like(out, dtype=bool)
    for k in range(T + 1):
        attempt = (tau > kap) | ((tau == kap) & (rng.random(tau.shape) < eta))
        ok = attempt & (rng.random(tau.shape) >= net.erasure_prob)
        tau = np.where(ok, 0, tau + 1)
        out[..., k] = tau
        delivered[..., k] = ok
    return out, delivered


def test_relaxed_chain_matches_simulated_ages():
    net = make_network(30, capacity_ratio=0.3, erasure_prob=0.2)
    T = 40
    ages, _ = _simulate_relaxed_ages(net, T, 3000, 5)
    sol = relaxed_solution(net)
    groups = []
    for j, t in enumerate(net.types):
        exact = relaxed_delivery_moments(t, 0.2, int(sol.thresholds[j]), float(sol.boundary_prob[j]), T)
        own = ages[:, net.type_index == j]
        # batch means over 30 independent groups of 100 replications: tolerance 4 standard errors
        batches = [delivery_moments_from_ages(t, b) for b in np.array_split(own, 30)]
        groups.append(batches)
        for name in ("D", "E"):
            per_batch = np.array([getattr(b, name)[10:].mean() for b in batches])
            se = per_batch.std(ddof=1) / np.sqrt(per_batch.size)
            assert abs(per_batch.mean() - getattr(exact, name)[10:].mean()) <= 4 * se + 1e-12, name
            head = np.array([getattr(b, name)[:3] for b in batches])
            se_head = head.std(axis=0, ddof=1) / np.sqrt(head.shape[0])
            assert np.all(np.abs(head.mean(axis=0) - getattr(exact, name)[:3]) <= 4 * se_head + 1e-12), name
    # moments= plugs simulated ages into the measurement
    moms = lambda n: [delivery_moments_from_ages(t, ages[:, n.type_index == j]) for j, t in enumerate(n.types)]
    eq = mean_field_equilibrium(net, T)
    a = exploitability(net, (30,), T, information="decoder", moments=moms, equilibrium=eq)
    b = exploitability(net, (30,), T, information="decoder", equilibrium=eq)
    # eps is affine in the moments (fixed policies, certainty equivalence), so the pooled eps is
    # the mean of the 30 groups' eps: its standard error sets the tolerance (measured: the gap is
    # 0.2 to 0.9 standard errors, 1e-5 to 2.5e-4 relative)
    per_group = np.array(
        [
            exploitability(
                net,
                (30,),
                T,
                information="decoder",
                equilibrium=eq,
                moments=lambda n, g=g: [groups[j][g] for j in range(3)],
            ).epsilon[0]
            for g in range(30)
        ]
    )
    np.testing.assert_allclose(per_group.mean(axis=0), a.epsilon[0], rtol=1e-10)
    se = per_group.std(axis=0, ddof=1) / np.sqrt(per_group.shape[0])
    assert np.all(np.abs(a.epsilon[0] - b.epsilon[0]) <= 4 * se), (a.epsilon, b.epsilon, se)


# ------------------------------------------------------------------------------ Monte Carlo


@pytest.mark.parametrize("info", ["full", "decoder"])
def test_mfe_cost_matches_monte_carlo_of_the_n_agent_game(info):
    """cost_mfe is agent i's true consensus cost ||X_i - mu^N||_Q^2 + ||U_i||_R^2 per slot."""
    net = Network(types=paper_types(), counts=(2, 2, 2), capacity=2, erasure_prob=0.2)
    T, R = 30, 4000
    eq = mean_field_equilibrium(paper_types(), T)
    ex = exploitability(net, (6,), T, information=info, equilibrium=eq)
    ti = net.type_index
    par = lambda f: np.array([getattr(t, f)[0, 0] for t in net.types])[ti]
    A, B, CW, Q, Rw = par("A"), par("B"), par("C_W"), par("Q"), par("R")
    x0 = np.array([t.x0_mean[0] for t in net.types])[ti]
    K1 = np.array([g.K_1[0, 0] for g in eq.gains])[ti]
    off = eq.offsets[:, ti, 0]
    rng = np.random.default_rng(11)
    if info == "decoder":
        _, delivered = _simulate_relaxed_ages(net, T, R, 12)
    else:
        delivered = np.ones((R, 6, T + 1), dtype=bool)
    X = x0 + rng.normal(size=(R, 6))
    Z = np.broadcast_to(x0, (R, 6)).copy()
    U = np.zeros((R, 6))
    J = np.zeros((R, 6))
    for k in range(T):
        Z = np.where(delivered[..., k], X, A * Z + B * U if k else Z)
        U = -K1 * Z - off[k]
        J += Q * (X - X.mean(axis=1, keepdims=True)) ** 2 + Rw * U**2
        X = A * X + B * U + np.sqrt(CW) * rng.normal(size=(R, 6))
    J /= T
    for j in range(3):
        per_run = J[:, ti == j].mean(axis=1)
        se = per_run.std() / np.sqrt(R)
        assert abs(per_run.mean() - ex.cost_mfe[0, j]) < 4 * se, (j, per_run.mean(), ex.cost_mfe[0, j], se)


def test_bad_arguments():
    with pytest.raises(ValueError, match="information"):
        exploitability(paper_types(), (9,), 10, information="partial")
    with pytest.raises(ValueError, match="terminal"):
        exploitability(paper_types(), (9,), 10, terminal="zero")
    with pytest.raises(ValueError, match=">= 2"):
        exploitability(paper_types(), (1,), 10)
    with pytest.raises(ValueError, match=r"^information must be one of \['full', 'decoder'\], got 'partial'$"):
        exploitability(paper_types(), (9,), 10, information="partial")
    with pytest.raises(ValueError, match=r"^terminal must be one of \['value', 'none'\], got None$"):
        exploitability(paper_types(), (9,), 10, terminal=None)


@pytest.mark.parametrize(
    "n_agents_list, error, message",
    [
        ([9.7], TypeError, "n_agents_list must be an integer, got 9.7"),
        (["9"], TypeError, "n_agents_list must be an integer, got '9'"),
        ("9", TypeError, "n_agents_list must be a sequence of integers"),
        ([True, 9], TypeError, "n_agents_list must be an integer, got True"),
        (9, TypeError, "n_agents_list must be a sequence of integers"),
        ([9, 1], ValueError, "n_agents_list must be >= 2, got 1"),
        ([], ValueError, "n_agents_list must hold integers >= 2, got []"),
    ],
)
@pytest.mark.parametrize("function", [exploitability, centralised_exploitability])
def test_population_sizes_are_integers_of_at_least_two(function, n_agents_list, error, message):
    # 9.7 and '9' are refused, not read as 9
    with pytest.raises(error) as info:
        function(paper_types(), n_agents_list)
    assert str(info.value).startswith(message)
    eq = mean_field_equilibrium(paper_types(), 10, tail="truncate")
    with pytest.raises(ValueError, match="stationary"):
        exploitability(paper_types(), (9,), 10, equilibrium=eq)


def _lyap_cost(Acl, W, Q):
    """Stationary E[s^T Q s] for s' = Acl s + w, via vec: (I - Acl (x) Acl) vec S = vec W."""
    n = Acl.shape[0]
    S = np.linalg.solve(np.eye(n * n) - np.kron(Acl, Acl), W.reshape(-1)).reshape(n, n)
    return float(np.trace(Q @ S))


def test_centralised_exploitability_matches_brute_force_on_two_agents():
    from scipy.optimize import minimize

    from matbp_envs.theory.nash import centralised_exploitability

    a, b, cw, q, r = 1.15, 0.1269, 5.0, 2.0, 2.0
    t = AgentType(A=a, B=b, C_W=cw, Q=q, R=r, share=1.0)
    res = centralised_exploitability([t], (2,))
    # N = 2: agent 1 sees agent 2's deviation y (y' = (a - b k1) y + w); its cost is
    # ||x/2 - y/2||^2_q + r u^2. Scalar DARE for k1, then minimise over linear feedback u = -l.s.
    K = np.roots([b * b, r * (1 - a * a) - q * b * b, -q * r]).real.max()
    k1 = b * K * a / (r + b * b * K)
    A = np.array([[a, 0.0], [0.0, a - b * k1]])
    B = np.array([[b], [0.0]])
    M = np.array([[0.5, -0.5]])
    W = np.diag([cw, cw])

    def cost(l):
        L = np.atleast_2d(l)
        Acl = A - B @ L
        if np.max(np.abs(np.linalg.eigvals(Acl))) >= 1:
            return 1e12
        return _lyap_cost(Acl, W, q * M.T @ M + r * L.T @ L)

    j_mfe = cost(np.array([k1, 0.0]))
    best = minimize(cost, x0=[k1, 0.0], method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12})
    assert res.cost_mfe[0, 0] == pytest.approx(j_mfe, rel=1e-9)
    assert res.epsilon[0, 0] == pytest.approx(j_mfe - best.fun, rel=1e-5)
    assert res.epsilon[0, 0] > 0


def test_centralised_exploitability_decays_like_one_over_n():
    from matbp_envs.theory.nash import centralised_exploitability

    res = centralised_exploitability("paper", (30, 90, 300, 900), capacity_ratio=0.45, erasure_prob=0.2)
    assert np.all(np.diff(res.epsilon, axis=0) < 0)
    assert np.all((res.slopes < -0.85) & (res.slopes > -1.2))


def _scalar_k1(a, b, q, r):
    """MFE feedback of a scalar type from the scalar DARE b^2 K^2 + (r(1-a^2) - q b^2) K - q r = 0."""
    K = np.roots([b * b, r * (1 - a * a) - q * b * b, -q * r]).real.max()
    return b * K * a / (r + b * b * K)


def _centralised_two_agent_brute_force(me, other):
    """(J_MFE, eps) for agent ``me`` facing one agent ``other`` (N = 2), by direct minimisation."""
    from scipy.optimize import minimize

    a, b, q, r, cw = (float(np.squeeze(x)) for x in (me.A, me.B, me.Q, me.R, me.C_W))
    ao, bo, qo, ro, cwo = (float(np.squeeze(x)) for x in (other.A, other.B, other.Q, other.R, other.C_W))
    k_me, k_other = _scalar_k1(a, b, q, r), _scalar_k1(ao, bo, qo, ro)
    A = np.array([[a, 0.0], [0.0, ao - bo * k_other]])
    B = np.array([[b], [0.0]])
    M = np.array([[0.5, -0.5]])
    W = np.diag([cw, cwo])

    def cost(l):
        L = np.atleast_2d(l)
        Acl = A - B @ L
        if np.max(np.abs(np.linalg.eigvals(Acl))) >= 1:
            return 1e12
        return _lyap_cost(Acl, W, q * M.T @ M + r * L.T @ L)

    j_mfe = cost(np.array([k_me, 0.0]))
    best = minimize(cost, x0=[k_me, 0.0], method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12})
    return j_mfe, j_mfe - best.fun


def test_centralised_exploitability_two_types_one_agent_each_and_an_empty_type():
    from matbp_envs.theory.nash import centralised_exploitability

    # shares (0.1, 0.45, 0.45) at N = 2: largest remainder gives counts (0, 1, 1)
    empty = AgentType(A=0.9, B=0.5, C_W=1.0, Q=1.0, R=1.0, share=0.1, name="e")
    t1 = AgentType(A=1.15, B=0.1269, C_W=5.0, Q=2.0, R=2.0, share=0.45, name="t1")
    t2 = AgentType(A=0.8, B=0.4, C_W=1.5, Q=1.0, R=0.5, share=0.45, name="t2")
    res = centralised_exploitability([empty, t1, t2], (2,))
    assert res.counts.tolist() == [[0, 1, 1]]
    assert np.isnan(res.epsilon[0, 0]) and np.isnan(res.cost_mfe[0, 0])
    for i, (me, other) in enumerate(((t1, t2), (t2, t1)), start=1):
        j_mfe, eps = _centralised_two_agent_brute_force(me, other)
        assert res.cost_mfe[0, i] == pytest.approx(j_mfe, rel=1e-9)
        # Nelder-Mead stops at xatol 1e-10: eps agrees to its last digits only
        assert res.epsilon[0, i] == pytest.approx(eps, rel=1e-5)
        assert res.cost_br[0, i] == pytest.approx(j_mfe - eps, rel=1e-7)


def test_centralised_exploitability_names_an_unstabilisable_type():
    from matbp_envs.theory.nash import centralised_exploitability

    bad = AgentType(A=2.0, B=0.0, C_W=1.0, Q=1.0, R=1.0, share=1.0, name="stuck")
    with pytest.raises(ValueError, match="type stuck: "):
        centralised_exploitability([bad], (2,))


def test_exploitability_table_layout():
    from matbp_envs.theory.nash import Exploitability

    res = Exploitability(
        n_agents=(9, 30),
        type_labels=("a", "bb"),
        counts=np.array([[4, 5], [15, 15]]),
        epsilon=np.array([[1e-3, 2.5e-3], [1e-4, 2e-4]]),
        cost_mfe=np.array([[2.0, 4.0], [2.0, 4.0]]),
        cost_br=np.zeros((2, 2)),
        slopes=np.array([-1.9123, -2.25]),
        slope_max=-2.0,
        information="full",
        terminal="value",
        horizon=50,
    )
    expected = [
        "exploitability of the MFE policy (full information, terminal=value, T=50), per slot",
        "     N           eps a      eps/J          eps bb      eps/J",
        "     9      1.0000e-03   5.00e-04      2.5000e-03   6.25e-04",
        "    30      1.0000e-04   5.00e-05      2.0000e-04   5.00e-05",
        # slopes sit under the eps columns
        "slope          -1.912" + " " * 21 + "-2.250" + " " * 14 + "(max over types: -2.000; the paper's bound: -0.5)",
    ]
    assert res.table().split("\n") == expected


def test_centralised_exploitability_reports_what_it_computed():
    from matbp_envs.theory.nash import centralised_exploitability

    ns = (30, 90, 300)
    res = centralised_exploitability("paper", ns, capacity_ratio=0.45, erasure_prob=0.2)
    assert (res.information, res.terminal, res.horizon) == ("centralised (fluctuation)", "stationary", 0)
    assert res.counts.sum(axis=1).tolist() == list(ns)
    np.testing.assert_allclose(res.cost_br, res.cost_mfe - res.epsilon, rtol=1e-12)
    worst = np.polyfit(np.log(ns), np.log(res.epsilon.max(axis=1)), 1)[0]
    assert res.slope_max == pytest.approx(worst, rel=1e-12)


def test_delivery_moments_from_ages_input():
    t = paper_types()[0]
    one = np.array([1, 0, 1, 2, 0, 1])
    a = delivery_moments_from_ages(t, one)  # one trajectory, no run axis
    b = delivery_moments_from_ages(t, one[None])
    np.testing.assert_array_equal(a.D, b.D)
    np.testing.assert_array_equal(a.E, b.E)
    msg = r"ages must be a non-negative integer array \(\.\.\., T\+1\)"
    for bad in (np.array(3), one.astype(float), -one):
        with pytest.raises(ValueError, match=msg):
            delivery_moments_from_ages(t, bad)


def test_relaxed_delivery_moments_rejects_a_channel_that_never_delivers():
    t = paper_types()[0]  # rho(A) < 1, so only the range of p can reject p = 1
    assert t.spectral_radius < 1
    for p in (1.0, -0.1):
        with pytest.raises(ValueError, match=r"p must be in \[0, 1\)"):
            relaxed_delivery_moments(t, p, 2, 0.5, 10)


def test_relaxed_delivery_moments_rejects_a_diverging_error_covariance():
    def scalar(a):
        return AgentType(A=a, B=0.5, C_W=1.0, Q=1.0, R=1.0, name=f"a{a}")

    # p rho^2 = 1 exactly, and p rho^2 > 1 where 2 p rho < 1 (rho = 3)
    for a, p in ((2.0, 0.25), (3.0, 0.12)):
        with pytest.raises(ValueError, match=rf"type a{a}: p \* rho\(A\)\^2 >= 1"):
            relaxed_delivery_moments(scalar(a), p, 2, 0.5, 10)
    relaxed_delivery_moments(scalar(1.15), 0.7, 2, 0.5, 10)  # p rho^2 = 0.93 < 1 < p rho^3


def _uncapped_relaxed_moments(t, p, kappa, eta, horizon):
    """The age chain of the randomised threshold with every age kept (tau_k <= k, no cap)."""
    a, cw, v0 = float(t.A[0, 0]), float(t.C_W[0, 0]), float(t.x0_cov[0, 0])
    P = np.concatenate(([0.0], np.cumsum(cw * a ** (2 * np.arange(horizon + 2)))))  # P(age)
    ever = np.zeros(horizon + 2)  # P(age = t and some delivery before)
    never, c0 = 1.0, v0
    D, E = np.empty(horizon + 1), np.empty(horizon + 1)
    for k in range(horizon + 1):
        ages = np.arange(horizon + 2)
        s = (1 - p) * np.where(ages > kappa, 1.0, np.where(ages == kappa, eta, 0.0))
        s_never = s[k]
        D[k] = np.sum(ever * s * P[1 : horizon + 3]) + never * s_never * c0
        E[k] = np.sum(ever * (1 - s) * P[1 : horizon + 3]) + never * (1 - s_never) * c0
        new = np.zeros_like(ever)
        new[0] = np.sum(ever * s) + never * s_never
        new[1:] = (ever * (1 - s))[:-1]
        ever, never, c0 = new, never * (1 - s_never), a * a * c0 + cw
    return D, E


def test_relaxed_delivery_moments_age_cap_is_invisible():
    # p rho^2 = 0.93 close to 1: a cap placed from p alone (or a shorter one) would show
    t = AgentType(A=1.3, B=0.5, C_W=1.0, Q=1.0, R=1.0, x0_cov=2.0)
    p, kappa, eta, T = 0.55, 3, 0.4, 400
    mom = relaxed_delivery_moments(t, p, kappa, eta, T)
    D, E = _uncapped_relaxed_moments(t, p, kappa, eta, T)
    np.testing.assert_allclose(mom.D[:, 0, 0], D, rtol=1e-11)
    np.testing.assert_allclose(mom.E[:, 0, 0], E, rtol=1e-11)


def test_policy_cost_one_slot_by_hand():
    A, B, Qp, R = np.array([[1.2]]), np.array([[0.5]]), np.array([[2.0]]), np.array([[3.0]])
    L, v, r, m0 = np.array([[0.7]]), np.array([[0.4]]), np.array([[1.0], [-2.0]]), np.array([1.5])
    mom = DeliveryMoments(D=np.array([[[0.8]], [[0.3]]]), E=np.array([[[0.25]], [[0.0]]]))
    PT, pT = np.array([[1.7]]), np.array([-0.6])
    run, term = policy_cost(A, B, Qp, R, L, v, r, m0, mom, (PT, pT))
    u = 0.7 * 1.5 + 0.4  # E U_0
    run0 = 2.0 * ((1.5 - 1.0) ** 2 + 0.8 + 0.25) + 3.0 * (u**2 + 0.7**2 * 0.8)
    m1 = (1.2 - 0.5 * 0.7) * 1.5 - 0.5 * 0.4  # E Z_1
    s1 = (1.2 - 0.5 * 0.7) ** 2 * 0.8 + 0.3  # Var Z_1
    assert run.tolist() == [pytest.approx(run0, rel=1e-14)]
    assert term == pytest.approx(1.7 * (s1 + m1**2) + 2 * (-0.6) * m1, rel=1e-14)
    assert policy_cost(A, B, Qp, R, L, v, r, m0, mom)[1] == 0.0  # no terminal value


def test_exploitability_default_window():
    assert exploitability(paper_types(), (9,)).horizon == 500


def _vector_game():
    A1 = np.array([[1.05, 0.2], [0.0, 0.9]])
    A2 = np.array([[0.6, -0.3], [0.4, 0.8]])
    Q = np.array([[2.0, 0.3], [0.3, 1.0]])
    return (
        AgentType(
            A=A1,
            B=[[0.0], [0.5]],
            C_W=np.eye(2),
            Q=Q,
            R=1.0,
            x0_mean=[3.0, -1.0],
            x0_cov=np.eye(2),
            share=0.5,
            name="v1",
        ),
        AgentType(
            A=A2,
            B=[[0.3], [0.1]],
            C_W=0.5 * np.eye(2),
            Q=Q,
            R=2.0,
            x0_mean=[-2.0, 2.0],
            x0_cov=np.diag([1.0, 3.0]),
            share=0.5,
            name="v2",
        ),
    )


def test_performance_difference_identity_vector_types():
    """As above with n = 2 (the continuation's linear term is a matrix equation) and Z = X."""
    types = _vector_game()
    N, T = 4, 8  # short: the continuation after T still carries weight (rho(F) = 0.75)
    eq = mean_field_equilibrium(types, T)
    ex = exploitability(types, (N,), T, equilibrium=eq)
    for j, t in enumerate(types):
        others = np.array([2.0, 2.0])
        others[j] -= 1
        Qp = (1 - 1 / N) ** 2 * t.Q
        r = np.einsum("p,kpi->ki", others, eq.xbar) / (N - 1)
        gp = dare_gains(t.A, t.B, Qp, t.R)
        x, gT = eq.xbar[T].reshape(-1), np.zeros(2)
        Cw = np.kron(others[None, :] / (N - 1), np.eye(2))
        for i in range(2000):  # rho(A'_cl) rho(F) < 0.9: the series is exhausted long before
            gT = gT - np.linalg.matrix_power(gp.A_cl.T, i) @ Qp @ (Cw @ x)
            x = eq.F @ x
        L, v = best_response(t.A, t.B, Qp, t.R, r, (gp.K, gT))
        K1, off, Acl = eq.gains[j].K_1, eq.offsets[:T, j], eq.gains[j].A_cl
        H = t.R + t.B.T @ gp.K @ t.B
        m, S, total = t.x0_mean.copy(), t.x0_cov.copy(), 0.0
        for k in range(T):
            dL, dv = K1 - L[k], off[k] - v[k]
            du = dL @ m + dv
            total += du @ H @ du + np.trace(dL.T @ H @ dL @ S)
            m = Acl @ m - t.B @ off[k]
            S = Acl @ S @ Acl.T + t.C_W
        assert ex.epsilon[0, j] == pytest.approx(total / T, rel=1e-7)


def _empty_and_vector_game():
    v1, v2 = _vector_game()
    empty = v1.replace(A=[[0.5, 0.0], [0.0, 0.5]], name="e", share=0.02)
    return (empty, v1.replace(share=0.49), v2.replace(share=0.49))


# N = 3: counts (2, 1), a type with one agent; N = 4 with shares (0.02, 0.49, 0.49): (0, 2, 2)
@pytest.mark.parametrize(
    "game,N,counts", [(_vector_game, 3, (2, 1)), (_vector_game, 4, (2, 2)), (_empty_and_vector_game, 4, (0, 2, 2))]
)
def test_mfe_cost_is_the_exact_n_agent_cost_vector_types(game, N, counts):
    """Everybody on the MFE policy, Z = X: propagate the joint mean and covariance of N agents."""
    types = game()
    T = 40
    eq = mean_field_equilibrium(types, T)
    ex = exploitability(types, (N,), T, equilibrium=eq)
    assert ex.counts.tolist() == [list(counts)] and ex.counts.dtype.kind == "i"
    kinds = [j for j, c in enumerate(counts) for _ in range(c)]
    first = [kinds.index(j) for j in range(len(types)) if counts[j]]  # one agent of each type
    blk = lambda f: scipy.linalg.block_diag(*[f(j) for j in kinds])  # noqa: E731
    Acl = blk(lambda j: eq.gains[j].A_cl)
    W = blk(lambda j: types[j].C_W)
    K1 = blk(lambda j: eq.gains[j].K_1)
    m = np.concatenate([types[j].x0_mean for j in kinds])
    S = blk(lambda j: types[j].x0_cov)
    J = np.zeros(len(types))
    for k in range(T):
        off = np.concatenate([eq.offsets[k, j] for j in kinds])
        for i in first:
            t = types[kinds[i]]
            # X_i - mu^N = D X, D = e_i (x) I - (1/N) 1^T (x) I
            D = np.kron(np.eye(N)[i] - 1.0 / N, np.eye(2))
            Ki = np.kron(np.eye(N)[i], np.eye(1)) @ K1  # U_i = -K1_i X_i - off_i
            u = Ki @ m + off[i : i + 1]
            J[kinds[i]] += (
                (D @ m) @ t.Q @ (D @ m) + np.trace(D.T @ t.Q @ D @ S) + u @ t.R @ u + np.trace(Ki.T @ t.R @ Ki @ S)
            )
        B = blk(lambda j: types[j].B)
        m = Acl @ m - B @ off
        S = Acl @ S @ Acl.T + W
    full = [j for j in range(len(types)) if counts[j]]
    np.testing.assert_allclose(ex.cost_mfe[0, full], J[full] / T, rtol=1e-9)
    assert np.isnan(ex.cost_mfe[0]).sum() == len(types) - len(full)


def test_exploitability_messages():
    with pytest.raises(ValueError, match=r"^moments= applies to information='decoder'$"):
        exploitability(paper_types(), (9,), 10, moments=lambda net: [])
    eq = mean_field_equilibrium(paper_types(), 10, tail="truncate")
    with pytest.raises(
        ValueError,
        match=r"^exploitability needs an equilibrium with tail='stationary' "
        r"\(the others' means beyond the window follow the stacked form\)$",
    ):
        exploitability(paper_types(), (9,), 10, equilibrium=eq)
    with pytest.raises(ValueError, match=r"^the equilibrium covers 10 slots, 20 needed$"):
        exploitability(paper_types(), (9,), 20, equilibrium=mean_field_equilibrium(paper_types(), 10))


def test_exploitability_inputs_agree():
    types = paper_types()
    T = 30
    # a sequence of types with explicit C/N and p is the network with those values
    a = exploitability(types, (9,), T, information="decoder", capacity_ratio=0.45, erasure_prob=0.3)
    net = Network(types=types, counts=(3, 3, 3), capacity=4, erasure_prob=0.3)  # C = round(0.45 * 9)
    b = exploitability(net, (9,), T, information="decoder")
    np.testing.assert_array_equal(a.epsilon, b.epsilon)
    # the default equilibrium uses the network's shares counts / N, not the types' own shares
    uneven = Network(types=types, counts=(2, 3, 4), capacity=4, erasure_prob=0.3)
    shares = np.array([2, 3, 4]) / 9
    c = exploitability(uneven, (9,), T)
    d = exploitability(uneven, (9,), T, equilibrium=mean_field_equilibrium(types, T, weights=shares))
    np.testing.assert_array_equal(c.epsilon, d.epsilon)
    # a longer equilibrium than the window changes nothing
    e = exploitability(uneven, (9,), T, equilibrium=mean_field_equilibrium(types, T + 7, weights=shares))
    np.testing.assert_allclose(e.epsilon, c.epsilon, rtol=1e-10)
    np.testing.assert_allclose(e.cost_mfe, c.cost_mfe, rtol=1e-10)


def test_decoder_exploitability_skips_an_empty_type_with_a_diverging_tail():
    ok = paper_types()[0].replace(share=0.95)
    # p rho^2 = 0.2 * 9 >= 1: its error covariance diverges, but it has no agent at N = 9
    bad = AgentType(A=3.0, B=1.0, C_W=1.0, Q=1.0, R=1.0, share=0.05, name="bad")
    res = exploitability([ok, bad], (9,), 20, information="decoder", capacity_ratio=0.45, erasure_prob=0.2)
    assert res.counts.tolist() == [[9, 0]]
    assert np.isfinite(res.epsilon[0, 0]) and np.isnan(res.epsilon[0, 1])


def test_slopes_from_two_sizes_are_the_two_point_slope():
    from matbp_envs.theory.nash import centralised_exploitability

    res = centralised_exploitability("paper", (30, 90), capacity_ratio=0.45, erasure_prob=0.2)
    two_point = np.log(res.epsilon[1] / res.epsilon[0]) / np.log(90 / 30)
    np.testing.assert_allclose(res.slopes, two_point, rtol=1e-10)


def test_centralised_exploitability_vector_types_is_finite_and_positive():
    from matbp_envs.theory.nash import centralised_exploitability

    # n = 2: the tracking weights are (1 - 1/N) I and -(N'_phi / N) I blocks, not scalars
    res = centralised_exploitability(_vector_game(), (4, 12))
    assert np.all(np.isfinite(res.epsilon)) and np.all(res.epsilon > 0)
    assert np.all(np.diff(res.epsilon, axis=0) < 0)
