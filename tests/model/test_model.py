"""Model parameters: validation, scalar promotion, apportionment, capacity rounding."""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from matbp_envs import relaxed_solution
from matbp_envs.model import AgentType, Network, make_network, paper_types


def mat2(A, **kw):
    """A 2-state type with identity defaults (matrix types need every matrix at n x n)."""
    I = np.eye(2)
    kw.setdefault("B", [[1.0], [0.0]])
    kw.setdefault("C_W", I)
    kw.setdefault("Q", I)
    kw.setdefault("x0_cov", I)
    return AgentType(A=A, **kw)


# --------------------------------------------------------------------------- AgentType


def test_scalar_promotion():
    t = AgentType(A=0.9, B=0.2, C_W=3.0, Q=2.0, R=4.0, x0_mean=1.5, x0_cov=0.5, share=1.0)
    for name in ("A", "B", "C_W", "Q", "R", "x0_cov"):
        arr = getattr(t, name)
        assert isinstance(arr, np.ndarray) and arr.shape == (1, 1), name
        assert arr.dtype == float
    assert t.A[0, 0] == 0.9 and t.B[0, 0] == 0.2 and t.C_W[0, 0] == 3.0
    assert t.x0_mean.shape == (1,) and t.x0_mean[0] == 1.5
    assert t.is_scalar and t.state_dim == 1 and t.control_dim == 1
    assert t.spectral_radius == pytest.approx(0.9)
    # integers and numpy scalars are promoted too
    t2 = AgentType(A=np.float64(1), B=1, C_W=np.int64(5))
    assert t2.A.shape == (1, 1) and t2.C_W[0, 0] == 5.0


def test_matrix_type_and_scalar_mean_broadcast():
    t = mat2([[1.0, 0.5], [0.0, 0.8]], x0_mean=2.0)
    assert t.state_dim == 2 and t.control_dim == 1 and not t.is_scalar
    assert np.array_equal(t.x0_mean, [2.0, 2.0])
    assert t.spectral_radius == pytest.approx(1.0)


def test_arrays_are_frozen():
    t = AgentType(A=0.5)
    with pytest.raises(ValueError):
        t.A[0, 0] = 2.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.share = 0.5  # frozen dataclass


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(A=[[1.0, 2.0]]), "A must be square"),
        (dict(A=np.zeros((2, 2, 2))), "A must be a scalar or a 2-D array"),
        (dict(A=np.eye(2), B=np.ones((3, 1))), "B must have 2 rows"),
        (dict(A=0.5, C_W=np.eye(2)), r"C_W must have shape \(1, 1\)"),
        (dict(A=0.5, Q=np.eye(2)), r"Q must have shape \(1, 1\)"),
        (dict(A=0.5, B=np.ones((1, 2)), R=1.0), r"R must have shape \(2, 2\)"),
        (dict(A=0.5, x0_mean=[1.0, 2.0]), "x0_mean must be a finite vector of length 1"),
        (dict(A=0.5, x0_cov=np.eye(3)), r"x0_cov must have shape \(1, 1\)"),
        (dict(A=float("nan")), "A must be finite"),
        (dict(A=0.5, C_W=float("inf")), "C_W must be finite"),
    ],
)
def test_agent_type_shape_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AgentType(**kwargs)


@pytest.mark.parametrize("C_W", [0.0, -1.0, [[1.0, 0.0], [0.0, 0.0]], [[1.0, 2.0], [2.0, 1.0]]])
def test_cw_not_positive_definite(C_W):
    A = 0.5 if np.ndim(C_W) == 0 else np.eye(2) * 0.5
    kw = {} if np.ndim(C_W) == 0 else dict(B=[[1.0], [0.0]], Q=np.eye(2), x0_cov=np.eye(2))
    with pytest.raises(ValueError, match="C_W must be positive definite"):
        AgentType(A=A, C_W=C_W, **kw)


def test_other_matrix_conditions():
    with pytest.raises(ValueError, match="C_W must be symmetric"):
        mat2(np.eye(2), C_W=[[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(ValueError, match="R must be positive definite"):
        AgentType(A=0.5, R=0.0)
    with pytest.raises(ValueError, match="Q must be positive semi-definite"):
        AgentType(A=0.5, Q=-1.0)
    AgentType(A=0.5, Q=0.0)  # PSD is enough for Q
    with pytest.raises(TypeError):
        AgentType(A="abc")


@pytest.mark.parametrize("share", [0.0, -0.1, 1.5])
def test_share_out_of_range(share):
    with pytest.raises(ValueError, match="share"):
        AgentType(A=0.5, share=share)


# --------------------------------------------------------------------------- Network


def test_make_network_invalid_n():
    with pytest.raises(ValueError, match="n_agents must be >= 1"):
        make_network(n_agents=0, capacity=1)
    with pytest.raises(ValueError, match="n_agents must be >= 1"):
        make_network(n_agents=-5)
    with pytest.raises(TypeError):
        make_network(n_agents=10.5)


@pytest.mark.parametrize("n, c", [(10, 0), (10, -1), (10, 10), (10, 11), (1, 1)])
def test_make_network_invalid_capacity(n, c):
    with pytest.raises(ValueError, match="capacity must satisfy 1 <= C < N"):
        make_network(n_agents=n, capacity=c)


@pytest.mark.parametrize("p", [-0.01, 1.0, 1.5])
def test_make_network_invalid_erasure(p):
    with pytest.raises(ValueError, match=r"erasure_prob must be in \[0, 1\)"):
        make_network(n_agents=10, capacity=2, erasure_prob=p)


def test_make_network_erasure_bounds_accepted():
    assert make_network(n_agents=10, capacity=2, erasure_prob=0.0).erasure_prob == 0.0
    assert make_network(n_agents=10, capacity=2, erasure_prob=0.999).erasure_prob == 0.999


def test_shares_must_sum_to_one():
    types = [AgentType(A=0.5, share=0.5), AgentType(A=1.0, share=0.4)]
    with pytest.raises(ValueError, match="shares must sum to 1"):
        make_network(n_agents=10, capacity=2, agent_types=types)
    # explicit counts override the shares
    net = make_network(n_agents=10, capacity=2, agent_types=types, counts=(3, 7))
    assert net.counts == (3, 7)
    with pytest.raises(ValueError, match="counts must sum to n_agents"):
        make_network(n_agents=10, capacity=2, agent_types=types, counts=(3, 6))


def test_make_network_argument_conflicts():
    with pytest.raises(ValueError, match="capacity or capacity_ratio"):
        make_network(n_agents=10, capacity=2, capacity_ratio=0.2)
    with pytest.raises(ValueError, match="agent_types or preset"):
        make_network(n_agents=10, capacity=2, agent_types=paper_types(), preset="paper")
    with pytest.raises(ValueError, match="preset must be one of"):
        make_network(n_agents=10, capacity=2, preset="nope")
    with pytest.raises(ValueError, match=r"capacity_ratio must be in \(0, 1\)"):
        make_network(n_agents=10, capacity_ratio=1.0)
    with pytest.raises(ValueError, match=r"capacity_ratio must be in \(0, 1\)"):
        make_network(n_agents=10, capacity_ratio=0.0)


def test_network_direct_validation():
    t = AgentType(A=0.5)
    with pytest.raises(ValueError, match="n_agents must be >= 1"):
        Network(types=(t,), counts=(0,), capacity=1, erasure_prob=0.2)
    with pytest.raises(ValueError, match="one entry per type"):
        Network(types=(t,), counts=(3, 4), capacity=1, erasure_prob=0.2)
    with pytest.raises(ValueError, match="non-negative"):
        Network(types=(t, t), counts=(5, -1), capacity=1, erasure_prob=0.2)
    with pytest.raises(ValueError, match="capacity"):
        Network(types=(t,), counts=(5,), capacity=5, erasure_prob=0.2)
    with pytest.raises(ValueError, match="erasure_prob"):
        Network(types=(t,), counts=(5,), capacity=2, erasure_prob=1.0)
    with pytest.raises(TypeError):
        Network(types=(), counts=(), capacity=1, erasure_prob=0.2)
    net = Network(types=(t, t), counts=(2, 3), capacity=2, erasure_prob=0)
    assert net.n_agents == 5 and isinstance(net.erasure_prob, float)
    assert net.type_index.tolist() == [0, 0, 1, 1, 1]


def test_paper_preset():
    net = make_network(n_agents=90, capacity=20)
    assert [t.A[0, 0] for t in net.types] == [0.5, 1.0, 1.15]
    for t in net.types:
        assert t.B[0, 0] == 0.1269 and t.C_W[0, 0] == 5.0 and t.Q[0, 0] == 2.0 and t.R[0, 0] == 2.0
        assert t.share == pytest.approx(1 / 3)
    assert net.counts == (30, 30, 30)
    assert net.capacity == 20 and net.erasure_prob == 0.2


# --------------------------------------------------------------------------- apportionment


def largest_remainder(n, shares):
    """Independent largest-remainder apportionment in exact rational arithmetic (ties: low index)."""
    exact = [Fraction(s).limit_denominator(10**9) * n for s in shares]
    counts = [math.floor(e) for e in exact]
    rem = n - sum(counts)
    order = sorted(range(len(shares)), key=lambda i: (-(exact[i] - counts[i]), i))
    for i in order[:rem]:
        counts[i] += 1
    return tuple(counts)


def _types(shares):
    return [AgentType(A=0.5, share=s) for s in shares]


@pytest.mark.parametrize(
    "n, shares, expected",
    [
        (100, (1 / 3, 1 / 3, 1 / 3), (34, 33, 33)),
        (101, (1 / 3, 1 / 3, 1 / 3), (34, 34, 33)),
        (7, (0.5, 0.3, 0.2), (4, 2, 1)),  # 3.5, 2.1, 1.4: the .5 remainder wins
        (3, (0.5, 0.5), (2, 1)),  # exact tie goes to the lower type index
        (10, (0.05, 0.95), (1, 9)),  # 0.5 vs 9.5: remainders tie, lower index
        (9, (0.15, 0.45, 0.4), (1, 4, 4)),  # 1.35, 4.05, 3.6 -> 1, 4, 3 + 1 to the 0.6 remainder
        (2, (0.25, 0.25, 0.5), (1, 0, 1)),  # 0.5, 0.5, 1.0: the spare agent to the lower index
    ],
)
def test_largest_remainder_examples(n, shares, expected):
    net = make_network(n_agents=n, capacity=1, agent_types=_types(shares))
    assert net.counts == expected
    assert largest_remainder(n, shares) == expected


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 5000), weights=st.lists(st.integers(1, 50), min_size=1, max_size=6))
def test_largest_remainder_property(n, weights):
    total = sum(weights)
    shares = [w / total for w in weights]
    # at most 6 rounded quotients: their sum is within 1e-15 of 1, inside make_network's 1e-9
    assume(math.isclose(sum(shares), 1.0, rel_tol=0, abs_tol=1e-9))
    net = make_network(n_agents=n, capacity=1, agent_types=_types(shares))
    assert sum(net.counts) == n
    # Against the exact quotas: each type gets its floor or one more, and the extra agents go to
    # remainders at least as large as every remainder left out. Exact ties may be broken either
    # way by the floats; distinct remainders differ by >= 1/total, far above float error, so
    # where they are distinct this is the largest-remainder apportionment itself.
    exact = [Fraction(w, total) * n for w in weights]
    floors = [math.floor(e) for e in exact]
    extra = [c - f for c, f in zip(net.counts, floors)]
    assert set(extra) <= {0, 1}
    fracs = [e - f for e, f in zip(exact, floors)]
    given_one = [f for f, x in zip(fracs, extra) if x]
    left_out = [f for f, x in zip(fracs, extra) if not x]
    assert not given_one or not left_out or min(given_one) >= max(left_out)
    if len(set(fracs)) == len(fracs):
        assert net.counts == largest_remainder(n, [Fraction(w, total) for w in weights])


# --------------------------------------------------------------------------- capacity ratio


@pytest.mark.parametrize(
    "n, alpha, expected",
    [
        (10, 0.25, 3),  # 2.5 rounds half up (Python's round would give 2)
        (2, 0.25, 1),  # 0.5 -> 1
        (4, 0.375, 2),  # 1.5 -> 2
        (6, 0.25, 2),  # 1.5 -> 2
        (100, 0.25, 25),
        (900, 0.45, 405),
        (10, 0.33, 3),  # 3.3 -> 3
        (10, 0.37, 4),  # 3.7 -> 4
        (8, 0.6875, 6),  # 5.5 -> 6
    ],
)
def test_capacity_ratio_rounding(n, alpha, expected):
    assert make_network(n_agents=n, capacity_ratio=alpha).capacity == expected


def test_capacity_ratio_default_and_degenerate():
    assert make_network(n_agents=100).capacity == 25  # default ratio 0.25
    with pytest.raises(ValueError, match="gives C = 0"):
        make_network(n_agents=2, capacity_ratio=0.1)
    with pytest.raises(ValueError, match="gives C = 2"):
        make_network(n_agents=2, capacity_ratio=0.9)


# --------------------------------------------------------------------------- p rho(A)^2 >= 1


def test_relaxed_infinite_names_the_type():
    net = make_network(n_agents=30, capacity=5, erasure_prob=0.8)  # 0.8 * 1.15^2 = 1.058
    for fn in (net.check_relaxed_finite, lambda: relaxed_solution(net)):
        with pytest.raises(ValueError) as err:
            fn()
        msg = str(err.value)
        assert "type 2" in msg and "A=1.15" in msg and "infinite" in msg
    # The other two types are fine at this p: 0.8 * 1 < 1.
    ok = make_network(n_agents=20, capacity=5, agent_types=paper_types()[:2], counts=(10, 10), erasure_prob=0.8)
    ok.check_relaxed_finite()
    assert np.isfinite(relaxed_solution(ok).lower_bound)


def test_relaxed_boundary_is_exclusive():
    # p * rho^2 == 1 exactly is infinite too.
    t = AgentType(A=2.0, name="unstable")
    net = make_network(n_agents=10, capacity=2, agent_types=[t], erasure_prob=0.25)
    with pytest.raises(ValueError, match="unstable"):
        net.check_relaxed_finite()
    with pytest.raises(ValueError, match="infinite"):
        relaxed_solution(net)


def test_relaxed_uses_spectral_radius_not_frobenius():
    # p ||A||_F^2 = 0.5 * 100.5 >> 1 (the paper's Assumption 1 fails) but p rho(A)^2 = 0.125 < 1.
    t = mat2([[0.5, 10.0], [0.0, 0.5]])
    net = make_network(n_agents=10, capacity=3, agent_types=[t], erasure_prob=0.5)
    net.check_relaxed_finite()
    sol = relaxed_solution(net)
    assert np.isfinite(sol.lower_bound) and sol.lower_bound > 0
    # A non-normal matrix with rho > 1/sqrt(p) is refused and named.
    bad = mat2([[1.5, 0.1], [0.0, 0.2]], name="fast")
    net = make_network(n_agents=10, capacity=3, agent_types=[bad], erasure_prob=0.5)
    with pytest.raises(ValueError, match="type 0 .fast."):
        relaxed_solution(net)


def test_absent_type_passes_the_finiteness_check():
    types = (AgentType(A=0.5, share=0.5), AgentType(A=3.0, share=0.5, name="absent"))
    net = make_network(n_agents=10, capacity=2, agent_types=types, counts=(10, 0), erasure_prob=0.5)
    net.check_relaxed_finite()  # only types that have agents matter


def test_absent_type_does_not_block_relaxed_solution():
    """A type with no agents (explicit counts, or a share that rounds to 0) has no cost to bound.

    check_relaxed_finite skips it; relaxed_solution must then solve, with the bound of the
    network without that type.
    """
    present = AgentType(A=0.5, share=0.5)
    absent = AgentType(A=3.0, share=0.5, name="absent")  # 0.5 * 9 >= 1: infinite if it had agents
    net = make_network(n_agents=10, capacity=2, agent_types=(present, absent), counts=(10, 0), erasure_prob=0.5)
    alone = make_network(n_agents=10, capacity=2, agent_types=(present.replace(share=1.0),), erasure_prob=0.5)
    assert relaxed_solution(net).lower_bound == pytest.approx(relaxed_solution(alone).lower_bound, rel=1e-12)
