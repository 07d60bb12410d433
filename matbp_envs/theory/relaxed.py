"""The relaxed problem (average capacity constraint): thresholds, bisection, randomisation, bound.

Every quantity is per type, with the type's own erasure probability p_phi (the relaxed problem
decouples by agent). For a price lam on attempts each agent solves its own MDP; Theorem 1 makes the
optimum a threshold, here the integer minimiser of J(kappa; lam). The total attempt rate sum_i
R_i(kappa_i(lam)) is a non-increasing step function of lam; bisection finds the step lam* where it
crosses C. At lam* the switching type is indifferent between kappa and kappa + 1, and we randomise
*at the boundary state*: an agent with tau = kappa attempts with probability eta, one with tau >
kappa always. eta is chosen so that the expected total attempt rate is exactly C (Proposition 1).

Duality gives the bound LB = max_lam (1/N)[sum_i min_kappa J_i(kappa; lam) - lam C], attained at
lam*, below the cost of every policy that respects the hard constraint, and equal to the relaxed
optimum.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from matbp_envs.model import AgentType, Network
from matbp_envs.model.numerics import dot
from matbp_envs.theory.aoi import cost, cost_table

__all__ = ["RelaxedSolution", "relaxed_solution", "optimal_threshold", "randomised_threshold_stats"]


def optimal_threshold(agent_type: AgentType, p: float, lam: float, size: int = 64) -> int:
    """The integer minimiser of J(kappa; lam) (the smallest one on a tie)."""
    if not (lam >= 0 and np.isfinite(lam)):
        raise ValueError(f"lam must be finite and >= 0, got {lam}")
    while True:
        try:
            table = cost_table(agent_type, p, size)
        except OverflowError:
            table = None
        if table is not None:
            J = table.lagrangian(lam)
            k = int(np.argmin(J))
            if J[k] <= table.floor_beyond():
                return k
        if table is None or size > 1 << 24:
            raise ValueError(
                f"type {agent_type.label}: at price lam = {lam:.4g} its optimal threshold exceeds "
                f"{size if table is not None else 'the largest tau with a finite c(tau) in float64'}; "
                "the capacity is far too small for this network (costs overflow float64)"
            )
        size *= 2


def randomised_threshold_stats(agent_type: AgentType, p: float, kappa: int, eta: float):
    """(attempt rate, average cost) of: attempt if tau > kappa, w.p. eta if tau == kappa.

    Renewal: the cycle reaches age t with probability 1 for t <= kappa, (1 - eta(1-p)) p^(t-kappa-1)
    beyond; its expected length is kappa + 1 + (1 - eta(1-p))/(1-p) and it holds 1/(1-p) attempts.
    """
    if not (0.0 <= eta <= 1.0):
        raise ValueError(f"eta must be in [0, 1], got {eta}")
    table = cost_table(agent_type, p, max(64, kappa + 2))
    miss = 1.0 - eta * (1.0 - p)
    length = kappa + 1 + miss / (1.0 - p)
    # T(kappa + 1) = (S(kappa+1) - sum_{t<=kappa} c(t))
    tail_next = table.S[kappa + 1] - table.prefix[kappa + 1]
    cycle = table.prefix[kappa + 1] + miss * tail_next
    return 1.0 / ((1.0 - p) * length), cycle / length


@dataclass(frozen=True)
class RelaxedSolution:
    """Optimal policy of the relaxed problem and the lower bound, per type.

    Attributes:
        multiplier: lam*.
        lower_bound: LB, cost per agent and slot.
        thresholds: kappa per type (int array).
        boundary_prob: eta per type: attempt probability at tau == kappa (1 = plain threshold).
        attempt_rates: attempts per slot per agent of each type.
        type_costs: average cost per agent of each type under the relaxed policy.
        counts: agents per type.
        capacity: C.
        erasure_probs: p per type.
    """

    multiplier: float
    lower_bound: float
    thresholds: np.ndarray
    boundary_prob: np.ndarray
    attempt_rates: np.ndarray
    type_costs: np.ndarray
    counts: np.ndarray
    capacity: int
    erasure_probs: np.ndarray

    @property
    def expected_attempts(self) -> float:
        """Expected attempts per slot in total: C."""
        return dot(self.counts, self.attempt_rates)

    @property
    def relaxed_cost(self) -> float:
        """Average cost per agent and slot of the relaxed policy (equals ``lower_bound``)."""
        return dot(self.counts, self.type_costs) / float(self.counts.sum())


def _rates(types, counts, ps, lam) -> tuple[np.ndarray, float]:
    """Optimal thresholds at price lam and the total attempt rate sum_i R_i(kappa_i)."""
    kappas = np.array([optimal_threshold(t, p, lam) if c else 0 for t, c, p in zip(types, counts, ps)])
    return kappas, dot(counts, 1.0 / (1.0 + kappas * (1.0 - np.array(ps))))


def relaxed_solution(network: Network) -> RelaxedSolution:
    """Solve the relaxed problem for ``network`` (types, not agents, are the unit of work)."""
    network.check_relaxed_finite()
    return _solve(network.types, network.counts, network.capacity, network.erasure_probs)


def _solve_uncached(types, counts, capacity, ps) -> RelaxedSolution:
    counts_arr = np.array(counts, dtype=float)
    lo, hi = _bracket_multiplier(types, counts, capacity, ps)
    k_lo, _ = _rates(types, counts, ps, lo)
    k_hi, rate_hi = _rates(types, counts, ps, hi)
    switching = np.flatnonzero(k_lo != k_hi)
    lam_star = _crossing_multiplier(types, ps, k_lo, k_hi, switching, hi)
    _check_adjacent(types, k_lo, k_hi, switching)
    thresholds, eta = _fill_boundary(counts_arr, capacity, ps, k_lo, k_hi, rate_hi, switching)
    rates, type_costs, J_min = _type_costs(types, counts, ps, k_hi, thresholds, eta, lam_star)
    lower_bound = float((dot(counts_arr, J_min) - lam_star * capacity) / counts_arr.sum())
    return RelaxedSolution(
        multiplier=float(lam_star),
        lower_bound=lower_bound,
        thresholds=thresholds.astype(int),
        boundary_prob=eta,
        attempt_rates=rates,
        type_costs=type_costs,
        counts=counts_arr,
        capacity=int(capacity),
        erasure_probs=np.array(ps, dtype=float),
    )


def _bracket_multiplier(types, counts, capacity, ps) -> tuple[float, float]:
    """(lo, hi): adjacent floats with more than C attempts at lo and at most C at hi."""

    def over(lam):
        return _rates(types, counts, ps, lam)[1] > capacity

    # The search starts at the costs' own scale and moves by factors of 2, so that scaling every
    # cost by 2^k scales the bracket exactly. At lam = 0 every agent attempts (kappa = 0): N > C.
    hi = _price_scale(types, counts)
    if over(hi):
        while True:
            if hi > np.finfo(float).max / 2:
                raise RuntimeError("the price of an attempt overflows float64 before the attempts come down to C")
            lo, hi = hi, hi * 2.0
            if not over(hi):
                break
    else:
        lo = hi / 2
        while lo > 0.0 and not over(lo):
            lo, hi = lo / 2, lo
    # bisection down to adjacent floats: at most about 2100 halvings from [0, max float]
    while (mid := 0.5 * (lo + hi)) not in (lo, hi):
        if over(mid):
            lo = mid
        else:
            hi = mid
    return lo, hi


def _price_scale(types, counts) -> float:
    """c(1) of the costliest type with agents (1.0 if no such cost is positive and finite)."""
    scales = [float(cost(t, 1)) for t, n in zip(types, counts) if n]
    scales = [c for c in scales if 0.0 < c < np.inf]
    return max(scales, default=1.0)


def _crossing_multiplier(types, ps, k_lo, k_hi, switching, hi) -> float:
    """lam*: where the average-cost lines of thresholds k_lo and k_hi of the first switching type
    cross (hi when no type switches); a = 1/(1 - p) of that type."""
    if not switching.size:
        return hi
    i = switching[0]
    a = 1.0 / (1.0 - ps[i])
    t = cost_table(types[i], ps[i], int(k_hi[i]) + 2)
    kl, kh = int(k_lo[i]), int(k_hi[i])
    al, ah = t.S[kl] / (kl + a), t.S[kh] / (kh + a)
    bl, bh = a / (kl + a), a / (kh + a)
    return (ah - al) / (bl - bh)


def _check_adjacent(types, k_lo, k_hi, switching) -> None:
    for i in switching:
        if k_hi[i] != k_lo[i] + 1:
            raise ValueError(
                f"type {i} ({types[i].label}) jumps from threshold {k_lo[i]} to {k_hi[i]} at lam*: "
                "boundary randomisation needs adjacent thresholds (the type is not indexable here)"
            )


def _fill_boundary(counts_arr, capacity, ps, k_lo, k_hi, rate_hi, switching):
    """(thresholds, eta): the attempts missing at hi, filled type by type at the boundary state of
    the switching types, so that the expected total is C."""
    thresholds = k_hi.copy()
    eta = np.ones(len(k_hi))
    deficit = capacity - rate_hi
    for i in switching:
        p = ps[i]
        a = 1.0 / (1.0 - p)
        thresholds[i] = k_lo[i]
        r_full = 1.0 / (1.0 + k_lo[i] * (1.0 - p))
        r_none = 1.0 / (1.0 + k_hi[i] * (1.0 - p))
        target = min(r_full, r_none + deficit / counts_arr[i])
        length = 1.0 / ((1.0 - p) * target)
        eta[i] = float(np.clip(k_lo[i] + 1 + a - length, 0.0, 1.0))
        deficit -= counts_arr[i] * (target - r_none)
        if eta[i] == 0.0:  # nothing left for this type: it is the plain threshold kappa + 1
            thresholds[i], eta[i] = k_hi[i], 1.0
    return thresholds, eta


def _type_costs(types, counts, ps, k_hi, thresholds, eta, lam_star):
    """(attempt rates, average costs, min_kappa J(kappa; lam*)) per type."""
    rates = 1.0 / (1.0 + k_hi * (1.0 - np.array(ps)))
    # Types without agents (a share rounded to 0) cost nothing and may even have infinite cost.
    type_costs = np.zeros(len(types))
    J_min = np.zeros(len(types))
    for i, (t, p) in enumerate(zip(types, ps)):
        if counts[i]:
            rates[i], type_costs[i] = randomised_threshold_stats(t, p, int(thresholds[i]), eta[i])
            J_min[i] = cost_table(t, p, int(k_hi[i]) + 2).lagrangian(lam_star)[k_hi[i]]
    return rates, type_costs, J_min


# wrapped, not decorated: mutmut skips decorated functions (docs/development/testing.md)
_solve = lru_cache(maxsize=128)(_solve_uncached)
