"""The MFE solver: DARE gains, the contraction condition (Assumption 2), fixed point, stacked form, closed forms."""

from __future__ import annotations

import math
import re
import warnings

import numpy as np
import pytest
import scipy.optimize

from matbp_envs.model import AgentType, make_network, paper_types
from matbp_envs.theory.mfe import (
    AssumptionWarning,
    check_game_dims,
    contraction_condition,
    dare_gains,
    lq_gains,
    mean_field_equilibrium,
    mf_operator_norm,
    stacked_form,
)

pytestmark = pytest.mark.usefixtures("quiet_assumption")


def vector_types():
    """Two n = 2 types (one open-loop unstable), equal shares, apart initial means."""
    A1 = np.array([[1.05, 0.2], [0.0, 0.9]])
    A2 = np.array([[0.6, -0.3], [0.4, 0.8]])
    B1 = np.array([[0.0], [0.5]])
    B2 = np.array([[0.3], [0.1]])
    Q = np.array([[2.0, 0.3], [0.3, 1.0]])
    return (
        AgentType(A=A1, B=B1, C_W=np.eye(2), Q=Q, R=1.0, x0_mean=[3.0, -1.0], x0_cov=np.eye(2), share=0.5, name="v1"),
        AgentType(
            A=A2, B=B2, C_W=0.5 * np.eye(2), Q=Q, R=2.0, x0_mean=[-2.0, 2.0], x0_cov=np.eye(2), share=0.5, name="v2"
        ),
    )


# ------------------------------------------------------------------------------ DARE gains


@pytest.mark.parametrize("t", list(paper_types()) + list(vector_types()), ids=lambda t: t.label)
def test_dare_gains_satisfy_riccati(t):
    g = lq_gains(t)
    A, B, Q, R, K = t.A, t.B, t.Q, t.R, g.K
    inv = np.linalg.inv(R + B.T @ K @ B)
    rhs = A.T @ K @ A - A.T @ K @ B @ inv @ B.T @ K @ A + Q
    np.testing.assert_allclose(K, rhs, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(K, K.T, atol=1e-12)
    assert np.linalg.eigvalsh(K).min() > 0
    np.testing.assert_allclose(g.K_2, inv @ B.T, rtol=1e-12)
    np.testing.assert_allclose(g.K_1, inv @ B.T @ K @ A, rtol=1e-12)
    np.testing.assert_allclose(g.A_cl, A - B @ g.K_1, atol=1e-14)
    assert g.spectral_radius < 1


def test_paper_gains_scalar_closed_form():
    # scalar DARE: b^2 K^2 + (r - a^2 r - q b^2) K - q r = 0, positive root
    for t in paper_types():
        a, b, q, r = t.A[0, 0], t.B[0, 0], t.Q[0, 0], t.R[0, 0]
        c1 = r - a * a * r - q * b * b
        K = (-c1 + math.sqrt(c1 * c1 + 4 * b * b * q * r)) / (2 * b * b)
        g = lq_gains(t)
        assert g.K[0, 0] == pytest.approx(K, rel=1e-10)
        assert g.A_cl[0, 0] == pytest.approx(a * r / (r + b * b * K), rel=1e-10)


def test_not_stabilisable_raises():
    with pytest.raises(ValueError, match="not stabilisable"):
        dare_gains(np.diag([1.2, 0.5]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1), "bad")
    # uncontrollable but stable mode is fine
    g = dare_gains(np.diag([0.8, 1.5]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1))
    assert g.spectral_radius < 1
    # marginal uncontrollable mode (|lambda| = 1) is not stabilisable either
    t = AgentType(
        A=np.diag([1.0, 0.5]), B=np.array([[0.0], [1.0]]), C_W=np.eye(2), Q=np.eye(2), x0_mean=0.0, x0_cov=np.eye(2)
    )
    with pytest.raises(ValueError, match="not stabilisable"):
        lq_gains(t)


def test_r_not_positive_definite_raises():
    with pytest.raises(ValueError, match="positive definite"):
        dare_gains(1.1, 1.0, 1.0, -1.0)


# ------------------------------------------------------------------------------ contraction condition


def test_contraction_condition_on_paper_preset_fails_with_noted_values():
    a3 = contraction_condition(paper_types())
    assert a3.max_acl_norm == pytest.approx(0.881, abs=1e-3)
    assert a3.sum_term == pytest.approx(0.493, abs=1e-3)
    assert a3.value == pytest.approx(a3.max_acl_norm + a3.sum_term)
    assert not a3.holds


def test_equilibrium_warns_but_computes_on_paper_preset():
    with warnings.catch_warnings():
        warnings.simplefilter("error", AssumptionWarning)
        with pytest.raises(AssumptionWarning):
            mean_field_equilibrium(paper_types(), 50)
    with pytest.warns(AssumptionWarning, match=r"contraction condition \(Assumption 2\) fails"):
        eq = mean_field_equilibrium(paper_types(), 50)
    assert eq.residual < 1e-9 and not eq.assumption.holds


def test_no_warning_when_assumption_holds():
    t = AgentType(A=0.5, B=1.0, C_W=1.0, Q=0.1, R=1.0, x0_mean=1.0)
    assert contraction_condition(t).holds
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mean_field_equilibrium(t, 20)


# ------------------------------------------------------------------------------ fixed point


@pytest.mark.parametrize("method", ["direct", "picard"])
@pytest.mark.parametrize("tail", ["stationary", "truncate"])
def test_fixed_point_reproduces_itself(method, tail):
    eq = mean_field_equilibrium(paper_types(), 500, method=method, tail=tail)
    assert eq.residual < 1e-9
    assert np.abs(eq.operator(eq.mu) - eq.mu).max() < 1e-9
    # the stored arrays satisfy the paper's recursions
    w = eq.weights
    np.testing.assert_allclose(eq.mu, np.einsum("p,kpi->ki", w, eq.xbar), atol=1e-12)
    for j, (t, g) in enumerate(zip(eq.types, eq.gains)):
        np.testing.assert_allclose(eq.xbar[0, j], t.x0_mean)
        nxt = eq.xbar[:-1, j] @ g.A_cl.T - eq.g[1:-1, j] @ (t.B @ g.K_2).T
        np.testing.assert_allclose(eq.xbar[1:, j], nxt, atol=1e-9)
        back = eq.g[1:, j] @ g.A_cl - eq.mu @ t.Q.T
        np.testing.assert_allclose(eq.g[:-1, j], back, atol=1e-9)


def test_direct_and_picard_agree():
    for tail in ("stationary", "truncate"):
        d = mean_field_equilibrium(paper_types(), 300, tail=tail)
        p = mean_field_equilibrium(paper_types(), 300, tail=tail, method="picard")
        assert p.iterations > 1
        np.testing.assert_allclose(p.mu, d.mu, atol=1e-10)
        np.testing.assert_allclose(p.g, d.g, atol=1e-9)


def test_direct_solve_matches_dense_linear_system():
    """(I - L) mu = c with L, c read off the affine operator by applying it to basis vectors."""
    for types in (paper_types(), vector_types()):
        eq = mean_field_equilibrium(types, 20, tail="truncate")
        n = eq.state_dim
        d = 21 * n
        c = eq.operator(np.zeros((21, n))).reshape(-1)
        L = np.stack([eq.operator(e.reshape(21, n)).reshape(-1) - c for e in np.eye(d)], axis=1)
        mu = np.linalg.solve(np.eye(d) - L, c).reshape(21, n)
        np.testing.assert_allclose(eq.mu, mu, atol=1e-10)


def test_operator_contracts_on_paper_preset():
    eq = mean_field_equilibrium(paper_types(), 500)
    norm = mf_operator_norm(eq)
    assert norm == pytest.approx(0.49, abs=0.01)
    # scalar types: the interior rows of the operator sum to exactly the contraction condition's sum term
    assert norm == pytest.approx(eq.assumption.sum_term, rel=1e-9)
    short = mean_field_equilibrium(paper_types(), 10)
    assert mf_operator_norm(short) < norm


# ------------------------------------------------------------------------------ stacked form


def test_stationary_tail_is_the_restriction_of_the_stacked_form():
    types = paper_types()
    sf = stacked_form(types)
    assert np.all(np.abs(sf.eigenvalues) < 1)
    eq = mean_field_equilibrium(types, 80)
    x = np.stack([t.x0_mean for t in types]).reshape(-1)
    for k in range(81):
        np.testing.assert_allclose(eq.xbar[k].reshape(-1), x, atol=1e-11)
        np.testing.assert_allclose(eq.g[k].reshape(-1), sf.G @ x, atol=1e-10)
        x = sf.F @ x


def test_finite_horizon_agrees_with_stacked_form_away_from_the_end():
    T = 60
    types = paper_types()
    trunc = mean_field_equilibrium(types, T, tail="truncate")
    stat = mean_field_equilibrium(types, T)
    diff = np.abs(trunc.xbar - stat.xbar).max(axis=(1, 2))
    scale = np.abs(stat.xbar).max(axis=(1, 2))
    rel = diff / scale
    assert rel[: T // 3].max() < 1e-3  # far from the end: the stacked form
    assert rel[-5:].max() > 10 * rel[: T // 3].max()  # the truncation shows near the end
    # and the gap closes geometrically as the horizon moves away
    long = mean_field_equilibrium(types, 4 * T, tail="truncate")
    d_long = np.abs(long.xbar[: T + 1] - stat.xbar).max()
    assert d_long < 1e-6 * diff.max()


def test_single_scalar_type_closed_form():
    """One type: mu is the type mean; geometric ansatz mu_k = r^k x0 gives
    r = a + b q r / (1 - a r) (a = A_cl, b = B K_2), whose root in (-1, 1) is min(A, 1/A)."""
    for A in (0.6, 1.15, -1.3):
        t = AgentType(A=A, B=0.4, C_W=1.0, Q=2.0, R=1.5, x0_mean=4.0)
        # independent scalar DARE
        bb, q, rr = 0.16, 2.0, 1.5
        c1 = rr - A * A * rr - q * bb
        K = (-c1 + math.sqrt(c1 * c1 + 4 * bb * q * rr)) / (2 * bb)
        a = A * rr / (rr + bb * K)
        b = bb / (rr + bb * K)
        f = lambda r: r * (1 - a * r) - a * (1 - a * r) - b * q * r
        roots = [x for x in np.roots([-a, 1 + a * a - b * q, -a]) if abs(x) < 1]
        assert len(roots) == 1
        r = scipy.optimize.brentq(f, -0.999, 0.999) if f(-0.999) * f(0.999) < 0 else roots[0].real
        assert r == pytest.approx(roots[0].real, rel=1e-9)
        assert r == pytest.approx(A if abs(A) < 1 else 1 / A, rel=1e-9)
        eq = mean_field_equilibrium(t, 40)
        np.testing.assert_allclose(eq.F, [[r]], rtol=1e-9)
        np.testing.assert_allclose(eq.mu[:, 0], 4.0 * r ** np.arange(41), rtol=1e-9, atol=1e-12)
        # g_k = -q mu_k / (1 - a r)
        np.testing.assert_allclose(eq.g[:41, 0, 0], -q * eq.mu[:, 0] / (1 - a * r), rtol=1e-9, atol=1e-12)


def test_single_vector_type_stable_a_gives_f_equal_a():
    """A single type with stable A: mu_k = A^k x0 (zero mean control) is the bounded fixed point."""
    A = np.array([[0.9, 0.3], [-0.2, 0.7]])
    t = AgentType(
        A=A,
        B=np.array([[0.0], [1.0]]),
        C_W=np.eye(2),
        Q=np.diag([1.0, 2.0]),
        R=1.0,
        x0_mean=[1.0, -2.0],
        x0_cov=np.eye(2),
    )
    eq = mean_field_equilibrium(t, 30)
    np.testing.assert_allclose(eq.F, A, atol=1e-10)
    x = np.array([1.0, -2.0])
    for k in range(31):
        np.testing.assert_allclose(eq.mu[k], x, atol=1e-10)
        x = A @ x
    # an unstable mode is mirrored: eigenvalues 1/1.1 and 0.7
    t2 = t.replace(A=np.array([[1.1, 0.3], [0.0, 0.7]]))
    ev = np.sort(np.abs(stacked_form(t2).eigenvalues))
    np.testing.assert_allclose(ev, [0.7, 1 / 1.1], rtol=1e-9)


def test_vector_types_work():
    types = vector_types()
    d = mean_field_equilibrium(types, 200)
    p = mean_field_equilibrium(types, 200, method="picard")
    tr = mean_field_equilibrium(types, 200, tail="truncate")
    for eq in (d, p, tr):
        assert eq.residual < 1e-9
        assert eq.mu.shape == (201, 2) and eq.xbar.shape == (201, 2, 2) and eq.g.shape == (202, 2, 2)
        assert eq.offsets.shape == (201, 2, 1)
    np.testing.assert_allclose(p.mu, d.mu, atol=1e-9)
    assert d.F.shape == (4, 4) and np.all(np.abs(d.eigenvalues) < 1)
    np.testing.assert_allclose(tr.mu[:100], d.mu[:100], atol=1e-8)


def test_weights_and_network_input():
    net = make_network(10, capacity=3, agent_types=paper_types())  # counts 4, 3, 3
    eq = mean_field_equilibrium(net, 30)
    np.testing.assert_allclose(eq.weights, [0.4, 0.3, 0.3])
    eq2 = mean_field_equilibrium(paper_types(), 30, weights=[0.4, 0.3, 0.3])
    np.testing.assert_allclose(eq.mu, eq2.mu, atol=1e-13)
    with pytest.raises(ValueError, match="sum to 1"):
        mean_field_equilibrium(paper_types(), 30, weights=[0.5, 0.3, 0.3])
    with pytest.raises(ValueError, match="method"):
        mean_field_equilibrium(paper_types(), 30, method="newton")
    with pytest.raises(ValueError, match="horizon"):
        mean_field_equilibrium(paper_types(), 0)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(max_iter=True), TypeError, "max_iter must be an integer, got True"),
        (dict(max_iter=2.5), TypeError, "max_iter must be an integer, got 2.5"),
        (dict(max_iter="10"), TypeError, "max_iter must be an integer, got '10'"),
        (dict(max_iter=0), ValueError, "max_iter must be >= 1, got 0"),
        (dict(method="newton"), ValueError, "method must be one of ['direct', 'picard'], got 'newton'"),
        (dict(tail=None), ValueError, "tail must be one of ['stationary', 'truncate'], got None"),
    ],
)
def test_solver_options_are_checked(kwargs, error, message):
    with pytest.raises(error) as info:
        mean_field_equilibrium(paper_types(), 30, **kwargs)
    assert str(info.value) == message


def test_an_integral_float_max_iter_is_an_iteration_count():
    a = mean_field_equilibrium(paper_types(), 30, method="picard", max_iter=50.0)
    b = mean_field_equilibrium(paper_types(), 30, method="picard", max_iter=50)
    assert a.iterations == b.iterations and np.array_equal(a.mu, b.mu)


def test_no_stationary_form_for_a_single_integrator_type():
    t = AgentType(A=1.0, B=0.1269, C_W=5.0, Q=2.0, R=2.0, x0_mean=3.0)
    # the mean stays put: the pencil's mean mode and its co-state sit at eigenvalue 1, none inside
    expected = (
        "the MFE pencil has 0 eigenvalues strictly inside the unit circle and 2 on it, 1 needed: no decaying "
        "stationary stacked form exists for these types (use tail='truncate' for a finite horizon)"
    )
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
        mean_field_equilibrium(t, 20)
    eq = mean_field_equilibrium(t, 20, tail="truncate")
    assert eq.F is None and eq.residual < 1e-9


def test_check_game_dims_names_the_types():
    a = AgentType(A=0.5, name="scalar")
    b = AgentType(A=np.eye(2) * 0.5, B=np.ones((2, 1)), C_W=np.eye(2), Q=np.eye(2), x0_cov=np.eye(2), name="planar")
    assert check_game_dims([a, a]) == (1, 1)
    with pytest.raises(ValueError, match="scalar.*n=1.*planar.*n=2"):
        check_game_dims([a, b])
    with pytest.raises(ValueError, match="share the state dimension"):
        mean_field_equilibrium([a.replace(share=0.5), b.replace(share=0.5)], 10)


def _probed_operator(eq):
    """The linear part of eq.operator, column by column from unit inputs (MF is affine in mu)."""
    d = (eq.horizon + 1) * eq.state_dim
    base = eq.operator(np.zeros(d)).reshape(-1)
    return np.column_stack([eq.operator(e).reshape(-1) - base for e in np.eye(d)])


@pytest.mark.parametrize("weights", [None, (0.0, 1.0), (1.0, 0.0)])
def test_operator_norm_is_the_row_sum_norm_of_the_probed_operator(weights):
    eq = mean_field_equilibrium(vector_types(), 12, weights=weights)
    L = _probed_operator(eq)
    assert np.abs(L).max() > 0.01  # a non-trivial operator
    assert mf_operator_norm(eq) == pytest.approx(np.abs(L).sum(axis=1).max(), rel=1e-12)


def test_operator_norm_size_limit():
    import dataclasses

    # no types: what is left is the size check on (horizon + 1) * n, here n = 2
    eq = dataclasses.replace(mean_field_equilibrium(vector_types(), 3), types=(), gains=(), weights=())
    assert mf_operator_norm(dataclasses.replace(eq, horizon=1999)) == 0.0  # 4000 entries: allowed
    with pytest.raises(ValueError, match=r"horizon \* n = 4002 too large"):
        mf_operator_norm(dataclasses.replace(eq, horizon=2000))
    scalar = mean_field_equilibrium(AgentType(A=0.5), 3)
    scalar = dataclasses.replace(scalar, types=(), gains=(), weights=())
    assert mf_operator_norm(dataclasses.replace(scalar, horizon=3999)) == 0.0
    with pytest.raises(ValueError, match=r"^horizon \* n = 4001 too large for the dense operator \(max 4000\)$"):
        mf_operator_norm(dataclasses.replace(scalar, horizon=4000))


@pytest.mark.parametrize("max_iter", [1, 2, 3])
def test_picard_applies_the_operator_max_iter_times(max_iter, quiet_assumption):
    t = AgentType(A=0.5, Q=1.0, x0_mean=2.0)
    with pytest.warns(
        RuntimeWarning, match=rf"^Picard iteration did not reach tol = 0 in {max_iter} iterations"
    ) as rec:
        eq = mean_field_equilibrium(t, 8, method="picard", tol=0.0, max_iter=max_iter)
    assert [w.filename for w in rec if w.category is RuntimeWarning] == [__file__]  # attributed to the caller
    assert eq.iterations == max_iter
    mu = np.full((9, 1), 2.0)  # Picard starts from mu_k = mu_0 = sum_phi P(phi) x0_mean(phi)
    for _ in range(max_iter):
        mu = eq.operator(mu)
    np.testing.assert_allclose(eq.mu, mu, rtol=1e-15, atol=0)


def test_picard_reports_a_non_finite_iterate(quiet_assumption):
    # x0_mean = 1e308: Q mu overflows float64 in the first sweep
    t = AgentType(A=0.5, Q=10.0, x0_mean=1e308)
    with np.errstate(over="ignore", invalid="ignore"):
        with pytest.warns(RuntimeWarning) as record:
            eq = mean_field_equilibrium(t, 10, method="picard", tail="truncate")
    diverged = [w for w in record if w.category is RuntimeWarning]
    assert [str(w.message) for w in diverged] == ["Picard iteration diverged (non-finite iterate); use method='direct'"]
    assert diverged[0].filename == __file__  # attributed to the caller
    assert eq.iterations == 1


def test_picard_stops_only_below_tol(quiet_assumption):
    # x0_mean = 0: mu = 0 is the fixed point from the start, every change is exactly 0, not < 0
    t = AgentType(A=0.5, Q=1.0, x0_mean=0.0)
    with pytest.warns(RuntimeWarning, match="did not reach tol = 0 in 4 iterations"):
        eq = mean_field_equilibrium(t, 5, method="picard", tol=0.0, max_iter=4)
    assert eq.iterations == 4 and not np.any(eq.mu)
    eq = mean_field_equilibrium(t, 5, method="picard", tol=1e-300, max_iter=4)
    assert eq.iterations == 1


def test_stacked_form_with_an_infinite_pencil_eigenvalue_is_silent():
    # A = 0 makes A_cl = 0, so E is singular (an infinite generalised eigenvalue, beta = 0);
    # the closed form above gives r = A = 0 and g = -q mu / (1 - a r) = -mu
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sf = stacked_form(AgentType(A=0.0))
    np.testing.assert_allclose(sf.F, [[0.0]], atol=1e-12)
    np.testing.assert_allclose(sf.G, [[-1.0]], rtol=1e-12)


def test_stacked_form_eigenvalues_are_fs_by_decreasing_modulus():
    sf = stacked_form(paper_types())
    ev = np.linalg.eigvals(sf.F)
    assert np.all(np.diff(np.abs(sf.eigenvalues)) <= 1e-15)
    np.testing.assert_allclose(np.sort_complex(sf.eigenvalues), np.sort_complex(ev), rtol=1e-12, atol=1e-14)
