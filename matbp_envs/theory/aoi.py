"""Age-of-information maths for one agent type (docs/theory.md §1.4, §3).

An agent of type (A, C_W) whose decoder last heard from it tau slots ago has expected squared
estimation error w(tau) = sum_{l=1..tau} tr((A^{l-1})^T A^{l-1} C_W) and costs c(tau) = tau w(tau)
per slot. Under the threshold policy a = 1{tau >= kappa} on an erasure channel with probability p:

- attempt rate          R(kappa) = 1 / (1 + kappa (1 - p))        (not the paper's R_0)
- cost per cycle        S(kappa) = sum_{t<kappa} c(t) + T(kappa),   T(k) = sum_{j>=0} p^j c(k + j)
- Lagrangian cost       J(kappa; lam) = (S(kappa) + lam / (1-p)) / (kappa + 1/(1-p))

T(k) is finite iff p rho(A)^2 < 1. Scalar types use closed forms (the paper's Appendix A has
p/(1-p^2) where the series gives p/(1-p)^2); matrix types an exact resolvent on the Kronecker lift.
Powers, products and solves go through :mod:`matbp_envs.model.numerics`, so that every table has
the same bits on every CPU.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.signal import lfilter

from matbp_envs.model import AgentType
from matbp_envs.model.numerics import ipow, matmul, matrix_power, solve

__all__ = [
    "weight",
    "cost",
    "tail_cost",
    "attempt_rate",
    "cycle_cost",
    "lagrangian_cost",
    "CostTable",
    "default_max_age",
    "cost_table",
]

# Largest slot cost the envs let an agent reach (their AoI saturates before it): finite with a
# wide margin in float64, even summed over 10^6 agents.
COST_CEILING = 1e100


def _error_increments(agent_type: AgentType, n: int) -> np.ndarray:
    """tr(A^l C_W (A^l)^T) for l = 0 .. n-1 (the growth of w), inf once it overflows."""
    A, P = agent_type.A, agent_type.C_W.copy()
    out = np.empty(n)
    with np.errstate(over="ignore", invalid="ignore"):
        for l in range(n):
            out[l] = np.trace(P)
            if not np.isfinite(out[l]):
                out[l:] = np.inf
                break
            P = matmul(A, P, A.T)
    return out


def weight(agent_type: AgentType, tau) -> np.ndarray:
    """w(tau), the expected squared estimation error at AoI tau (w(0) = 0)."""
    tau = np.asarray(tau)
    if np.any(tau < 0):
        raise ValueError(f"tau must be >= 0, got min {tau.min()}")
    if agent_type.is_scalar:
        a, cw = agent_type.A[0, 0] * agent_type.A[0, 0], agent_type.C_W[0, 0]
        with np.errstate(over="ignore", invalid="ignore"):
            if a == 1.0:
                return cw * tau.astype(float)
            if a == 0.0:
                return cw * (tau > 0)
            # sum_{l<tau} a^l: the geometric sum, a^tau by repeated squaring
            return cw * ((1.0 - _powers(a, tau)) / (1.0 - a))
    n = int(tau.max(initial=0))
    with np.errstate(over="ignore"):  # saturates at inf, as the scalar closed form does
        w = np.concatenate(([0.0], np.cumsum(_error_increments(agent_type, n))))
    return w[tau]


def _powers(a: float, tau: np.ndarray) -> np.ndarray:
    """a^tau for integer ages, elementwise, each by repeated squaring (inf once it overflows)."""
    out = np.ones(tau.shape)
    base, bits = a, tau.astype(np.int64)
    with np.errstate(over="ignore", invalid="ignore"):
        while np.any(bits):
            out = np.where(bits & 1, out * base, out)
            bits = bits >> 1
            base = base * base
    return out


def cost(agent_type: AgentType, tau) -> np.ndarray:
    """c(tau) = tau w(tau)."""
    tau = np.asarray(tau)
    with np.errstate(invalid="ignore", over="ignore"):
        c = tau * weight(agent_type, tau)
    return np.where(tau == 0, 0.0, c)


def _check_finite_tail(agent_type: AgentType, p: float) -> None:
    if p * agent_type.spectral_radius**2 >= 1.0:
        raise ValueError(
            f"type {agent_type.label}: p * rho(A)^2 = {p * agent_type.spectral_radius**2:.4g} >= 1, "
            "so sum_j p^j c(k + j) diverges and the relaxed cost is infinite"
        )


def tail_cost(agent_type: AgentType, p: float, k: int) -> float:
    """T(k) = sum_{j>=0} p^j c(k + j), exactly (closed form, or resolvent for matrix types)."""
    _check_finite_tail(agent_type, p)
    if p == 0.0:
        return float(cost(agent_type, k))
    if agent_type.is_scalar:
        a, cw = agent_type.A[0, 0] * agent_type.A[0, 0], agent_type.C_W[0, 0]
        q = 1 - p
        if a == 1.0:
            return cw * (k * k / q + 2 * k * p / (q * q) + p * (1 + p) / (q * q * q))
        pa = p * a
        qa = 1 - pa
        return cw / (1 - a) * (k / q + p / (q * q) - ipow(a, k) * (k / qa + pa / (qa * qa)))
    # y_j = (vec P_{k+j}, w(k+j)) follows y_{j+1} = M y_j; sum p^j (k+j) w_{k+j} via (I - pM)^-1.
    A, n = agent_type.A, agent_type.state_dim
    M = np.zeros((n * n + 1, n * n + 1))
    M[: n * n, : n * n] = np.kron(A, A)
    M[n * n, : n * n] = np.eye(n).reshape(-1)
    M[n * n, n * n] = 1.0
    Ak = matrix_power(A, k)
    y0 = np.concatenate((matmul(Ak, agent_type.C_W, Ak.T).reshape(-1), [weight(agent_type, k)]))
    I = np.eye(n * n + 1)
    Gy = solve(I - p * M, y0)
    total = k * Gy + p * matmul(M, solve(I - p * M, Gy))
    return float(total[-1])


def attempt_rate(kappa, p: float):
    """Attempts per slot of the threshold policy 1{tau >= kappa}: 1 / (1 + kappa (1 - p))."""
    return 1.0 / (1.0 + np.asarray(kappa) * (1.0 - p))


def cycle_cost(agent_type: AgentType, p: float, kappa: int) -> float:
    """S(kappa): expected cost of one renewal cycle of the threshold policy."""
    prefix = float(cost(agent_type, np.arange(kappa)).sum()) if kappa else 0.0
    return prefix + tail_cost(agent_type, p, kappa)


def lagrangian_cost(agent_type: AgentType, p: float, kappa: int, lam: float) -> float:
    """J(kappa; lam): average cost plus lam times the attempt rate, of threshold kappa."""
    a = 1.0 / (1.0 - p)
    return (cycle_cost(agent_type, p, kappa) + lam * a) / (kappa + a)


@dataclass(frozen=True, eq=False)
class CostTable:
    """c(k), sum_{t<k} c(t) and S(k) for k = 0 .. size, for one type on one channel.

    ``S`` comes from T(size) (exact) and the stable backward recursion T(k) = c(k) + p T(k+1).
    """

    agent_type: AgentType
    erasure_prob: float
    c: np.ndarray
    prefix: np.ndarray
    S: np.ndarray

    @classmethod
    def build(cls, agent_type: AgentType, p: float, size: int) -> CostTable:
        _check_finite_tail(agent_type, p)
        c = cost(agent_type, np.arange(size + 1))
        if not np.all(np.isfinite(c)):
            raise OverflowError(f"c(tau) overflows before tau = {size} for type {agent_type.label}")
        prefix = np.concatenate(([0.0], np.cumsum(c[:-1])))
        T = np.empty(size + 1)
        T[size] = tail_cost(agent_type, p, size)
        # T(k) = c(k) + p T(k+1), run backwards from T(size) as a first-order IIR filter
        T[size - 1 :: -1] = lfilter([1.0], [1.0, -p], c[size - 1 :: -1], zi=[p * T[size]])[0]
        S = prefix + T
        for arr in (c, prefix, S):
            arr.setflags(write=False)
        return cls(agent_type, p, c, prefix, S)

    @property
    def size(self) -> int:
        return self.c.size - 1

    def lagrangian(self, lam: float) -> np.ndarray:
        """J(kappa; lam) for kappa = 0 .. size."""
        a = 1.0 / (1.0 - self.erasure_prob)
        return (self.S + lam * a) / (np.arange(self.size + 1) + a)

    def floor_beyond(self) -> float:
        """A lower bound on J(kappa; lam) for every kappa > size and lam >= 0.

        J(kappa) >= sum_{t<kappa} c(t) / (kappa + a), which is non-decreasing in kappa because c is.
        """
        a = 1.0 / (1.0 - self.erasure_prob)
        return (self.prefix[-1] + self.c[-1]) / (self.size + 1 + a)


def default_max_age(types, limit: int = 1000) -> int:
    """The AoI cap of the envs: the largest tau <= limit with c(tau) <= 1e100 for every type."""
    taus = np.arange(limit + 1)
    worst = np.max([cost(t, taus) for t in types], axis=0)
    ok = np.flatnonzero(~(worst <= COST_CEILING))
    return int(limit if ok.size == 0 else ok[0] - 1)


@lru_cache(maxsize=256)
def cost_table(agent_type: AgentType, p: float, size: int) -> CostTable:
    """:meth:`CostTable.build`, cached per (type, p, size): the solvers ask for the same tables often."""
    return CostTable.build(agent_type, p, size)
