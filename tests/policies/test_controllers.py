"""Controllers: the MFE policy batched per type, decentralised, and its mean dynamics."""

from __future__ import annotations

import numpy as np
import pytest

from matbp_envs.model import AgentType, Network, make_network, paper_types
from matbp_envs.policies.controllers import MFEController, ZeroController, make_controller
from matbp_envs.theory.mfe import mean_field_equilibrium

pytestmark = pytest.mark.usefixtures("quiet_assumption")


def planar_network(N=12):
    A1 = np.array([[1.05, 0.2], [0.0, 0.9]])
    A2 = np.array([[0.6, -0.3], [0.4, 0.8]])
    B = np.array([[0.2, 0.0], [0.5, 1.0]])
    types = (
        AgentType(A=A1, B=B, C_W=np.eye(2), Q=np.eye(2), R=np.eye(2), x0_mean=[3.0, -1.0], x0_cov=np.eye(2), share=0.5),
        AgentType(A=A2, B=B, C_W=np.eye(2), Q=np.eye(2), R=np.eye(2), x0_mean=[-2.0, 2.0], x0_cov=np.eye(2), share=0.5),
    )
    return make_network(N, capacity=3, agent_types=types, counts=(5, N - 5))


def riccati_gains(t):
    """K_1, K_2 of one type from the Riccati recursion iterated to its fixed point (no DARE solver).

    K <- Q + A^T K A - A^T K B (R + B^T K B)^-1 B^T K A from K = Q; K_2 = (R + B^T K B)^-1 B^T,
    K_1 = K_2 K A.
    """
    A, B, Q, R = t.A, t.B, t.Q, t.R
    K = Q.copy()
    for _ in range(100_000):
        new = Q + A.T @ K @ A - A.T @ K @ B @ np.linalg.solve(R + B.T @ K @ B, B.T @ K @ A)
        done = np.abs(new - K).max() <= 1e-15 * np.abs(new).max()
        K = new
        if done:
            break
    else:
        raise AssertionError("the Riccati recursion did not settle")
    K_2 = np.linalg.solve(R + B.T @ K @ B, B.T)
    return K_2 @ K @ A, K_2


def mfe_by_picard(net, horizon, extra=200):
    """Gains, co-states g_k (k = 0..horizon+1) and type means xbar_k from the defining equations.

    On a long window L = horizon + extra with mu_j = 0 beyond L: g_k = A_cl^T g_{k+1} - Q mu_k
    (that is, g_k = -sum_{j>=k} (A_cl^T)^(j-k) Q mu_j), xbar_{k+1} = A_cl xbar_k - B K_2 g_{k+1},
    xbar_0 = x0_mean, mu_k = sum_phi P(phi) xbar^phi_k with P = counts / N, iterated from mu = 0
    to its fixed point. The truncation reaches slot horizon + 1 damped by rho(A_cl)^extra (0.88^200
    for the paper types); measured against the solver: 6e-14 relative.
    """
    w = np.array(net.counts) / net.n_agents
    K1, K2 = map(np.stack, zip(*[riccati_gains(t) for t in net.types]))
    A, B, Q = (np.stack([getattr(t, f) for t in net.types]) for f in ("A", "B", "Q"))
    x0 = np.stack([t.x0_mean for t in net.types])
    Acl, BK2 = A - B @ K1, B @ K2
    L = horizon + extra
    mu = np.zeros((L + 1, x0.shape[1]))
    for _ in range(10_000):
        g = np.zeros((L + 2,) + x0.shape)
        Qmu = np.einsum("pij,kj->kpi", Q, mu)
        for k in range(L, -1, -1):
            g[k] = np.einsum("pji,pj->pi", Acl, g[k + 1]) - Qmu[k]
        xbar = np.empty((L + 1,) + x0.shape)
        xbar[0] = x0
        for k in range(L):
            xbar[k + 1] = np.einsum("pij,pj->pi", Acl, xbar[k]) - np.einsum("pij,pj->pi", BK2, g[k + 1])
        new = np.einsum("p,kpi->ki", w, xbar)
        step = np.abs(new - mu).max()
        mu = new
        if step < 1e-14:
            break
    else:
        raise AssertionError("the MF iteration did not settle")
    return K1, K2, g[: horizon + 2], xbar[: horizon + 1]


@pytest.mark.parametrize("net", [make_network(30, capacity=9), planar_network()], ids=["paper", "planar"])
def test_batched_equals_per_agent_and_formula(net):
    T = 20
    ctrl = make_controller("mfe", net, T)
    K1, K2, g, _ = mfe_by_picard(net, T)
    rng = np.random.default_rng(1)
    n, m = net.types[0].state_dim, net.types[0].control_dim
    z = rng.normal(size=(3, net.n_agents, n))
    age = rng.integers(0, 5, size=(3, net.n_agents))
    ctrl.reset(3)
    for k in (0, 7, T):
        U = ctrl.control(z, age, k)
        assert U.shape == (3, net.n_agents, m)
        for i, phi in enumerate(net.type_index):
            expect = -(K1[phi] @ z[:, i].T).T - K2[phi] @ g[k + 1, phi]
            # measured: 1e-14 (paper) and 7e-14 (planar), with |U| up to 7
            np.testing.assert_allclose(U[:, i], expect, rtol=0, atol=1e-12)
            np.testing.assert_allclose(ctrl.act_one(z[1, i], phi, k), U[1, i], atol=1e-12)


def test_decentralised():
    net = make_network(30, capacity=9)
    ctrl = make_controller("mfe", net, 10)
    rng = np.random.default_rng(2)
    z = rng.normal(size=(2, 30, 1))
    age = np.zeros((2, 30), dtype=int)
    U = ctrl.control(z, age, 4)
    z2 = z.copy()
    z2[:, 1:] = rng.normal(size=(2, 29, 1)) * 100  # everyone else changes
    age2 = rng.integers(0, 9, size=(2, 30))
    U2 = ctrl.control(z2, age2, 4)
    np.testing.assert_array_equal(U[:, 0], U2[:, 0])


def test_zero_controller_and_factory():
    net = planar_network()
    z = np.ones((4, net.n_agents, 2))
    U = make_controller("zero", net, 5).control(z, np.zeros((4, net.n_agents), int), 3)
    assert U.shape == (4, net.n_agents, 2) and not U.any()
    assert isinstance(make_controller("zero", net, 5), ZeroController)
    assert ZeroController(net).act_one([1.0, 2.0], 1, 0).shape == (2,)
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("lqr", net, 5)
    eq = mean_field_equilibrium(net, 8)
    c = make_controller("mfe", net, 8, equilibrium=eq)
    assert c.equilibrium is eq
    with pytest.raises(ValueError, match="covers"):
        make_controller("mfe", net, 9, equilibrium=eq)


def test_bad_inputs_raise():
    net = make_network(30, capacity=9)
    ctrl = make_controller("mfe", net, 10)
    age = np.zeros((1, 30), dtype=int)
    with pytest.raises(ValueError, match="shape"):
        ctrl.control(np.zeros((1, 29, 1)), age, 0)
    with pytest.raises(ValueError, match="age must have shape"):
        ctrl.control(np.zeros((1, 30, 1)), np.zeros((2, 30), int), 0)
    with pytest.raises(ValueError, match="beyond the equilibrium's horizon"):
        ctrl.control(np.zeros((1, 30, 1)), age, 11)
    with pytest.raises(ValueError, match="k must be >= 0, got -1"):
        ctrl.control(np.zeros((1, 30, 1)), age, -1)
    with pytest.raises(TypeError, match="k must be an integer, got True"):
        ctrl.control(np.zeros((1, 30, 1)), age, True)
    with pytest.raises(TypeError, match="k must be an integer, got 2.5"):
        ctrl.control(np.zeros((1, 30, 1)), age, 2.5)
    other = mean_field_equilibrium(planar_network(), 10)
    with pytest.raises(ValueError, match="other types"):
        MFEController(net, other)


def test_mixed_dimensions_raise_naming_types():
    a = AgentType(A=0.5, share=0.5, name="scalar")
    b = AgentType(
        A=np.eye(2) * 0.5, B=np.ones((2, 1)), C_W=np.eye(2), Q=np.eye(2), x0_cov=np.eye(2), share=0.5, name="planar"
    )
    net = Network(types=(a, b), counts=(3, 3), capacity=2, erasure_prob=0.1)
    with pytest.raises(ValueError, match="scalar.*planar"):
        ZeroController(net)


def test_mfe_means_follow_xbar_under_any_schedule():
    """E[X_k] per type follows the MFE's xbar whatever the deliveries (zero-mean decoder error).

    Simulation with random deliveries (probability 0.4 per slot), decoder Z = X on delivery else
    A Z + B U, prior Z = x0_mean."""
    net = make_network(6, capacity=2, agent_types=paper_types())
    T, R = 25, 4000
    ctrl = make_controller("mfe", net, T)
    rng = np.random.default_rng(3)
    ti = net.type_index
    A = np.array([t.A[0, 0] for t in net.types])[ti]
    B = np.array([t.B[0, 0] for t in net.types])[ti]
    cw = np.array([t.C_W[0, 0] for t in net.types])[ti]
    x0 = np.array([t.x0_mean[0] for t in net.types])[ti]
    X = x0 + rng.normal(size=(R, 6))
    Zprev = np.broadcast_to(x0, (R, 6)).copy()
    Uprev = np.zeros((R, 6))
    means = np.zeros((T + 1, 6))
    se = np.zeros((T + 1, 6))
    for k in range(T + 1):
        means[k] = X.mean(axis=0)
        se[k] = X.std(axis=0) / np.sqrt(R)
        deliver = rng.random((R, 6)) < 0.4
        Z = np.where(deliver, X, (A * Zprev + B * Uprev) if k else Zprev)
        U = ctrl.control(Z[..., None], np.zeros((R, 6), int), k)[..., 0]
        X = A * X + B * U + np.sqrt(cw) * rng.normal(size=(R, 6))
        Zprev, Uprev = Z, U
    expect = mfe_by_picard(net, T)[3][:, ti, 0]
    z = np.abs(means - expect) / se
    assert z.max() < 5.0  # 156 correlated comparisons
    assert se.max() < 0.15  # resolves the means (which start at +-5) to ~3 %
