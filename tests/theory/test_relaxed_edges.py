"""The relaxed problem: cost scales near the ends of float64, rounding at the boundary, guards."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from matbp_envs import relaxed_solution
from matbp_envs.model import AgentType, Network, paper_types
from matbp_envs.theory import relaxed
from matbp_envs.theory.aoi import cost, cost_table
from matbp_envs.theory.relaxed import optimal_threshold, randomised_threshold_stats


def exact_costs(a2: int, cw, n: int) -> list[Fraction]:
    """c(t) = t w(t), w(t) = cw sum_{l<t} a2^l, exactly, for a scalar type with A^2 = a2."""
    return [t * Fraction(cw) * sum(Fraction(a2) ** l for l in range(t)) for t in range(n + 1)]


def test_counts_add_up_in_floating_point_for_any_population():
    # N = 2^63 overflows int64; the bound depends only on the shares and C/N, so it is that of N = 2
    a, b = paper_types()[:2]
    big = relaxed_solution(Network(types=(a, b), counts=(2**62, 2**62), capacity=2**62, erasure_prob=0.2))
    small = relaxed_solution(Network(types=(a, b), counts=(1, 1), capacity=1, erasure_prob=0.2))
    assert big.lower_bound == pytest.approx(small.lower_bound, rel=1e-12)
    assert big.relaxed_cost == pytest.approx(small.lower_bound, rel=1e-12)
    assert big.expected_attempts == pytest.approx(2.0**62, rel=1e-12)


@pytest.mark.parametrize("cw", [5e299, 1e301])
def test_prices_near_the_largest_float(cw):
    # A = 1, p = 0, N = 2, C = 1: J(0) = lam, J(1) = (c(1) + lam) / 2, so lam* = c(1) = C_W and
    # LB = (2 J(1; lam*) - lam*) / 2 = C_W / 2.
    t = AgentType(A=1.0, C_W=cw)
    sol = relaxed_solution(Network(types=(t,), counts=(2,), capacity=1, erasure_prob=0.0))
    assert sol.multiplier == pytest.approx(cw, rel=1e-12)
    assert sol.lower_bound == pytest.approx(cw / 2, rel=1e-12)
    assert sol.thresholds.tolist() == [1] and sol.boundary_prob.tolist() == [1.0]


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning")  # tables overflow far beyond kappa
@pytest.mark.parametrize("cw", [1e299, 1e302, 1e303])
def test_a_price_beyond_the_largest_float_is_reported(cw):
    # A = 1, p = 0, c(k) = k^2 C_W, N = 124, C = 2: kappa = 61 attempts exactly C, so lam* is where
    # kappa 60 and 61 tie: lam = 61 c(61) - S(60) = (61^3 - 60 * 61 * 121 / 6) C_W = 153171 C_W.
    # The doubling search from c(1) = C_W passes 2^18 C_W, beyond float64 at C_W = 1e303.
    net = Network(types=(AgentType(A=1.0, C_W=cw),), counts=(124,), capacity=2, erasure_prob=0.0)
    if cw * 2.0**18 < np.finfo(float).max:
        sol = relaxed_solution(net)
        assert sol.multiplier == pytest.approx(153171 * cw, rel=1e-12)
        assert sol.thresholds.tolist() == [61]
    else:
        with pytest.raises(
            RuntimeError, match=r"^the price of an attempt overflows float64 before the attempts come down to C$"
        ):
            relaxed_solution(net)


@pytest.mark.parametrize(
    "a, scale",
    [(2.0, 1.0), (2.0, 2.0**-205), (2.0, 1e-70), (2.0, 1e-200), (2.0, 1e250), (1.0, 1e-40), (1.0, 1e-300)],
)
def test_the_solution_scales_with_the_costs(a, scale):
    # every cost is linear in C_W: thresholds and eta do not move, lam* and LB scale with C_W.
    # A = 2, N = 12, C = 5 by hand: lam* = 19 C_W, kappa = 1, eta = 0.6, LB = 25/12 C_W (below);
    # A = 1: c(k) = k^2 C_W, compared with the solution at C_W = 1.
    base = relaxed_solution(Network(types=(AgentType(A=a),), counts=(12,), capacity=5, erasure_prob=0.0))
    sol = relaxed_solution(Network(types=(AgentType(A=a, C_W=scale),), counts=(12,), capacity=5, erasure_prob=0.0))
    assert sol.thresholds.tolist() == base.thresholds.tolist()
    assert sol.boundary_prob[0] == pytest.approx(base.boundary_prob[0], rel=1e-12)
    assert sol.multiplier == pytest.approx(base.multiplier * scale, rel=1e-12)
    assert sol.lower_bound == pytest.approx(base.lower_bound * scale, rel=1e-12)
    if a == 2.0:
        assert (base.multiplier, base.thresholds[0]) == (pytest.approx(19.0), 1)
        assert base.boundary_prob[0] == pytest.approx(0.6) and base.lower_bound == pytest.approx(25 / 12)


def test_a_tiny_cost_scale_gives_the_hand_solution():
    # A = 2, p = 0: c(1) = C_W, c(2) = 2 w(2) = 10 C_W; J(k; lam) = (S(k) + lam) / (k + 1) with
    # S(1) = C_W, S(2) = 11 C_W: kappa 0 -> 1 at lam = C_W, 1 -> 2 at lam = 19 C_W. N = 12, C = 5:
    # 6 attempts at kappa = 1, 4 at kappa = 2, so lam* = 19 C_W, 12 / (3 - eta) = 5 gives eta = 0.6,
    # and the cost is (c(0) + c(1) + (1 - eta) c(2)) / (3 - eta) = 25/12 C_W. With 19 C_W between
    # 2^-200 and 2^-199 and C_W below 2^-200, both steps lie within 2^-199 of 0.
    cw = 1.5 * 2.0**-200 / 19
    t = AgentType(A=2.0, C_W=cw)
    sol = relaxed_solution(Network(types=(t,), counts=(12,), capacity=5, erasure_prob=0.0))
    assert sol.multiplier == pytest.approx(19 * cw, rel=1e-12)
    assert sol.thresholds.tolist() == [1]
    assert sol.boundary_prob[0] == pytest.approx(0.6, rel=1e-12)
    assert sol.lower_bound == pytest.approx(25 / 12 * cw, rel=1e-12)
    assert sol.relaxed_cost == pytest.approx(25 / 12 * cw, rel=1e-12)


# A = 100 (A^2 = 1e4), C_W = 1.6e51: c(64) ~ 1e305 is finite, c(65) overflows.
STEEP = AgentType(A=100.0, C_W=1.6e51, name="steep")


def test_a_type_whose_costs_overflow_just_past_its_threshold():
    c = exact_costs(10**4, 1.6e51, 64)
    assert np.isfinite(float(c[64])) and not np.isfinite(cost(STEEP, 65))
    # p = 0: S(k) = sum_{t<=k} c(t); kappa 61 -> 62 at lam = 62 S(62) - 63 S(61). N = 3907, C = 63:
    # N / 62 > C >= N / 63.
    S = [sum(c[: k + 1]) for k in range(65)]
    lam = 62 * S[62] - 63 * S[61]
    sol = relaxed_solution(Network(types=(STEEP,), counts=(3907,), capacity=63, erasure_prob=0.0))
    assert sol.multiplier == pytest.approx(float(lam), rel=1e-12)
    assert sol.thresholds.tolist() == [61]
    # 3907 / (63 - eta) = 63; cost (S(61) + (1 - eta) c(62)) / (63 - eta)
    eta = 63 - Fraction(3907, 63)
    assert sol.boundary_prob[0] == pytest.approx(float(eta), rel=1e-12)
    assert sol.expected_attempts == pytest.approx(63.0, rel=1e-12)
    assert sol.lower_bound == pytest.approx(float((S[61] + (1 - eta) * c[62]) / (63 - eta)), rel=1e-12)
    # the threshold at the top of the table: kappa + 2 = 64 still finite
    rate, avg = randomised_threshold_stats(STEEP, 0.0, 62, 0.5)
    assert rate == pytest.approx(1 / 63.5, rel=1e-12)
    assert avg == pytest.approx(float((S[62] + Fraction(1, 2) * c[63]) / Fraction(127, 2)), rel=1e-12)


def test_a_minimum_exactly_on_the_table_floor_is_returned():
    # A = 100, C_W = 1, p = 0: c(64) finite, c(128) overflows. At a price where min_k J(k) over
    # the 64-table equals its floor_beyond() exactly (J(63) = (S(63) + lam) / 64 takes every float
    # near it as lam steps by one ulp), the minimiser is known without a larger table.
    t = AgentType(A=100.0, C_W=1.0, name="steep1")
    assert not np.isfinite(cost(t, 128))
    tab = cost_table(t, 0.0, 64)
    floor = tab.floor_beyond()
    lam = floor * 64 - tab.S[63]
    for _ in range(64):
        J63 = tab.lagrangian(lam)[63]
        if J63 == floor:
            break
        lam = np.nextafter(lam, np.inf if J63 < floor else -np.inf)
    J = tab.lagrangian(lam)
    assert J[63] == floor and int(np.argmin(J)) == 63
    # brute force in exact arithmetic over kappa <= 100 (beyond, J grows with c)
    c = exact_costs(10**4, 1.0, 101)
    S, J_exact = Fraction(0), []
    for k in range(101):
        S += c[k]
        J_exact.append((S + Fraction(lam)) / (k + 1))
    assert min(range(101), key=J_exact.__getitem__) == 63
    assert optimal_threshold(t, 0.0, float(lam)) == 63


def test_identical_types_in_groups_solve_as_one_group():
    # Rounding leaves the second group a deficit just below 0 (4 + 3) and the first a boundary
    # probability just above 1 (5 + 5): eta must stay in [0, 1] and the bound be that of one group.
    for counts, capacity in (((4, 3), 2), ((5, 5), 2)):
        a = AgentType(A=1.0, C_W=1.0, name="a")
        b = AgentType(A=1.0, C_W=1.0, name="b")
        whole = relaxed_solution(Network(types=(a,), counts=(sum(counts),), capacity=capacity, erasure_prob=0.1))
        split = relaxed_solution(Network(types=(a, b), counts=counts, capacity=capacity, erasure_prob=0.1))
        assert np.all((split.boundary_prob >= 0) & (split.boundary_prob <= 1))
        assert split.lower_bound == pytest.approx(whole.lower_bound, rel=1e-12)
        assert split.relaxed_cost == pytest.approx(whole.lower_bound, rel=1e-12)
        assert split.expected_attempts == pytest.approx(capacity, rel=1e-12)


def test_capacity_met_exactly_by_a_plain_threshold():
    # A = 1, C_W = 1, p = 0.1: N = 23 agents at kappa = 4 attempt 23 / (1 + 4 * 0.9) = 5 = C per
    # slot (in float64 the rate comes out a hair above 5). The relaxed policy is that threshold,
    # its cost S(4) / (4 + a), with T(4) = sum_j p^j (4 + j)^2 summed directly.
    p, a = 0.1, 1 / 0.9
    sol = relaxed_solution(Network(types=(AgentType(A=1.0, C_W=1.0),), counts=(23,), capacity=5, erasure_prob=p))
    assert sol.thresholds.tolist() == [4] and sol.boundary_prob.tolist() == [1.0]
    S4 = sum(t * t for t in range(4)) + sum(p**j * (4 + j) ** 2 for j in range(400))
    assert sol.lower_bound == pytest.approx(S4 / (4 + a), rel=1e-12)
    assert sol.expected_attempts == pytest.approx(5.0, rel=1e-12)


def test_a_jump_over_a_threshold_is_reported(monkeypatch):
    # Thresholds jump by one at each step for every type (the costs grow); a type whose minimiser
    # jumps from 0 to 2 stands in for one that does not.
    # (type 0 has no agents, so its threshold is never asked for)
    jumpy = AgentType(A=1.0, C_W=1.0, name="jumpy")
    monkeypatch.setattr(relaxed, "optimal_threshold", lambda t, p, lam: 0 if lam < 1.0 else 2)
    net = Network(types=(paper_types()[0], jumpy), counts=(0, 4), capacity=2, erasure_prob=0.0)
    with pytest.raises(
        ValueError,
        match=r"^type 1 \(jumpy\) jumps from threshold 0 to 2 at lam\*: boundary randomisation needs "
        r"adjacent thresholds \(the type is not indexable here\)$",
    ):
        relaxed_solution(net)


class _BeyondTable:
    """A cost table whose minimum always lies beyond it (J above the floor of larger kappa)."""

    def lagrangian(self, lam):
        return np.array([2.0, 1.0])

    def floor_beyond(self):
        return 0.0


def test_threshold_search_gives_up_past_2_to_the_24(monkeypatch):
    sizes = []

    def table(t, p, size):
        sizes.append(size)
        if size > 1 << 30:
            raise AssertionError(f"asked for a table of {size}")
        return _BeyondTable()

    monkeypatch.setattr(relaxed, "cost_table", table)
    with pytest.raises(
        ValueError,
        match=r"^type far: at price lam = 3 its optimal threshold exceeds 33554432; the capacity is far "
        r"too small for this network \(costs overflow float64\)$",
    ):
        optimal_threshold(AgentType(A=1.0, name="far"), 0.2, 3.0)
    assert sizes == [64 << j for j in range(20)]  # 64 .. 2^25


def test_an_overflowing_table_is_final(monkeypatch):
    # c(tau) is non-decreasing: once a table overflows, every larger one does too.
    sizes = []

    def table(t, p, size):
        sizes.append(size)
        raise OverflowError("c(tau) overflows")

    monkeypatch.setattr(relaxed, "cost_table", table)
    with pytest.raises(ValueError, match=r"exceeds the largest tau with a finite c\(tau\) in float64"):
        optimal_threshold(AgentType(A=1.0, name="over"), 0.2, 3.0)
    assert sizes == [64]


def test_no_type_switching_keeps_the_thresholds_at_a_zero_price(monkeypatch):
    # At price 0 every real type attempts always (N > C attempts). A type content with kappa = 5
    # at any price already fits C = N / 6 (p = 0): no price is needed, the bound is its cost.
    calm = AgentType(A=1.0, C_W=1.0, name="calm")
    monkeypatch.setattr(relaxed, "optimal_threshold", lambda t, p, lam: 5)
    sol = relaxed_solution(Network(types=(calm,), counts=(12,), capacity=2, erasure_prob=0.0))
    assert 0.0 <= sol.multiplier < 1e-50
    assert sol.thresholds.tolist() == [5] and sol.boundary_prob.tolist() == [1.0]
    # p = 0: the cycle is ages 0..5, cost sum_{t<=5} t^2 over 6 slots
    assert sol.lower_bound == pytest.approx(sum(t * t for t in range(6)) / 6, rel=1e-12)
    assert sol.expected_attempts == pytest.approx(2.0, rel=1e-12)


def test_a_type_whose_first_cost_overflows_is_refused_at_the_default_price():
    # C_W = diag(1e308, 1e308): c(1) = tr C_W = inf, so no finite price scale exists and the search
    # starts at 1; the cost table then refuses the type by name
    t = AgentType(A=np.eye(2), B=np.ones((2, 1)), C_W=np.diag([1e308, 1e308]), Q=np.eye(2), x0_cov=np.eye(2))
    assert cost(t, 1) == np.inf
    with pytest.raises(ValueError) as info:
        relaxed_solution(Network(types=(t,), counts=(4,), capacity=2, erasure_prob=0.0))
    assert str(info.value) == (
        "type n=2: at price lam = 1 its optimal threshold exceeds the largest tau with a finite c(tau) in "
        "float64; the capacity is far too small for this network (costs overflow float64)"
    )
