"""Exploitability of the MFE policy: sign, decay in N, brute force, identities, Monte Carlo."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.optimize

from matbp_envs.model import AgentType, Network, make_network, paper_types
from matbp_envs.theory.mfe import AssumptionWarning, dare_gains, mean_field_equilibrium
from matbp_envs.theory.nash import (best_response, delivery_moments_from_ages, exploitability,
                                  full_information_moments, relaxed_delivery_moments)
from matbp_envs.theory.relaxed import relaxed_solution


pytestmark = pytest.mark.usefixtures("quiet_assumption")


@pytest.fixture(scope="module")
def paper_tables():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        net = make_network(900, capacity_ratio=0.45, erasure_prob=0.2)
        eq = mean_field_equilibrium(paper_types(), 500)
        return {info: exploitability(net, (9, 30, 90, 300, 900), 500, information=info,
                                     equilibrium=eq)
                for info in ("full", "decoder")}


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

    mfe = np.concatenate([np.full(T, K1), K2 * g[1:T + 1]])
    res = scipy.optimize.minimize(cost, mfe, method="BFGS", options={"gtol": 1e-10, "maxiter": 5000})
    eps_bf = (cost(mfe) - res.fun) / T
    assert eps_bf > 1e-4                                  # a real gain to find
    ex = exploitability([t], (2,), T, terminal=terminal)
    assert ex.epsilon[0, 0] == pytest.approx(eps_bf, rel=1e-6)
    if terminal == "value":                               # the BR is stationary: K'_1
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
        exact = relaxed_delivery_moments(t, 0.2, int(sol.thresholds[j]),
                                         float(sol.boundary_prob[j]), T)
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
    moms = lambda n: [delivery_moments_from_ages(t, ages[:, n.type_index == j])
                      for j, t in enumerate(n.types)]
    eq = mean_field_equilibrium(net, T)
    a = exploitability(net, (30,), T, information="decoder", moments=moms, equilibrium=eq)
    b = exploitability(net, (30,), T, information="decoder", equilibrium=eq)
    # eps is affine in the moments (fixed policies, certainty equivalence), so the pooled eps is
    # the mean of the 30 groups' eps: its standard error sets the tolerance (measured: the gap is
    # 0.2 to 0.9 standard errors, 1e-5 to 2.5e-4 relative)
    per_group = np.array([exploitability(net, (30,), T, information="decoder", equilibrium=eq,
                                         moments=lambda n, g=g: [groups[j][g] for j in range(3)]
                                         ).epsilon[0] for g in range(30)])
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
        J += Q * (X - X.mean(axis=1, keepdims=True)) ** 2 + Rw * U ** 2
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
