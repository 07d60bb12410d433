"""Arithmetic whose bits are the same on every CPU (docs/design.md, "Identical results").

numpy's float64 ``exp``/``log``/``power`` dispatch to AVX-512 code where the CPU has it, BLAS
picks its dot-product kernel per CPU, and glibc's libm picks an FMA variant where it exists: each
gives other last bits on other machines. What the package computes goes through this module
instead. Every function here is built from IEEE-754 operations that round exactly once each
(+, -, *, /, sqrt, and the exact frexp/ldexp), applied elementwise by numpy in a fixed order:
no fused multiply-add, no reduction whose order depends on vector width.

- ``exp``, ``log``, ``log1p``, ``atan``: fdlibm's algorithms (Sun Microsystems, 1993), error
  below one ulp (``log1p`` a few ulps), vectorised;
- ``ipow``: integer powers by repeated squaring (numbers, arrays, square matrices);
- ``matmul``, ``dot``, ``weighted_sum``: products and sums accumulated in index order;
- ``solve``, ``inv``: Gaussian elimination with partial pivoting; ``psd_factor``: S S^T = M;
- ``student_t_quantile``: the t distribution's quantile from its closed-form CDF (integer df);
- ``line_fit``: the least-squares line y = slope x + intercept.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = [
    "exp",
    "log",
    "log1p",
    "atan",
    "ipow",
    "matrix_power",
    "matmul",
    "dot",
    "weighted_sum",
    "solve",
    "inv",
    "psd_factor",
    "student_t_quantile",
    "line_fit",
]

_LN2_HI = 6.93147180369123816490e-01  # ln 2 with 32 trailing zero bits: k * _LN2_HI is exact
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e00
_SQRT_HALF = 0.70710678118654752440
_EXP_MAX = 7.09782712893383973096e02  # exp overflows above
_EXP_MIN = -7.45133219101941108420e02  # and underflows to 0 below
_EXP_P = (
    1.66666666666666019037e-01,
    -2.77777777770155933842e-03,
    6.61375632143793436117e-05,
    -1.65339022054652515390e-06,
    4.13813679705723846039e-08,
)
_LOG_LG = (
    6.666666666666735130e-01,
    3.999999999940941908e-01,
    2.857142874366239149e-01,
    2.222219843214978396e-01,
    1.818357216161805012e-01,
    1.531383769920937332e-01,
    1.479819860511658591e-01,
)
_ATAN_HI = (
    4.63647609000806093515e-01,
    7.85398163397448278999e-01,
    9.82793723247329054082e-01,
    1.57079632679489655800e00,
)
_ATAN_LO = (
    2.26987774529616870924e-17,
    3.06161699786838301793e-17,
    1.39033110312309984516e-17,
    6.12323399573676603587e-17,
)
_ATAN_T = (
    3.33333333333329318027e-01,
    -1.99999999998764832476e-01,
    1.42857142725034663711e-01,
    -1.11111104054623557880e-01,
    9.09088713343650656196e-02,
    -7.69187620504482999495e-02,
    6.66107313738753120669e-02,
    -5.83357013379057348645e-02,
    4.97687799461593236017e-02,
    -3.65315727442169155270e-02,
    1.62858201153657823623e-02,
)


def _out(x: np.ndarray, scalar: bool):
    return float(x) if scalar else x


def exp(x):
    """e^x (float64), fdlibm's e_exp: x = k ln2 + r, a rational approximation on r."""
    scalar = np.ndim(x) == 0
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        k = np.rint(x * _INV_LN2)
        k = np.where(np.isfinite(k), k, 0.0)
        hi = x - k * _LN2_HI
        lo = k * _LN2_LO
        r = hi - lo
        t = r * r
        p = _EXP_P
        c = r - t * (p[0] + t * (p[1] + t * (p[2] + t * (p[3] + t * p[4]))))
        y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi)
        out = np.ldexp(y, k.astype(np.int64))
        out = np.where(x > _EXP_MAX, np.inf, np.where(x < _EXP_MIN, 0.0, out))
        out = np.where(np.isnan(x), np.nan, out)
    return _out(out, scalar)


def log(x):
    """Natural logarithm (float64), fdlibm's e_log: x = 2^k (1 + f), log(1 + f) by a series in
    s = f / (2 + f). log(0) = -inf, log(x < 0) = nan, log(inf) = inf."""
    scalar = np.ndim(x) == 0
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        m, e = np.frexp(np.where(np.isfinite(x) & (x > 0), x, 1.0))  # m in [0.5, 1)
        low = m < _SQRT_HALF
        m = np.where(low, 2.0 * m, m)  # 1 + f in [sqrt(1/2), sqrt(2))
        k = (e - low).astype(np.float64)
        f = m - 1.0
        s = f / (2.0 + f)
        z = s * s
        w = z * z
        lg = _LOG_LG
        t1 = w * (lg[1] + w * (lg[3] + w * lg[5]))
        t2 = z * (lg[0] + w * (lg[2] + w * (lg[4] + w * lg[6])))
        R = t2 + t1
        hfsq = 0.5 * f * f
        out = k * _LN2_HI - ((hfsq - (s * (hfsq + R) + k * _LN2_LO)) - f)
        out = np.where(x == 0.0, -np.inf, out)
        out = np.where((x < 0.0) | np.isnan(x), np.nan, out)
        out = np.where(x == np.inf, np.inf, out)
    return _out(out, scalar)


def log1p(x):
    """log(1 + x), accurate for small x: log(u) x / (u - 1) with u = 1 + x (exact where u = 1)."""
    scalar = np.ndim(x) == 0
    x = np.asarray(x, dtype=np.float64)
    u = 1.0 + x
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(u == 1.0, x, log(u) * (x / np.where(u == 1.0, 1.0, u - 1.0)))
        out = np.where(x == np.inf, np.inf, out)
    return _out(out, scalar)


def atan(x):
    """arctan(x) (float64), fdlibm's s_atan: reduce |x| to [0, 7/16], then a polynomial."""
    scalar = np.ndim(x) == 0
    x = np.asarray(x, dtype=np.float64)
    ax = np.abs(x)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        band = np.searchsorted(np.array([0.4375, 0.6875, 1.1875, 2.4375]), ax, side="right") - 1  # -1 .. 3
        r = np.select(
            [band == 0, band == 1, band == 2, band == 3],
            [(2.0 * ax - 1.0) / (2.0 + ax), (ax - 1.0) / (ax + 1.0), (ax - 1.5) / (1.0 + 1.5 * ax), -1.0 / ax],
            ax,
        )
        z = r * r
        w = z * z
        a = _ATAN_T
        s1 = z * (a[0] + w * (a[2] + w * (a[4] + w * (a[6] + w * (a[8] + w * a[10])))))
        s2 = w * (a[1] + w * (a[3] + w * (a[5] + w * (a[7] + w * a[9]))))
        i = np.clip(band, 0, 3)
        hi, lo = np.array(_ATAN_HI)[i], np.array(_ATAN_LO)[i]
        out = np.where(band < 0, r - r * (s1 + s2), hi - ((r * (s1 + s2) - lo) - r))
        out = np.where(ax == np.inf, _ATAN_HI[3], out)
        out = np.where(np.isnan(x), np.nan, np.copysign(out, x))
    return _out(out, scalar)


def ipow(x, k: int):
    """x^k, elementwise, for an integer k >= 0 by repeated squaring (``np.power`` and ``**``
    call CPU-specific code); for a matrix power, :func:`matrix_power`."""
    k = int(k)
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    scalar = np.ndim(x) == 0
    base = np.asarray(x, dtype=np.float64)
    result = np.ones_like(base)
    with np.errstate(over="ignore", invalid="ignore"):
        while k:
            if k & 1:
                result = result * base
            k >>= 1
            if k:
                base = base * base
    return _out(result, scalar)


def matrix_power(a, k: int) -> np.ndarray:
    """A^k of a square matrix by repeated squaring, every product by :func:`matmul`."""
    k = int(k)
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    base = np.asarray(a, dtype=np.float64)
    result = np.eye(base.shape[-1])
    while k:
        if k & 1:
            result = matmul(result, base)
        k >>= 1
        if k:
            base = matmul(base, base)
    return result


def matmul(*factors) -> np.ndarray:
    """The product of the factors, left to right, like ``a @ b @ ...`` (batch axes broadcast;
    a 1-d first factor is a row, a 1-d later one a column), each entry summed in index order."""
    if not factors:
        raise TypeError("matmul needs at least one factor")
    out = np.asarray(factors[0], dtype=np.float64)
    for b in factors[1:]:
        out = _matmul2(out, np.asarray(b, dtype=np.float64))
    return out


def _matmul2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    row, col = a.ndim == 1, b.ndim == 1
    a2 = a[None, :] if row else a
    b2 = b[:, None] if col else b
    if a2.shape[-1] != b2.shape[-2]:
        raise ValueError(f"matmul: shapes {a.shape} and {b.shape} do not align")
    with np.errstate(over="ignore", invalid="ignore"):
        out = a2[..., :, 0:1] * b2[..., 0:1, :]
        for k in range(1, a2.shape[-1]):
            out = out + a2[..., :, k : k + 1] * b2[..., k : k + 1, :]
    if col:
        out = out[..., 0]
    if row:
        out = out[..., 0, :] if not col else out[..., 0]
    return out


def dot(x, y) -> float:
    """sum_i x_i y_i of two 1-d sequences, added in index order (BLAS picks its order per CPU)."""
    x, y = np.asarray(x, dtype=np.float64).reshape(-1), np.asarray(y, dtype=np.float64).reshape(-1)
    if x.shape != y.shape:
        raise ValueError(f"dot: lengths {x.size} and {y.size} differ")
    total = 0.0
    for a, b in zip(x.tolist(), y.tolist()):
        total += a * b
    return total


def weighted_sum(weights, x, axis: int = 0) -> np.ndarray:
    """sum_p weights[p] x[..., p, ...] along ``axis`` of ``x``, added in index order."""
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    x = np.moveaxis(np.asarray(x, dtype=np.float64), axis, 0)
    if x.shape[0] != w.size:
        raise ValueError(f"weighted_sum: {w.size} weights for an axis of length {x.shape[0]}")
    out = w[0] * x[0]
    for p in range(1, w.size):
        out = out + w[p] * x[p]
    return out


def solve(a, b) -> np.ndarray:
    """x with a x = b for a square a (b a vector or a matrix of columns): Gaussian elimination
    with partial pivoting. ``numpy.linalg.LinAlgError`` when a is singular."""
    a = np.array(a, dtype=np.float64)
    b = np.array(b, dtype=np.float64)
    n = a.shape[0]
    if a.shape != (n, n) or b.shape[0] != n:
        raise ValueError(f"solve: a must be square and b have {a.shape[0]} rows, got {a.shape} and {b.shape}")
    vector = b.ndim == 1
    M = np.concatenate([a, b[:, None] if vector else b], axis=1)
    for j in range(n):
        p = j + int(np.argmax(np.abs(M[j:, j])))
        if not M[p, j] != 0.0:  # zero or nan
            raise np.linalg.LinAlgError("Singular matrix")
        if p != j:
            M[[j, p]] = M[[p, j]]
        f = M[j + 1 :, j] / M[j, j]
        M[j + 1 :, j:] -= f[:, None] * M[j, j:]
    x = np.empty((n, M.shape[1] - n))
    for i in range(n - 1, -1, -1):
        s = M[i, n:].copy()
        for j in range(i + 1, n):
            s -= M[i, j] * x[j]
        x[i] = s / M[i, i]
    return x[:, 0] if vector else x


def inv(a) -> np.ndarray:
    """a^-1 by :func:`solve`."""
    a = np.asarray(a, dtype=np.float64)
    return solve(a, np.eye(a.shape[0]))


def psd_factor(m) -> np.ndarray:
    """A lower-triangular S with S S^T = m for a symmetric positive semi-definite m (Cholesky; a
    pivot at or below 1e-14 of the largest diagonal entry gives a zero column)."""
    m = np.asarray(m, dtype=np.float64)
    n = m.shape[0]
    S = np.zeros((n, n))
    tol = 1e-14 * max(float(np.max(np.abs(np.diag(m)))), 0.0)
    for j in range(n):
        d = float(m[j, j])
        for k in range(j):
            d -= S[j, k] * S[j, k]
        if d <= tol:
            continue
        S[j, j] = np.sqrt(d)
        for i in range(j + 1, n):
            s = float(m[i, j])
            for k in range(j):
                s -= S[i, k] * S[j, k]
            S[i, j] = s / S[j, j]
    return S


def _t_cdf_upper(t: float, df: int) -> float:
    """P(|T| <= t) for T ~ Student t with integer df (Abramowitz and Stegun 26.7.3-4)."""
    c2 = df / (df + t * t)  # cos^2 theta, theta = atan(t / sqrt(df))
    s = t / np.sqrt(df + t * t)  # sin theta
    # the finite series 1 + r_1 c2 + r_1 r_2 c2^2 + ..., added from its smallest term up
    if df % 2 == 0:
        ratios = [(2 * j - 1) / (2 * j) for j in range(1, df // 2)]
    else:
        ratios = [(2 * j) / (2 * j + 1) for j in range(1, (df - 1) // 2)]
    terms = [1.0]
    for r in ratios:
        terms.append(terms[-1] * r * c2)
    series = 0.0
    for term in reversed(terms):
        series += term
    if df % 2 == 0:
        return s * series
    theta = atan(t / np.sqrt(df))
    if df == 1:
        return 2.0 * theta / np.pi
    return 2.0 / np.pi * (theta + s * np.sqrt(c2) * series)


@lru_cache(maxsize=1024)
def student_t_quantile(q: float, df: int) -> float:
    """The q-quantile (0.5 < q < 1) of Student's t with integer df >= 1: bisection on the CDF to
    adjacent floats, so that the answer is a function of (q, df) alone."""
    df = int(df)
    if df < 1:
        raise ValueError(f"df must be an integer >= 1, got {df}")
    if not 0.5 < q < 1.0:
        raise ValueError(f"q must be in (0.5, 1), got {q!r}")
    target = 2.0 * q - 1.0
    lo, hi = 0.0, 1.0
    while _t_cdf_upper(hi, df) < target:
        lo, hi = hi, 2.0 * hi
        if hi > 1e300:
            raise ValueError(f"the {q} quantile of t with {df} degrees of freedom overflows float64")
    while (mid := 0.5 * (lo + hi)) not in (lo, hi):
        if _t_cdf_upper(mid, df) < target:
            lo = mid
        else:
            hi = mid
    return hi


def line_fit(x, y) -> tuple[float, float]:
    """(slope, intercept) of the least-squares line through (x_i, y_i), sums in index order."""
    x, y = np.asarray(x, dtype=np.float64).reshape(-1), np.asarray(y, dtype=np.float64).reshape(-1)
    if x.size != y.size or x.size < 2:
        raise ValueError(f"line_fit needs two or more (x, y) pairs, got {x.size} and {y.size} values")
    ones = np.ones_like(x)
    xm, ym = dot(x, ones) / x.size, dot(y, ones) / y.size
    dx, dy = x - xm, y - ym
    sxx = dot(dx, dx)
    if sxx == 0.0:
        raise ValueError("line_fit: every x is the same")
    slope = dot(dx, dy) / sxx
    return slope, ym - slope * xm
