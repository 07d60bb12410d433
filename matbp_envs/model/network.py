"""Model parameters: agent types, the network, presets.

Plain, validated, frozen data. Nothing here draws random numbers or imports an RL library.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from matbp_envs.model.validation import check_choice, check_int, check_int_sequence, check_real

__all__ = [
    "AgentType",
    "Network",
    "paper_types",
    "PRESETS",
    "make_network",
    "resolve_network",
    "check_game_dims",
    "counts_from_shares",
]


def _matrix(name: str, value, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Promote a scalar or array to a finite float 2-D array, checking its shape."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number or a numeric array, got {value!r}") from None
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1 and shape is not None and shape[1] == 1:
        arr = arr.reshape(-1, 1)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a scalar or a 2-D array, got shape {arr.shape}")
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _check_symmetric(name: str, m: np.ndarray) -> None:
    if not np.allclose(m, m.T, rtol=1e-10, atol=1e-12):
        raise ValueError(f"{name} must be symmetric, got {m.tolist()}")


def _is_positive_definite(m: np.ndarray) -> bool:
    try:
        np.linalg.cholesky(m)
        return True
    except np.linalg.LinAlgError:
        return False


@dataclass(frozen=True, eq=False)
class AgentType:
    """One agent type phi of the paper: plant x' = A x + B u + w, w ~ N(0, C_W).

    Args:
        A: state matrix (n x n); a scalar is promoted to 1 x 1.
        B: input matrix (n x m); the default 1 fits a scalar A only.
        C_W: noise covariance (n x n, symmetric positive definite).
        Q: state weight of the consensus cost (n x n, symmetric positive semi-definite).
        R: control weight (m x m, symmetric positive definite).
        x0_mean: mean of the initial state (length n).
        x0_cov: covariance of the initial state (n x n, symmetric positive semi-definite).
        share: population share P(phi) in (0, 1].
        name: label used in tables.
    """

    A: np.ndarray
    B: np.ndarray = field(default=1.0)
    C_W: np.ndarray = field(default=1.0)
    Q: np.ndarray = field(default=1.0)
    R: np.ndarray = field(default=1.0)
    x0_mean: np.ndarray = field(default=0.0)
    x0_cov: np.ndarray = field(default=1.0)
    share: float = 1.0
    name: str = ""

    def __post_init__(self) -> None:
        A = _matrix("A", self.A)
        n = A.shape[0]
        if A.shape != (n, n):
            raise ValueError(f"A must be square, got shape {A.shape}")
        B = _matrix("B", self.B)
        if B.shape[0] != n:
            if n > 1 and B.shape == (1, 1):
                raise ValueError(
                    f"B is required for a {n} x {n} A (its default, 1, fits a scalar A only): give an "
                    f"{n} x m matrix, or n numbers for one input"
                )
            raise ValueError(f"B must have {n} rows (the state dimension), got shape {B.shape}")
        m = B.shape[1]
        C_W = _matrix("C_W", self.C_W, (n, n))
        Q = _matrix("Q", self.Q, (n, n))
        R = _matrix("R", self.R, (m, m))
        x0_mean = np.array(self.x0_mean, dtype=float).reshape(-1)
        if x0_mean.size == 1 and n > 1:
            x0_mean = np.full(n, x0_mean[0])
        if x0_mean.shape != (n,) or not np.all(np.isfinite(x0_mean)):
            raise ValueError(f"x0_mean must be a finite vector of length {n}, got {self.x0_mean!r}")
        x0_mean.setflags(write=False)
        x0_cov = _matrix("x0_cov", self.x0_cov, (n, n))
        for name, mat in (("C_W", C_W), ("Q", Q), ("R", R), ("x0_cov", x0_cov)):
            _check_symmetric(name, mat)
        if not _is_positive_definite(C_W):
            raise ValueError(f"C_W must be positive definite, got {C_W.tolist()}")
        if not _is_positive_definite(R):
            raise ValueError(f"R must be positive definite, got {R.tolist()}")
        for name, mat in (("Q", Q), ("x0_cov", x0_cov)):
            if np.linalg.eigvalsh(mat).min() < -1e-12 * max(1.0, np.abs(mat).max()):
                raise ValueError(f"{name} must be positive semi-definite, got {mat.tolist()}")
        share = check_real("share", self.share, 0.0, 1.0, open_lo=True)
        for key, value in (
            ("A", A),
            ("B", B),
            ("C_W", C_W),
            ("Q", Q),
            ("R", R),
            ("x0_mean", x0_mean),
            ("x0_cov", x0_cov),
            ("share", float(share)),
        ):
            object.__setattr__(self, key, value)

    @property
    def state_dim(self) -> int:
        return self.A.shape[0]

    @property
    def control_dim(self) -> int:
        return self.B.shape[1]

    @property
    def is_scalar(self) -> bool:
        return self.A.shape == (1, 1)

    @property
    def spectral_radius(self) -> float:
        return float(np.max(np.abs(np.linalg.eigvals(self.A))))

    @property
    def label(self) -> str:
        if self.name:
            return self.name
        return f"A={self.A[0, 0]:g}" if self.is_scalar else f"n={self.state_dim}"

    def replace(self, **changes) -> AgentType:
        fields = dict(
            A=self.A,
            B=self.B,
            C_W=self.C_W,
            Q=self.Q,
            R=self.R,
            x0_mean=self.x0_mean,
            x0_cov=self.x0_cov,
            share=self.share,
            name=self.name,
        )
        fields.update(changes)
        return AgentType(**fields)

    def __repr__(self) -> str:
        return f"AgentType({self.label}, share={self.share:g})"


def paper_types(x0_means: Sequence[float] = (5.0, 0.0, -5.0), x0_var: float = 1.0) -> tuple[AgentType, ...]:
    """The three scalar types of the paper's Section VI, in equal shares.

    A = 0.5, 1.0, 1.15; B = 0.1269; C_W = 5; Q = R = 2. The paper gives no initial means: the
    default starts the types apart (5, 0, -5, unit variance) so that consensus has work to do.
    """
    if len(x0_means) != 3:
        raise ValueError(f"x0_means must have 3 entries (one per paper type), got {len(x0_means)}")
    return tuple(
        AgentType(A=a, B=0.1269, C_W=5.0, Q=2.0, R=2.0, x0_mean=m, x0_cov=x0_var, share=1 / 3, name=f"A={a:g}")
        for a, m in zip((0.5, 1.0, 1.15), x0_means)
    )


PRESETS = {"paper": paper_types}


def counts_from_shares(n: int, shares: Sequence[float]) -> tuple[int, ...]:
    """Largest-remainder apportionment of n agents over the shares (ties: lower type index)."""
    exact = np.array(shares, dtype=float) * n
    counts = np.floor(exact).astype(int)
    remainder = n - counts.sum()
    order = np.argsort(-(exact - counts), kind="stable")
    counts[order[:remainder]] += 1
    return tuple(int(c) for c in counts)


def _check_erasure(value, types: tuple[AgentType, ...]) -> float | tuple[float, ...]:
    """p for every type (a number), or one p per type (a sequence), each in [0, 1)."""
    if isinstance(value, (list, tuple)) or (isinstance(value, np.ndarray) and value.ndim > 0):
        if np.ndim(value) != 1 or len(value) != len(types):
            raise ValueError(
                f"erasure_prob must be a number (every type) or one number per type ({len(types)}), got {value!r}"
            )
        return tuple(
            check_real(f"erasure_prob of type {i} ({t.label})", v, 0.0, 1.0, open_hi=True)
            for i, (t, v) in enumerate(zip(types, value))
        )
    return check_real("erasure_prob", value, 0.0, 1.0, open_hi=True)


@dataclass(frozen=True, eq=False)
class Network:
    """N agents of a few types behind a downlink of capacity C; erasure probability p per type.

    Agents are ordered by type: the first ``counts[0]`` agents are of type 0, and so on.
    ``erasure_prob`` is one number (every type's link) or one number per type; each agent's
    channel erases with its type's p (:attr:`erasure_probs`, :attr:`agent_erasure_probs`).
    Build one with :func:`make_network` (shares, capacity ratios, presets) or directly.
    """

    types: tuple[AgentType, ...]
    counts: tuple[int, ...]
    capacity: int
    erasure_prob: float | tuple[float, ...]

    def __post_init__(self) -> None:
        types = tuple(self.types)
        if not types or not all(isinstance(t, AgentType) for t in types):
            raise TypeError(f"types must be a non-empty sequence of AgentType, got {self.types!r}")
        counts = check_int_sequence("counts", self.counts)
        if len(counts) != len(types):
            raise ValueError(f"counts must have one entry per type ({len(types)}), got {counts}")
        if any(c < 0 for c in counts):
            raise ValueError(f"counts must be non-negative, got {counts}")
        n = sum(counts)
        if n < 1:
            raise ValueError(f"n_agents must be >= 1, got {n}")
        capacity = check_int("capacity", self.capacity)
        if not (1 <= capacity < n):
            raise ValueError(f"capacity must satisfy 1 <= C < N = {n}, got C = {capacity}")
        p = _check_erasure(self.erasure_prob, types)
        object.__setattr__(self, "types", types)
        object.__setattr__(self, "counts", counts)
        object.__setattr__(self, "capacity", capacity)
        object.__setattr__(self, "erasure_prob", p)

    @property
    def n_agents(self) -> int:
        return sum(self.counts)

    @property
    def n_types(self) -> int:
        return len(self.types)

    @property
    def type_index(self) -> np.ndarray:
        """Type of each agent, shape (N,)."""
        return np.repeat(np.arange(self.n_types), self.counts)

    @property
    def erasure_probs(self) -> tuple[float, ...]:
        """p of each type (the one number repeated when ``erasure_prob`` is one number)."""
        p = self.erasure_prob
        return p if isinstance(p, tuple) else (p,) * self.n_types

    @property
    def agent_erasure_probs(self) -> np.ndarray:
        """p of each agent's link, shape (N,)."""
        return np.repeat(np.array(self.erasure_probs, dtype=float), self.counts)

    def check_relaxed_finite(self) -> None:
        """Raise ValueError if some type's relaxed cost is infinite (p * rho(A)^2 >= 1)."""
        for i, (t, p) in enumerate(zip(self.types, self.erasure_probs)):
            rho = t.spectral_radius
            if self.counts[i] and p * rho * rho >= 1.0:  # products overflow to inf, ** raises
                raise ValueError(
                    f"type {i} ({t.label}) has p * rho(A)^2 = {p * rho * rho:.4g} >= 1 "
                    f"(p = {p}, rho(A) = {t.spectral_radius:.4g}): its expected AoI cost under any "
                    "policy with a finite attempt rate diverges, so the relaxed cost is infinite"
                )

    def describe(self) -> str:
        kinds = ", ".join(f"{c} x {t.label}" for t, c in zip(self.types, self.counts))
        p = self.erasure_prob
        shown = f"({', '.join(f'{q:g}' for q in p)})" if isinstance(p, tuple) else f"{p:g}"
        return f"N={self.n_agents} ({kinds}), C={self.capacity}, p={shown}"

    def __repr__(self) -> str:
        return f"Network({self.describe()})"


def make_network(
    n_agents: int = 100,
    capacity: int | None = None,
    capacity_ratio: float | None = None,
    erasure_prob: float | Sequence[float] = 0.2,
    agent_types: Sequence[AgentType] | None = None,
    preset: str | None = None,
    counts: Sequence[int] | None = None,
) -> Network:
    """Build a :class:`Network` from the keyword arguments every env and command accepts.

    Args:
        n_agents: N >= 2.
        capacity: C, an integer in [1, N). Give this or ``capacity_ratio`` (default ratio 0.25).
        capacity_ratio: alpha in (0, 1) with C = round-half-up(alpha * N).
        erasure_prob: p in [0, 1) for every type, or a sequence of one p per type.
        agent_types: sequence of :class:`AgentType`; their shares split N by largest remainder.
        preset: name of a preset type set (``"paper"``); the default when ``agent_types`` is None.
        counts: explicit number of agents per type (overrides the shares; must sum to N).
    """
    n_agents = check_int("n_agents", n_agents)
    if n_agents < 1:
        raise ValueError(f"n_agents must be >= 1, got {n_agents}")
    if agent_types is not None and preset is not None:
        raise ValueError("give agent_types or preset, not both")
    if agent_types is None:
        preset = "paper" if preset is None else preset
        agent_types = PRESETS[check_choice("preset", preset, sorted(PRESETS))]()
    agent_types = tuple(agent_types)
    if not agent_types or not all(isinstance(t, AgentType) for t in agent_types):
        raise TypeError(f"agent_types must be a non-empty sequence of AgentType, got {agent_types!r}")
    if counts is None:
        shares = [t.share for t in agent_types]
        if not math.isclose(sum(shares), 1.0, rel_tol=0, abs_tol=1e-9):
            raise ValueError(f"type shares must sum to 1, got {shares} (sum {sum(shares):.12g})")
        counts = counts_from_shares(n_agents, shares)
    else:
        counts = check_int_sequence("counts", counts)
        if sum(counts) != n_agents:
            raise ValueError(f"counts must sum to n_agents = {n_agents}, got {counts}")
    if capacity is not None and capacity_ratio is not None:
        raise ValueError("give capacity or capacity_ratio, not both")
    if capacity is None:
        ratio = check_real(
            "capacity_ratio", 0.25 if capacity_ratio is None else capacity_ratio, 0.0, 1.0, open_lo=True, open_hi=True
        )
        capacity = int(math.floor(ratio * n_agents + 0.5))
        if not (1 <= capacity < n_agents):
            raise ValueError(f"capacity_ratio = {ratio} gives C = {capacity} for N = {n_agents}; need 1 <= C < N")
    return Network(types=agent_types, counts=counts, capacity=capacity, erasure_prob=erasure_prob)


def resolve_network(network: Network | None = None, **network_kwargs) -> Network:
    """``network`` as given, or :func:`make_network` of the arguments that are not None.

    A ready network fixes N, C, p and the types: giving any of ``make_network``'s arguments with
    it is a ValueError naming them (they would otherwise be ignored).
    """
    given = {k: v for k, v in network_kwargs.items() if v is not None}
    if network is None:
        return make_network(**given)
    if not isinstance(network, Network):
        raise TypeError(f"network must be a Network (see make_network) or None, got {network!r}")
    if given:
        listing = ", ".join(f"{k}={v!r}" for k, v in given.items())
        raise ValueError(
            f"network= already fixes the agents, their types, C and p; give either "
            f"network or the network arguments, got also {listing}"
        )
    return network


def check_game_dims(network_or_types) -> tuple[int, int]:
    """(n, m) shared by all types of a game; ValueError naming the types if they differ.

    The consensus cost ||X_i - mu^N||_Q compares states of different types, so every type needs the
    same state dimension n; the batched controllers also need one control dimension m.
    """
    types = (
        network_or_types.types
        if isinstance(network_or_types, Network)
        else ((network_or_types,) if isinstance(network_or_types, AgentType) else tuple(network_or_types))
    )
    dims = [(t.state_dim, t.control_dim) for t in types]
    if len(set(dims)) > 1:
        listing = ", ".join(f"type {i} ({t.label}): n={d[0]}, m={d[1]}" for i, (t, d) in enumerate(zip(types, dims)))
        raise ValueError(
            f"all types of a game must share the state dimension n and the control dimension m; got {listing}"
        )
    return dims[0]
