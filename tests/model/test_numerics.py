"""The CPU-independent arithmetic against numpy, SciPy and exact rationals.

numpy's and libm's results are the independent reference here: within an ulp or two of them,
whatever CPU they came from. The exact cases (powers, sums, solves) use fractions.Fraction.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st

from matbp_envs.model import numerics as nm

finite = st.floats(allow_nan=False, allow_infinity=False)


def ulps(got, want) -> np.ndarray:
    got, want = np.asarray(got, float), np.asarray(want, float)
    return np.abs(got - want) / np.spacing(np.maximum(np.abs(want), np.finfo(float).tiny))


RNG = np.random.default_rng(12345)
EXP_ARGS = np.concatenate([RNG.uniform(-745, 709, 20000), RNG.normal(0, 1, 20000), RNG.uniform(-1e-9, 1e-9, 200)])
LOG_ARGS = np.concatenate([np.exp(RNG.uniform(-740, 709, 20000)), RNG.uniform(0.5, 2.0, 20000), [5e-324, 1e-310]])


def test_exp_within_one_ulp_of_numpy():
    assert ulps(nm.exp(EXP_ARGS), np.exp(EXP_ARGS)).max() <= 1.0


def test_log_within_one_ulp_of_numpy():
    assert ulps(nm.log(LOG_ARGS), np.log(LOG_ARGS)).max() <= 1.0


def test_log1p_within_two_ulps_of_numpy():
    x = np.concatenate(
        [RNG.uniform(-0.999, 10.0, 20000), RNG.uniform(-1e-12, 1e-12, 200), np.exp(RNG.uniform(-30, 30, 5000))]
    )
    assert ulps(nm.log1p(x), np.log1p(x)).max() <= 2.0


def test_atan_within_one_ulp_of_numpy():
    x = np.concatenate([RNG.normal(0, 3, 20000), np.exp(RNG.uniform(-40, 40, 5000)), [0.4375, 0.6875, 1.1875, 2.4375]])
    x = np.concatenate([x, -x])
    assert ulps(nm.atan(x), np.arctan(x)).max() <= 1.0


def test_special_values():
    assert nm.exp(0.0) == 1.0 and nm.exp(-np.inf) == 0.0 and nm.exp(np.inf) == np.inf and np.isnan(nm.exp(np.nan))
    assert nm.exp(710.0) == np.inf and nm.exp(-746.0) == 0.0
    assert nm.log(1.0) == 0.0 and nm.log(0.0) == -np.inf and nm.log(np.inf) == np.inf
    assert np.isnan(nm.log(-1.0)) and np.isnan(nm.log(np.nan))
    assert nm.log1p(-1.0) == -np.inf and nm.log1p(np.inf) == np.inf and nm.log1p(1e-300) == 1e-300
    assert nm.atan(np.inf) == np.pi / 2 and nm.atan(-np.inf) == -np.pi / 2 and math.copysign(1, nm.atan(-0.0)) == -1


def test_scalars_in_scalars_out_arrays_keep_their_shape():
    assert type(nm.exp(1.0)) is float and type(nm.log(2)) is float and type(nm.atan(1.0)) is float
    assert nm.exp(np.zeros((2, 3))).shape == (2, 3) and nm.log1p(np.ones(4)).shape == (4,)


@given(st.floats(0.0, 4.0), st.integers(0, 200))
def test_ipow_is_the_power_to_k_ulps(x, k):
    # each squaring doubles the relative error it inherits: about k roundings' worth in all
    want = float(Fraction(x) ** k) if x else float(k == 0)
    got = nm.ipow(x, k)
    assert got == want or ulps(got, want) <= 2 * k


def test_ipow_is_exact_on_exact_powers_and_refuses_negative_k():
    assert nm.ipow(np.array([2.0, 0.5, -3.0]), 10).tolist() == [1024.0, 2.0**-10, 59049.0]
    assert nm.ipow(7.0, 0) == 1.0
    with pytest.raises(ValueError, match="k must be >= 0"):
        nm.ipow(2.0, -1)


def exact_matmul(a, b):
    return [
        [sum(Fraction(a[i][k]) * Fraction(b[k][j]) for k in range(len(b))) for j in range(len(b[0]))]
        for i in range(len(a))
    ]


@settings(max_examples=50)
@given(st.integers(1, 4), st.integers(1, 4), st.integers(1, 4), st.randoms(use_true_random=False))
def test_matmul_on_small_integers_is_exact(n, k, m, rnd):
    a = [[rnd.randint(-50, 50) for _ in range(k)] for _ in range(n)]
    b = [[rnd.randint(-50, 50) for _ in range(m)] for _ in range(k)]
    assert nm.matmul(np.array(a, float), np.array(b, float)).tolist() == [
        [float(v) for v in row] for row in exact_matmul(a, b)
    ]


def test_matmul_shapes_follow_the_matmul_operator():
    a, b, v = RNG.normal(size=(3, 4)), RNG.normal(size=(4, 2)), RNG.normal(size=4)
    batch = RNG.normal(size=(5, 3, 4))
    for got, want in (
        (nm.matmul(a, b), a @ b),
        (nm.matmul(a, v), a @ v),
        (nm.matmul(v, b), v @ b),
        (nm.matmul(v, v), v @ v),
        (nm.matmul(batch, b), batch @ b),
        (nm.matmul(a, b, b.T), a @ b @ b.T),
    ):
        assert np.shape(got) == np.shape(want)
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
    with pytest.raises(ValueError, match="do not align"):
        nm.matmul(a, a)


def test_matrix_power_against_repeated_products():
    a = RNG.normal(size=(3, 3)) / 2
    want = np.eye(3)
    for k in range(9):
        np.testing.assert_allclose(nm.matrix_power(a, k), want, rtol=1e-12, atol=1e-14)
        want = want @ a


def test_dot_and_weighted_sum_add_in_index_order():
    # (1e16 + 1) - 1e16 is 0 (1e16 + 1 rounds to 1e16) and (1e16 - 1e16) + 1 is 1: the order shows
    assert nm.dot([1e16, 1.0, -1e16], [1.0, 1.0, 1.0]) == 0.0
    assert nm.dot([1e16, -1e16, 1.0], [1.0, 1.0, 1.0]) == 1.0
    x = RNG.normal(size=(4, 3, 2))
    np.testing.assert_allclose(nm.weighted_sum([0.1, 0.2, 0.7], x, axis=1), np.einsum("p,kpi->ki", [0.1, 0.2, 0.7], x))
    with pytest.raises(ValueError, match="lengths 2 and 3"):
        nm.dot([1, 2], [1, 2, 3])


@settings(max_examples=40)
@given(st.integers(1, 5), st.randoms(use_true_random=False))
def test_solve_against_exact_rationals(n, rnd):
    a = [[rnd.randint(-9, 9) for _ in range(n)] for _ in range(n)]
    for i in range(n):
        a[i][i] += 40  # well conditioned
    b = [rnd.randint(-9, 9) for _ in range(n)]
    x = nm.solve(np.array(a, float), np.array(b, float))
    # the exact residual of the float answer is at rounding level
    res = [sum(Fraction(a[i][j]) * Fraction(x[j]) for j in range(n)) - b[i] for i in range(n)]
    assert max(abs(float(r)) for r in res) < 1e-12


def test_solve_matrix_right_side_and_singular():
    a = RNG.normal(size=(4, 4))
    b = RNG.normal(size=(4, 3))
    np.testing.assert_allclose(nm.solve(a, b), np.linalg.solve(a, b), rtol=1e-10)
    np.testing.assert_allclose(nm.inv(a) @ a, np.eye(4), atol=1e-12)
    with pytest.raises(np.linalg.LinAlgError, match="Singular"):
        nm.solve([[1.0, 2.0], [2.0, 4.0]], [1.0, 1.0])


def test_psd_factor_reproduces_the_matrix_and_is_cholesky_when_definite():
    g = RNG.normal(size=(3, 3))
    m = g @ g.T + 0.1 * np.eye(3)
    np.testing.assert_allclose(nm.psd_factor(m), np.linalg.cholesky(m), rtol=1e-12)
    singular = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 2.0]])  # rank 2
    s = nm.psd_factor(singular)
    np.testing.assert_allclose(s @ s.T, singular, atol=1e-15)
    assert nm.psd_factor(np.zeros((2, 2))).tolist() == [[0.0, 0.0], [0.0, 0.0]]


@pytest.mark.parametrize("df", [1, 2, 3, 4, 5, 7, 10, 31, 99, 256, 1000])
@pytest.mark.parametrize("q", [0.6, 0.95, 0.975, 0.995])
def test_student_t_quantile_against_scipy(q, df):
    assert nm.student_t_quantile(q, df) == pytest.approx(scipy.stats.t.ppf(q, df), rel=5e-13)


def test_student_t_quantile_refuses_bad_arguments():
    with pytest.raises(ValueError, match="df must be an integer >= 1"):
        nm.student_t_quantile(0.975, 0)
    with pytest.raises(ValueError, match=r"q must be in \(0.5, 1\)"):
        nm.student_t_quantile(0.4, 3)


def test_line_fit_against_the_normal_equations():
    x = RNG.uniform(0, 10, 30)
    y = 2.5 * x - 1.0 + RNG.normal(0, 0.1, 30)
    slope, intercept = nm.line_fit(x, y)
    want = np.linalg.lstsq(np.c_[x, np.ones_like(x)], y, rcond=None)[0]
    np.testing.assert_allclose([slope, intercept], want, rtol=1e-12)
    with pytest.raises(ValueError, match="every x is the same"):
        nm.line_fit([1.0, 1.0], [0.0, 1.0])
