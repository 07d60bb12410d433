"""The MFE solver: DARE gains, the contraction condition (Assumption 2), fixed point, stacked form, closed forms."""

from __future__ import annotations

import math
import re
import warnings
from fractions import Fraction

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from matbp_envs.model import AgentType, make_network, paper_types
from matbp_envs.theory import mfe
from matbp_envs.theory.mfe import (
    AssumptionWarning,
    check_game_dims,
    contraction_condition,
    dare_gains,
    lq_gains,
    mean_field_equilibrium,
    mf_operator_norm,
    resolve_types,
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
    np.testing.assert_allclose(g.H, R + B.T @ K @ B, rtol=1e-12)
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


def smallest_pbh_singular_value(A, B, lam):
    return float(np.linalg.svd(np.hstack([A - lam * np.eye(len(A)), B]), compute_uv=False)[len(A) - 1])


def test_pbh_tolerance_is_1e_10_times_max_of_1_a_and_b():
    # A = c * ones: eigenvalue 2c on w = (1, 1) / sqrt(2); B's component on w sets the smallest
    # singular value s of [A - 2c I, B]; the mode counts as uncontrollable iff s <= 1e-10 max(1, |A|, |B|)
    def message(lam):
        return (
            f"(A, B) is not stabilisable: the mode lambda = {lam} (|lambda| = {lam} >= 1) is uncontrollable (PBH "
            "rank test), so no feedback stabilises it and the DARE has no stabilising solution"
        )

    e = 4e-10
    cases = [  # (c, B, the tolerance 1e-10 * max(1, |A|, |B|), uncontrollable)
        (0.6, [[1.2e-10], [0.0]], 1e-10, True),  # entries below 1: the tolerance is 1e-10
        (0.6, [[2e-10], [0.0]], 1e-10, False),
        (3.0, [[3e-10], [0.0]], 3e-10, True),  # |A| = 3
        (0.6, [[3 + e], [-3 + e]], 3e-10, True),  # |B| = 3: B is large off w, small along it
    ]
    for c, B, tol, uncontrollable in cases:
        A, B = np.full((2, 2), c), np.array(B)
        s = smallest_pbh_singular_value(A, B, 2 * c)
        assert (s <= tol) == uncontrollable and 0.4 * tol < s < 2 * tol  # each case near the tolerance
        with pytest.raises(ValueError) as info:
            dare_gains(A, B, np.eye(2), np.eye(1))
        if uncontrollable:
            assert str(info.value) == message(f"{2 * c:g}")
        else:  # nearly uncontrollable: the DARE, not the PBH test, fails
            assert "stabilisable" not in str(info.value)


def test_pbh_bounds_are_inclusive():
    # diagonal A: exact eigenvalues; the smallest PBH singular value is B's first entry exactly
    cases = [  # (A, B, lambda as printed)
        (np.diag([1.0 - 1e-12, 0.5]), [[0.0], [1.0]], "1"),  # |lambda| = 1 - 1e-12 is checked
        (np.diag([2.0, 0.5]), [[2e-10], [0.0]], "2"),  # s = 1e-10 max(1, |A|, |B|) exactly
    ]
    for A, B, lam in cases:
        B = np.array(B)
        assert np.linalg.eigvals(A)[0] == A[0, 0]
        assert smallest_pbh_singular_value(A, B, A[0, 0]) == B[0, 0]
        with pytest.raises(ValueError) as info:
            dare_gains(A, B, np.eye(2), np.eye(1))
        assert str(info.value).startswith(
            f"(A, B) is not stabilisable: the mode lambda = {lam} (|lambda| = {lam} >= 1)"
        )


def test_dare_without_a_stabilising_solution_raises():
    # a = b = r = 1, q = 0: the scalar DARE K = K - K^2 / (1 + K) has the one root K = 0, so A_cl = 1
    # and the doubling iteration, whose E_j stays 1, never converges
    with pytest.raises(ValueError) as info:
        dare_gains(1.0, 1.0, 0.0, 1.0, "u")
    assert str(info.value) == (
        "type u: the DARE has no stabilising solution (the doubling iteration did not converge in 64 "
        "doublings); check that (A, Q^(1/2)) has no unobservable mode on the unit circle"
    )
    # an unobservable mode on the unit circle: the solver finds no finite solution
    with pytest.raises(ValueError) as info:
        dare_gains(np.diag([1.0, 0.5]), np.eye(2), np.diag([0.0, 1.0]), np.eye(2))
    assert re.fullmatch(
        r"the DARE has no stabilising solution \(.+\); check that \(A, Q\^\(1/2\)\) has no unobservable mode "
        r"on the unit circle",
        str(info.value),
    )


def test_dare_non_finite_solution_raises():
    # Q = 1e308: the solver's intermediate products overflow float64
    with warnings.catch_warnings(), np.errstate(over="ignore", invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        with pytest.raises(ValueError) as info:
            dare_gains(2.0, 1.0, 1e308, 1.0, "big")
    assert str(info.value) == "type big: the DARE returned a non-finite solution"


def test_dare_residual_tolerance_is_relative_to_k():
    # q = 1e8: K is about 1e8, and the Riccati equation holds to rounding relative to K only
    a, b, q, r = 1.1, 1.0, 1e8, 1.0
    c1 = r - a * a * r - q * b * b
    K = (-c1 + math.sqrt(c1 * c1 + 4 * b * b * q * r)) / (2 * b * b)
    assert dare_gains(a, b, q, r).K[0, 0] == pytest.approx(K, rel=1e-10)
    A = np.array([[1.1, 0.3], [0.0, 0.7]])
    g = dare_gains(A, np.eye(2), 1e8 * np.eye(2), np.eye(2))
    A_cl, _ = riccati_iterated(A, np.eye(2), 1e8 * np.eye(2), np.eye(2), iters=200)
    np.testing.assert_allclose(g.A_cl, A_cl, atol=1e-9)


def test_r_not_positive_definite_raises():
    with pytest.raises(ValueError, match="positive definite"):
        dare_gains(1.1, 1.0, 1.0, -1.0)
    with pytest.raises(ValueError) as info:
        dare_gains(1.1, 1.0, 1.0, [[1.0, 2.0], [2.0, 1.0]])
    assert str(info.value) == "R must be positive definite, got [[1.0, 2.0], [2.0, 1.0]]"
    with pytest.raises(ValueError) as info:
        dare_gains(1.1, 1.0, 1.0, 0.0, "v7")
    assert str(info.value) == "type v7: R must be positive definite, got [[0.0]]"


def test_dare_gains_read_any_real_numbers_as_floats():
    exact = dare_gains(Fraction(11, 10), Fraction(1, 2), 2, Fraction(3, 2))
    ref = dare_gains(1.1, 0.5, 2.0, 1.5)
    for name in ("K", "K_1", "K_2", "A_cl", "H"):
        assert getattr(exact, name).dtype == np.float64
        np.testing.assert_array_equal(getattr(exact, name), getattr(ref, name))


# ------------------------------------------------------------------------------ contraction condition


def test_contraction_condition_on_paper_preset_fails_with_noted_values():
    a3 = contraction_condition(paper_types())
    assert a3.max_acl_norm == pytest.approx(0.881, abs=1e-3)
    assert a3.sum_term == pytest.approx(0.493, abs=1e-3)
    assert a3.value == pytest.approx(a3.max_acl_norm + a3.sum_term)
    assert not a3.holds


def riccati_iterated(A, B, Q, R, iters=5000):
    """A_cl and K_2 from the Riccati recursion run to its limit (no DARE solver)."""
    K = Q.copy()
    for _ in range(iters):
        K = A.T @ K @ A - A.T @ K @ B @ np.linalg.inv(R + B.T @ K @ B) @ B.T @ K @ A + Q
    K_2 = np.linalg.inv(R + B.T @ K @ B) @ B.T
    return A - B @ K_2 @ K @ A, K_2


def spectral_norm(M):
    return float(np.linalg.svd(np.atleast_2d(M), compute_uv=False)[0])


def assumption_terms(t):
    """(||A_cl||, ||Q|| ||B K_2|| / (1 - ||A_cl||)^2) of one type, spectral norms from the SVD."""
    A_cl, K_2 = riccati_iterated(t.A, t.B, t.Q, t.R)
    a = spectral_norm(A_cl)
    return a, spectral_norm(t.Q) * spectral_norm(t.B @ K_2) / (1.0 - a) ** 2


def contracting_types():
    """Two n = 2, m = 2 types with ||A_cl|| < 1; shares left at their default."""
    kw = dict(C_W=np.eye(2), Q=np.array([[2.0, 0.3], [0.3, 1.0]]), x0_cov=np.eye(2))
    return (
        AgentType(A=[[0.6, 0.2], [0.1, 0.5]], B=[[1.0, 0.2], [0.0, 0.5]], R=np.eye(2), **kw),
        AgentType(A=[[0.4, -0.1], [0.2, 0.3]], B=[[0.2, 0.0], [1.0, 0.3]], R=2 * np.eye(2), **kw),
    )


def test_contraction_condition_uses_spectral_norms_and_the_given_weights():
    # 2 x 2 types, a non-diagonal Q and two inputs: spectral and Frobenius norms differ
    types = contracting_types()
    (a1, s1), (a2, s2) = (assumption_terms(t) for t in types)
    assert max(a1, a2) < 1
    a3 = contraction_condition(types, weights=[0.8, 0.2])
    np.testing.assert_allclose(a3.acl_norms, [a1, a2], rtol=1e-9)
    assert a3.sum_term == pytest.approx(0.8 * s1 + 0.2 * s2, rel=1e-9)
    assert a3.value == pytest.approx(max(a1, a2) + 0.8 * s1 + 0.2 * s2, rel=1e-9)


def test_contraction_condition_is_infinite_for_a_non_contracting_closed_loop():
    # A_cl is Schur stable but non-normal: ||A_cl|| > 1, so (1 - ||A_cl||)^-2 has no meaning
    wide = AgentType(A=[[0.5, 1.5], [0.0, 0.5]], B=[[0.0], [0.1]], C_W=np.eye(2), Q=0.01 * np.eye(2), x0_cov=np.eye(2))
    small = AgentType(A=0.5, Q=0.1)
    a_wide, _ = assumption_terms(wide)
    assert 1 < a_wide < 2
    a3 = contraction_condition([wide, wide], weights=[0.5, 0.5])
    assert a3.sum_term == math.inf and a3.value == math.inf and not a3.holds
    # a type of weight 0 adds nothing to the sum, but its ||A_cl|| still counts in the max
    a_small, s_small = assumption_terms(small)
    a3 = contraction_condition([wide, small], weights=[0.0, 1.0])
    assert a3.sum_term == pytest.approx(s_small, rel=1e-9)
    assert a3.value == pytest.approx(a_wide + s_small, rel=1e-9) and not a3.holds


def test_contraction_condition_at_exactly_one():
    # B = 0: A_cl = A exactly; the nilpotent A has ||A|| = 1 exactly, so the sum term is infinite
    # and the condition (strictly < 1) fails already at a value of exactly 1
    kw = dict(B=[[0.0], [0.0]], C_W=np.eye(2), Q=np.eye(2), x0_cov=np.eye(2))
    nilpotent = AgentType(A=[[0.0, 1.0], [0.0, 0.0]], **kw)
    a3 = contraction_condition(nilpotent)
    assert a3.acl_norms == (1.0,) and a3.sum_term == math.inf and not a3.holds
    a3 = contraction_condition([nilpotent, AgentType(A=0.5 * np.eye(2), **kw)], weights=[0.0, 1.0])
    assert (a3.acl_norms, a3.sum_term, a3.value, a3.holds) == ((1.0, 0.5), 0.0, 1.0, False)


def test_equilibrium_warns_but_computes_on_paper_preset():
    with warnings.catch_warnings():
        warnings.simplefilter("error", AssumptionWarning)
        with pytest.raises(AssumptionWarning):
            mean_field_equilibrium(paper_types(), 50)
    with pytest.warns(AssumptionWarning, match=r"contraction condition \(Assumption 2\) fails"):
        eq = mean_field_equilibrium(paper_types(), 50)
    assert eq.residual < 1e-9 and not eq.assumption.holds


def test_assumption_warning_message():
    with pytest.warns(AssumptionWarning) as record:
        mean_field_equilibrium(paper_types(), 20)
    [w] = [w for w in record if w.category is AssumptionWarning]
    # the values: test_contraction_condition_on_paper_preset_fails_with_noted_values
    assert re.fullmatch(
        r"The contraction condition \(Assumption 2\) fails: max \|\|A_cl\|\| = 0\.88\d*, sum term 0\.49\d*, "
        r"total 1\.37\d* >= 1; the MFE is computed anyway and its residual reported "
        r"\(the condition is sufficient, not necessary\)",
        str(w.message),
    )


def test_assumption_warning_is_attributed_to_the_caller():
    with pytest.warns(AssumptionWarning) as record:
        mean_field_equilibrium(paper_types(), 20)
    assert [w.filename for w in record if w.category is AssumptionWarning] == [__file__]


def test_equilibrium_reports_the_condition_for_its_weights():
    (a1, s1), (a2, s2) = (assumption_terms(t) for t in contracting_types())
    eq = mean_field_equilibrium(contracting_types(), 5, weights=[0.8, 0.2])
    assert eq.assumption.sum_term == pytest.approx(0.8 * s1 + 0.2 * s2, rel=1e-9)
    assert eq.assumption.value == pytest.approx(max(a1, a2) + 0.8 * s1 + 0.2 * s2, rel=1e-9)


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
    assert (eq.method, eq.tail, eq.horizon) == (method, tail, 500)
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


def test_results_are_read_only():
    # the gains are cached per type, and the equilibrium shares them: no caller may edit them in place
    eq = mean_field_equilibrium(vector_types(), 5)
    g = eq.gains[0]
    arrays = [eq.weights, eq.mu, eq.xbar, eq.g, eq.g_tail, eq.F, eq.G, g.K, g.K_1, g.K_2, g.A_cl, g.H]
    for a in arrays:
        with pytest.raises(ValueError, match="read-only"):
            a.flat[0] = 1.0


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
        np.testing.assert_allclose(eq.eigenvalues, [r], rtol=1e-9)
        np.testing.assert_allclose(eq.G, [[-q / (1 - a * r)]], rtol=1e-9)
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


def test_a_single_type_has_weight_one_whatever_its_share():
    for types in (AgentType(A=0.5, share=0.3), [AgentType(A=0.5, share=0.3)]):
        _, w = resolve_types(types)
        assert w.tolist() == [1.0]


def test_weights_of_any_shape_are_read_flat():
    _, w = resolve_types(paper_types(), np.array([[0.5], [0.25], [0.25]]))
    assert w.tolist() == [0.5, 0.25, 0.25]
    # any real numbers, read as floats
    _, w = resolve_types(paper_types(), [Fraction(1, 2), Fraction(1, 4), Fraction(1, 4)])
    assert w.dtype == np.float64 and w.tolist() == [0.5, 0.25, 0.25]


@pytest.mark.parametrize(
    "weights, message",
    [
        ([0.5, 0.5], "weights must have one entry per type (3), got (2,)"),
        (np.full((3, 3), 1 / 9), "weights must have one entry per type (3), got (3, 3)"),
        (0.5, "weights must have one entry per type (3), got ()"),
        ([0.5, 0.3, 0.3], "[0.5, 0.3, 0.3]"),
        ([-0.5, 1.0, 0.5], "[-0.5, 1.0, 0.5]"),
        ([np.nan, 0.5, 0.5], "[nan, 0.5, 0.5]"),
        ([np.inf, 0.5, 0.5], "[inf, 0.5, 0.5]"),
        ([0.5, 0.25, 0.25 + 2e-9], f"{[0.5, 0.25, 0.25 + 2e-9]}"),
    ],
)
def test_weights_are_checked(weights, message):
    if message.startswith("["):
        message = (
            f"weights (population shares P(phi)) must be >= 0 and sum to 1, got {message}; "
            "pass weights= explicitly for types whose shares do not"
        )
    with pytest.raises(ValueError) as info:
        resolve_types(paper_types(), weights)
    assert str(info.value) == message


def test_weights_summing_to_one_within_1e_9_are_normalised():
    _, w = resolve_types(paper_types(), [0.5, 0.25, 0.25 + 5e-10])
    np.testing.assert_allclose(w, np.array([0.5, 0.25, 0.25 + 5e-10]) / (1 + 5e-10), rtol=1e-15)
    assert w.sum() == pytest.approx(1.0, abs=1e-15)


def test_types_must_all_be_agent_types():
    prefix = "types must be a Network, an AgentType or a sequence of them, got "
    with pytest.raises(TypeError) as info:
        resolve_types([])
    assert str(info.value) == prefix + "()"
    t = AgentType(A=0.5)
    with pytest.raises(TypeError) as info:
        resolve_types([t, "v2"])
    assert str(info.value) == prefix + repr((t, "v2"))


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


@pytest.mark.parametrize(
    "horizon, error, message",
    [
        (0, ValueError, "horizon must be >= 1, got 0"),
        (2.5, TypeError, "horizon must be an integer, got 2.5"),
        ("3", TypeError, "horizon must be an integer, got '3'"),
    ],
)
def test_horizon_is_checked(horizon, error, message):
    with pytest.raises(error) as info:
        mean_field_equilibrium(paper_types(), horizon)
    assert str(info.value) == message


def test_a_one_slot_horizon_is_allowed():
    # one stable type: the stacked form is F = A (test_single_scalar_type_closed_form), so mu_k = 4 * 0.6^k
    eq = mean_field_equilibrium(AgentType(A=0.6, B=0.4, Q=2.0, R=1.5, x0_mean=4.0), 1)
    np.testing.assert_allclose(eq.mu[:, 0], [4.0, 2.4], rtol=1e-9)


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


def test_direct_solve_counts_no_iteration():
    for t in (paper_types(), AgentType(A=0.5, Q=1.0, x0_mean=2.0)):
        assert mean_field_equilibrium(t, 10).iterations == 0


@pytest.mark.slow
def test_picard_stops_at_100000_iterations_by_default(quiet_assumption):
    # x0_mean = 0 and tol = 0: every change is exactly 0, not < 0, so only the cap stops it
    t = AgentType(A=0.5, Q=1.0, x0_mean=0.0)
    with pytest.warns(RuntimeWarning, match=r"^Picard iteration did not reach tol = 0 in 100000 iterations"):
        eq = mean_field_equilibrium(t, 1, method="picard", tol=0.0)
    assert eq.iterations == 100_000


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


# ------------------------------------------------------------------------------ stacked form guards
# The guards below check the ordered QZ (and the DARE solver) that stacked_form (dare_gains) relies
# on. Genuine types give an accurate decomposition whose stable subspace is a graph over the means,
# so the tests hand the code a decomposition edited at one point and check the guard's response.


REAL_ORDQZ = scipy.linalg.ordqz


def edit_ordqz(monkeypatch, edit):
    """Make scipy's ordqz return its true result (AA, BB, alpha, beta, Q, Z) passed through ``edit``."""

    def ordqz(*args, **kwargs):
        AA, BB, alpha, beta, Qq, Z = REAL_ORDQZ(*args, **kwargs)
        return edit(AA.copy(), BB.copy(), alpha.copy(), beta.copy(), Qq.copy(), Z.copy())

    monkeypatch.setattr(scipy.linalg, "ordqz", ordqz)


def pencil_message(n_stable, n_unit, d):
    return (
        f"the MFE pencil has {n_stable} eigenvalues strictly inside the unit circle and {n_unit} on it, {d} "
        "needed: no decaying stationary stacked form exists for these types (use tail='truncate' for a finite "
        "horizon)"
    )


def test_pencil_message_counts_only_eigenvalues_on_the_unit_circle():
    # A = diag(1, 0.5), decoupled: the integrator mode keeps its pencil eigenvalues at 1 (twice, see
    # the single integrator type above); the stable mode has F = A = 0.5 and its co-state 1 / 0.5 = 2,
    # which are neither inside nor on the circle within 1e-9
    t = AgentType(
        A=np.diag([1.0, 0.5]),
        B=np.eye(2),
        C_W=np.eye(2),
        Q=np.eye(2),
        R=np.eye(2),
        x0_mean=[1.0, 1.0],
        x0_cov=np.eye(2),
    )
    with pytest.raises(ValueError, match=f"^{re.escape(pencil_message(1, 2, 2))}$"):
        stacked_form(t)


def test_a_pencil_eigenvalue_exactly_the_tolerance_inside_the_circle_is_not_stable(monkeypatch):
    t = AgentType(A=1.2)  # one stable and one unstable pencil eigenvalue; ordqz puts the stable first
    ref = stacked_form(t)
    bound = 1.0 - mfe.UNIT_CIRCLE_TOL

    def at(modulus):
        def edit(AA, BB, alpha, beta, Qq, Z):
            alpha[0], beta[0] = modulus, 1.0
            return AA, BB, alpha, beta, Qq, Z

        return edit

    # exactly at the bound: not strictly inside, and within the tolerance of the circle
    edit_ordqz(monkeypatch, at(bound))
    with pytest.raises(ValueError, match=f"^{re.escape(pencil_message(0, 1, 1))}$"):
        stacked_form(t)
    # one float below: stable, and the (unedited) subspace gives the true stacked form
    edit_ordqz(monkeypatch, at(np.nextafter(bound, 0.0)))
    sf = stacked_form(t)
    np.testing.assert_array_equal(sf.F, ref.F)
    np.testing.assert_array_equal(sf.G, ref.G)


def test_an_undetermined_pencil_eigenvalue_counts_as_unstable_without_a_warning(monkeypatch):
    # alpha = beta = 0 (a singular pencil): the eigenvalue 0/0 is neither inside nor on the circle
    def edit(AA, BB, alpha, beta, Qq, Z):
        alpha[0], beta[0] = 0.0, 0.0
        return AA, BB, alpha, beta, Qq, Z

    edit_ordqz(monkeypatch, edit)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match=f"^{re.escape(pencil_message(0, 0, 1))}$"):
            stacked_form(AgentType(A=1.2))


def rebased_stable_subspace(scale):
    """An ordqz edit that keeps the stable subspace but gives it the basis [D; G D], D = diag(scale, 1, ...),
    G = Z21 Z11^-1 of the true basis: cond(Z11) = scale exactly."""

    def edit(AA, BB, alpha, beta, Qq, Z):
        d = Z.shape[0] // 2
        G = Z[d:, :d] @ np.linalg.inv(Z[:d, :d])
        D = np.diag([scale] + [1.0] * (d - 1))
        Z[:d, :d], Z[d:, :d] = D, G @ D
        return AA, BB, alpha, beta, Qq, Z

    return edit


NOT_A_GRAPH = (
    "the stable deflating subspace of the MFE pencil is not a graph over the type means (Z11 singular): "
    "no stacked form g = G xbar"
)


def test_stacked_form_accepts_a_stable_basis_with_condition_number_exactly_1e12(monkeypatch):
    types = paper_types()
    ref = stacked_form(types)
    assert np.linalg.cond(np.diag([1e12, 1.0, 1.0])) == 1e12
    edit_ordqz(monkeypatch, rebased_stable_subspace(1e12))
    sf = stacked_form(types)
    # a change of basis of the same subspace: the same G and F up to rounding
    np.testing.assert_allclose(sf.G, ref.G, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(sf.F, ref.F, rtol=1e-12, atol=1e-14)


def test_stacked_form_rejects_a_stable_basis_conditioned_beyond_1e12(monkeypatch):
    edit_ordqz(monkeypatch, rebased_stable_subspace(np.nextafter(1e12, np.inf)))
    with pytest.raises(ValueError, match=f"^{re.escape(NOT_A_GRAPH)}$"):
        stacked_form(paper_types())


def test_stacked_form_rejects_a_stable_subspace_that_is_not_a_graph(monkeypatch):
    # the first stable basis vector has no mean part: Z11 is singular
    def edit(AA, BB, alpha, beta, Qq, Z):
        d = Z.shape[0] // 2
        Z[:d, 0] = 0.0
        return AA, BB, alpha, beta, Qq, Z

    edit_ordqz(monkeypatch, edit)
    with pytest.raises(ValueError, match=f"^{re.escape(NOT_A_GRAPH)}$"):
        stacked_form(paper_types())


def replace_stacked_doubling(monkeypatch, g):
    """The stacked form's doubling iteration (not the DARE's, which is symmetric) returns G = [[g]]."""
    real = mfe.doubling

    def doubling(*args, symmetric=False, **kwargs):
        return real(*args, symmetric=True, **kwargs) if symmetric else np.array([[g]])

    monkeypatch.setattr(mfe, "doubling", doubling)


@pytest.mark.parametrize(
    "q, g, accepted",
    [
        # A = 0: A_cl = 0 and F = 0 exactly, so the backward equation's residual is |Q + G|
        (1e-8, -2e-8, True),  # residual exactly 1e-8 = 1e-8 * max(1, |G|): accepted
        (1e-8, np.nextafter(-2e-8, -1.0), False),  # one float more
        (1e-8, -2.5e-8, False),  # |G| < 1: the tolerance is 1e-8, not 1e-8 * 2
        (4.0, -4.0 - 2e-8, True),  # |G| > 1: the tolerance is 1e-8 |G|, about 4e-8
        (4.0, -4.0 - 5e-8, False),
        (1.0, -1.001, False),
        (1.0, np.nan, False),
    ],
)
def test_stacked_form_residual_tolerance_is_1e_8_times_max_of_1_and_g(monkeypatch, q, g, accepted):
    t = AgentType(A=0.0, Q=q)
    residual = abs(-q - g)
    assert bool(residual <= 1e-8 * max(1.0, abs(g))) == accepted
    replace_stacked_doubling(monkeypatch, g)
    if accepted:
        sf = stacked_form(t)
        assert sf.G[0, 0] == g and sf.F[0, 0] == 0.0
    else:
        with pytest.raises(ValueError) as info:
            stacked_form(t)
        assert str(info.value) == f"the stacked MFE form is inaccurate (residual {residual:.3g})"


@pytest.mark.parametrize(
    "q, k, accepted",
    [
        # A = 0: A_cl = 0 whatever K, and the Riccati residual is |Q - K|
        (1e-8, 2e-8, True),  # residual exactly 1e-8 = 1e-8 * max(1, |K|): accepted
        (1e-8, np.nextafter(2e-8, 1.0), False),
        (1e-8, 2.5e-8, False),  # |K| < 1: the tolerance is 1e-8, not 1e-8 * 2
        (4.0, 4.0 + 2e-8, True),  # |K| > 1: the tolerance is 1e-8 |K|
        (4.0, 4.0 + 5e-8, False),
        (1.0, 1.001, False),
    ],
)
def test_dare_residual_tolerance_is_1e_8_times_max_of_1_and_k(monkeypatch, q, k, accepted):
    residual = abs(q - k)
    assert bool(residual <= 1e-8 * max(1.0, k)) == accepted
    monkeypatch.setattr(mfe, "doubling", lambda *args, **kwargs: np.array([[k]]))
    if accepted:
        g = dare_gains(0.0, 1.0, q, 1.0, "z")
        assert g.K[0, 0] == k and g.A_cl[0, 0] == 0.0
    else:
        with pytest.raises(ValueError) as info:
            dare_gains(0.0, 1.0, q, 1.0, "z")
        assert str(info.value) == (
            f"type z: the DARE solution is not stabilising (rho(A_cl) = 0, Riccati residual {residual:.3g}); "
            "check that (A, Q^(1/2)) is detectable"
        )
