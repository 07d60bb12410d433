"""Whittle index: indexability, the tie it defines, its relation to the relaxed thresholds."""

from __future__ import annotations

import numpy as np
import pytest

from matbp_envs import make_network, relaxed_solution, whittle_index
from matbp_envs.model import AgentType, paper_types
from matbp_envs.theory.aoi import default_max_age, lagrangian_cost
from matbp_envs.theory.relaxed import optimal_threshold


def mtype(A, C_W=((2.0, 0.5), (0.5, 1.0)), share=1.0):
    n = np.shape(A)[0]
    return AgentType(A=A, B=np.ones((n, 1)), C_W=np.array(C_W), Q=np.eye(n), x0_cov=np.eye(n), share=share)


NON_NORMAL = mtype([[0.9, 2.0], [0.0, 0.7]])
EIG_ONE = mtype([[1.0, 1.0], [0.0, 0.5]])
CASES = [(f"paper {t.label} p={p}", t, p) for t in paper_types() for p in (0.0, 0.2, 0.5)]
CASES += [
    ("2x2 non-normal p=0.3", NON_NORMAL, 0.3),
    ("2x2 eig-one p=0.4", EIG_ONE, 0.4),
    ("2x2 non-normal p=0", NON_NORMAL, 0.0),
]
IDS = [c[0] for c in CASES]


def direct_S(t, p, K, terms=300):
    A, C_W = t.A, t.C_W
    n = K + terms + 1
    w, P, c = 0.0, np.eye(A.shape[0]), np.zeros(n)
    for tau in range(1, n):
        w += np.trace(P.T @ P @ C_W)
        P = A @ P
        c[tau] = tau * w
    prefix = np.concatenate(([0.0], np.cumsum(c)))
    pw = p ** np.arange(terms)
    return np.array([prefix[k] + pw @ c[k : k + terms] for k in range(K + 1)])


@pytest.mark.parametrize("label, t, p", CASES, ids=IDS)
def test_index_is_increasing(label, t, p):
    W = whittle_index(t, p, 300)
    assert W.shape == (301,) and np.all(np.isfinite(W))
    assert np.all(np.diff(W) > 0), np.flatnonzero(np.diff(W) <= 0)[:5]


def test_index_increasing_up_to_env_cap():
    types = paper_types()
    cap = default_max_age(types)
    for t in types:
        W = whittle_index(t, 0.2, cap)
        assert np.all(np.isfinite(W)) and np.all(np.diff(W) > 0)


@pytest.mark.parametrize("label, t, p", CASES, ids=IDS)
def test_index_against_direct_formula(label, t, p):
    a = 1 / (1 - p)
    S = direct_S(t, p, 41)
    tau = np.arange(41)
    expected = (S[1:] * (tau + a) - S[:-1] * (tau + 1 + a)) / a
    np.testing.assert_allclose(whittle_index(t, p, 40), expected, rtol=1e-9)


@pytest.mark.parametrize("label, t, p", CASES, ids=IDS)
def test_thresholds_tie_at_index(label, t, p):
    W = whittle_index(t, p, 40)
    for tau in (0, 1, 2, 5, 13, 40):
        lam = float(W[tau])
        j0 = lagrangian_cost(t, p, tau, lam)
        j1 = lagrangian_cost(t, p, tau + 1, lam)
        assert j0 == pytest.approx(j1, rel=1e-9)
        # below the index, the earlier threshold is strictly better; above it, the later one
        d = 1e-3 * max(1.0, abs(lam))
        assert lagrangian_cost(t, p, tau, lam - d) < lagrangian_cost(t, p, tau + 1, lam - d)
        assert lagrangian_cost(t, p, tau, lam + d) > lagrangian_cost(t, p, tau + 1, lam + d)


@pytest.mark.parametrize("label, t, p", CASES, ids=IDS)
def test_optimal_threshold_counts_indices_below_price(label, t, p):
    """With W increasing: kappa(lam) = #{tau : W(tau) < lam} (the smallest minimiser on ties)."""
    W = whittle_index(t, p, 400)
    # prices on a grid and just either side of some indices (at W(tau) itself the tie is exact
    # and floating point picks either threshold)
    near = W[[0, 1, 3, 8]]
    lams = np.concatenate((np.logspace(-1, 4, 25), near * (1 - 1e-7), near * (1 + 1e-7)))
    for lam in lams:
        if lam < 0:
            continue
        k = optimal_threshold(t, p, float(lam))
        if k >= 390:
            continue
        assert k == int(np.sum(W < lam)), lam


NETWORKS = {
    "paper N=100 C=25": lambda: make_network(100, capacity=25),
    "paper N=900 alpha=.45": lambda: make_network(900, capacity_ratio=0.45),
    "paper p=0.5": lambda: make_network(60, capacity=20, erasure_prob=0.5),
    "matrix mix": lambda: make_network(
        50,
        capacity=12,
        erasure_prob=0.3,
        agent_types=[mtype([[0.9, 2.0], [0.0, 0.7]], share=0.5), mtype([[1.0, 1.0], [0.0, 0.5]], share=0.5)],
    ),
}


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_relaxed_thresholds_consistent_with_index(name):
    """At lam*: W(kappa - 1) <= lam* <= W(kappa) for every type; = W(kappa) where it randomises.

    So kappa_phi = #{tau : W_phi(tau) < lam*} for the types that do not randomise, and for a type
    that randomises between kappa and kappa + 1, lam* = W(kappa) (its boundary state is the tie).
    """
    net = NETWORKS[name]()
    sol = relaxed_solution(net)
    lam = sol.multiplier
    tol = 1e-9 * lam
    randomising = 0
    for i, t in enumerate(net.types):
        W = whittle_index(t, net.erasure_prob, int(sol.thresholds[i]) + 5)
        k = int(sol.thresholds[i])
        if k > 0:
            assert W[k - 1] <= lam + tol
        assert W[k] >= lam - tol
        if sol.boundary_prob[i] < 1.0:
            randomising += 1
            assert W[k] == pytest.approx(lam, rel=1e-9)
            assert int(np.sum(W < lam - tol)) == k
        else:  # up to a type that sits exactly at the tie W(k-1) = lam*
            assert int(np.sum(W < lam - tol)) <= k <= int(np.sum(W <= lam + tol))
    assert randomising <= 1  # the boundary attempts are filled type by type: one type is partial
