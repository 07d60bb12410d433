"""The mean-field equilibrium (MFE) of the consensus game (paper Section V; docs/theory.md §6).

Per type phi (Proposition 3, with the paper's slips corrected):

    K    = DARE(A, B, Q, R)                      (structured doubling, :func:`doubling`)
    K_2  = (R + B^T K B)^-1 B^T                  (the paper's "K_1" inside the inverse is a slip)
    K_1  = K_2 K A,        A_cl = A - B K_1
    U_k  = -K_1 Z_k - K_2 g_{k+1},   g_k = A_cl^T g_{k+1} - Q mu_k = -sum_{j>=k} (A_cl^T)^{j-k} Q mu_j

The decoder error e = X - Z has zero mean whatever the schedule (it is a sum of noises since the
last delivery, and the scheduler looks at ages only), so the type means obey

    xbar^phi_{k+1} = A_cl xbar^phi_k - B K_2 g^phi_{k+1},    xbar^phi_0 = x0_mean(phi),

independent of the scheduler and of p. The MF operator maps a trajectory mu to
MF(mu)_k = sum_phi P(phi) xbar^phi_k; the MFE trajectory mu* is its fixed point. MF is affine in mu.

Stacked form. Stack the type means xbar_k (n_types * n) and co-states g_k. The pair obeys the pencil
E s_{k+1} = M s_k with s = (xbar, g); the bounded (infinite-horizon) solution lies in its stable
deflating subspace, g_k = G xbar_k, and the means follow xbar_{k+1} = F xbar_k for a constant F
(:func:`stacked_form`, ordered QZ). mu*_k = W xbar_k alone follows no constant K_3 when there are
several types (docs/theory.md §6.3); the stacked xbar does.

Finite horizon T (our choice, ``tail="stationary"``, the default): the finite-horizon MFE is the
*restriction of the infinite-horizon one* to k = 0..T. The future beyond T enters only through
g_{T+1}, taken from the stacked form (g_{T+1} = G F^{T+1} xbar_0); the MF operator on the horizon is
then the paper's operator with that fixed tail, and its fixed point is xbar_k = F^k xbar_0.
``tail="truncate"`` instead sets mu_j = 0 beyond T (g_{T+1} = 0, g_k = -sum_{j=k}^{T} ...); it agrees
with the stacked form away from the horizon's end and differs within a few closed-loop time
constants of T.

Solvers: ``method="direct"`` eliminates the two-point boundary-value problem exactly (a backward
sweep g_k = P_k xbar_k, P_{T+1} = G or 0; with the stationary tail P_k = G, i.e. the stacked form);
``method="picard"`` iterates mu <- MF(mu) to ``tol``. Either way the reported ``residual`` is
sup_k ||mu_k - MF(mu)_k||_inf with MF applied explicitly (backward sum, forward recursion).

Assumption 2 (the paper's contraction condition) is only checked and warned about
(:class:`AssumptionWarning`): it fails for the paper's own example, while the operator still
contracts (:func:`mf_operator_norm`). The operator's initial-condition part A_cl^k x0 does not
depend on mu, so the ||A_cl|| term of the assumption is not needed for a contraction: for scalar
types the induced inf-norm of MF's linear part tends (T -> infinity) to exactly the sum term
sum_phi |Q| |B K_2| (1 - |A_cl|)^-2 P(phi).

The derivations, and the values for the paper preset: docs/theory.md, The mean-field equilibrium
(stacked form; finite horizon; the contraction assumption; the paper preset).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.linalg

from matbp_envs.model import AgentType, Network, check_choice, check_game_dims, check_int
from matbp_envs.model.numerics import matmul, solve, weighted_sum

__all__ = [
    "AssumptionWarning",
    "LQGains",
    "lq_gains",
    "dare_gains",
    "doubling",
    "ContractionCondition",
    "contraction_condition",
    "StackedForm",
    "stacked_form",
    "MeanFieldEquilibrium",
    "mean_field_equilibrium",
    "mf_operator_norm",
    "check_game_dims",
    "resolve_types",
]


# |lambda| within this of 1 (about 1e-6, a power of 2 so that 1 - tol is exact) counts as on the unit
# circle: a defective (Jordan) pencil eigenvalue at 1, as a type with A = 1 has, splits by about
# sqrt(machine epsilon) = 1.5e-8 in floating point, by an amount that depends on the last bits
UNIT_CIRCLE_TOL = 2.0**-20


class AssumptionWarning(UserWarning):
    """A sufficient condition of the paper (Assumption 2, contraction) fails; the result is still computed."""


# ---------------------------------------------------------------------------------------------
# Per-type LQ gains


@dataclass(frozen=True, eq=False)
class LQGains:
    """Stationary LQ tracking gains of one type (paper Proposition 3, corrected).

    Attributes:
        K: stabilising DARE solution (n x n).
        K_1: state feedback (m x n), K_2 K A.
        K_2: co-state gain (m x n), (R + B^T K B)^-1 B^T.
        A_cl: closed loop A - B K_1 (n x n), Schur stable.
        H: R + B^T K B (m x m), the curvature of the Q-function in U.
    """

    K: np.ndarray
    K_1: np.ndarray
    K_2: np.ndarray
    A_cl: np.ndarray
    H: np.ndarray

    @property
    def spectral_radius(self) -> float:
        """rho(A_cl) < 1."""
        return float(np.max(np.abs(np.linalg.eigvals(self.A_cl))))


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _eigenvalues(m: np.ndarray) -> np.ndarray:
    """``np.linalg.eigvals``, real when every eigenvalue is: numpy before 2.5 returns them so,
    numpy 2.5 as complex with zero imaginary parts."""
    ev = np.linalg.eigvals(m)
    return ev.real if np.iscomplexobj(ev) and not ev.imag.any() else ev


def dare_gains(A, B, Q, R, label: str = "") -> LQGains:
    """LQ gains for explicit matrices (used with the best response's weight (1-1/N)^2 Q).

    Raises ValueError if (A, B) is not stabilisable (PBH test on the eigenvalues with |lambda| >= 1),
    R is not positive definite, or the DARE has no stabilising solution.
    """
    A, B, Q, R = (np.atleast_2d(np.asarray(x, dtype=float)) for x in (A, B, Q, R))
    n, m = B.shape
    what = f"type {label}: " if label else ""
    try:
        np.linalg.cholesky(R)
    except np.linalg.LinAlgError:
        raise ValueError(f"{what}R must be positive definite, got {R.tolist()}") from None
    scale = max(1.0, float(np.abs(A).max()), float(np.abs(B).max()))
    for lam in _eigenvalues(A):
        if abs(lam) >= 1.0 - 1e-12:
            pbh = np.hstack([A - lam * np.eye(n), B])
            sv = np.linalg.svd(pbh, compute_uv=False)
            if sv[n - 1] <= 1e-10 * scale:
                raise ValueError(
                    f"{what}(A, B) is not stabilisable: the mode lambda = {lam:.6g} "
                    f"(|lambda| = {abs(lam):.6g} >= 1) is uncontrollable (PBH rank test), so no "
                    "feedback stabilises it and the DARE has no stabilising solution"
                )
    try:
        K = doubling(A, A.T, matmul(B, solve(R, B.T)), Q, symmetric=True)
    except FloatingPointError:
        raise ValueError(f"{what}the DARE returned a non-finite solution") from None
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(
            f"{what}the DARE has no stabilising solution ({exc}); check that (A, Q^(1/2)) has no "
            "unobservable mode on the unit circle"
        ) from None
    H = R + matmul(B.T, K, B)
    K_2 = solve(H, B.T)
    K_1 = matmul(K_2, K, A)
    A_cl = A - matmul(B, K_1)
    rho = float(np.max(np.abs(np.linalg.eigvals(A_cl))))
    riccati = matmul(A.T, K, A) - matmul(A.T, K, B, K_1) + Q - K
    if rho >= 1.0 or np.abs(riccati).max() > 1e-8 * max(1.0, float(np.abs(K).max())):
        raise ValueError(
            f"{what}the DARE solution is not stabilising (rho(A_cl) = {rho:.6g}, Riccati residual "
            f"{np.abs(riccati).max():.3g}); check that (A, Q^(1/2)) is detectable"
        )
    return LQGains(K=_frozen(K), K_1=_frozen(K_1), K_2=_frozen(K_2), A_cl=_frozen(A_cl), H=_frozen(H))


def doubling(E, F, G, H, symmetric: bool = False, max_doublings: int = 64) -> np.ndarray:
    """lim H_j of the structured doubling algorithm: the map g = X x of the decaying solutions of
    x_{k+1} + G g_{k+1} = E x_k,  F g_{k+1} = g_k - H x_k.

    Each doubling relates slot k to slot k + 2^j: with W = I + G H and V = I + H G,
    E <- E W^-1 E, G <- G + E W^-1 G F, F <- F V^-1 F, H <- H + F V^-1 H E (quadratic
    convergence). For the LQ problem (E = A, F = A^T, G = B R^-1 B^T, H = Q) the limit is the
    stabilising DARE solution. Plain arithmetic in a fixed order (:mod:`matbp_envs.model.numerics`),
    so the limit has the same bits on every CPU. ValueError if it does not converge (no decaying
    solution), FloatingPointError if an iterate overflows.
    """
    E, F, G, H = (np.array(m, dtype=float) for m in (E, F, G, H))
    I = np.eye(E.shape[0])
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(max_doublings):
            W, V = I + matmul(G, H), I + matmul(H, G)
            EW = matmul(E, solve(W, np.concatenate([E, matmul(G, F)], axis=1)))
            FV = matmul(F, solve(V, np.concatenate([F, matmul(H, E)], axis=1)))
            n = E.shape[1]
            E, G_next = EW[:, :n], G + EW[:, n:]
            F, H_next = FV[:, :n], H + FV[:, n:]
            if symmetric:
                G_next, H_next = 0.5 * (G_next + G_next.T), 0.5 * (H_next + H_next.T)
            if not (np.all(np.isfinite(H_next)) and np.all(np.isfinite(G_next))):
                raise FloatingPointError("the doubling iteration overflowed")
            step = float(np.abs(H_next - H).max())
            G, H = G_next, H_next
            if step <= 1e-15 * max(1.0, float(np.abs(H).max())) and float(np.abs(E).max()) < 1e-8:
                return H
    raise ValueError(f"the doubling iteration did not converge in {max_doublings} doublings")


@lru_cache(maxsize=256)
def lq_gains(agent_type: AgentType) -> LQGains:
    """DARE gains K, K_1, K_2, A_cl of one agent type (cached per type object)."""
    if not isinstance(agent_type, AgentType):
        raise TypeError(f"agent_type must be an AgentType, got {agent_type!r}")
    return dare_gains(agent_type.A, agent_type.B, agent_type.Q, agent_type.R, agent_type.label)


# ---------------------------------------------------------------------------------------------
# Types, weights, dimensions


def resolve_types(types, weights=None) -> tuple[tuple[AgentType, ...], np.ndarray]:
    """(types, P(phi)) from a Network (P = counts / N), one AgentType, or a sequence of them.

    For a sequence the weights default to the types' shares (which must then sum to 1); a single
    type has weight 1. Explicit ``weights`` override both (non-negative, summing to 1).
    """
    if isinstance(types, Network):
        net = types
        types = net.types
        default = np.array(net.counts, dtype=float) / net.n_agents
    else:
        if isinstance(types, AgentType):
            types = (types,)
        types = tuple(types)
        if not types or not all(isinstance(t, AgentType) for t in types):
            raise TypeError(f"types must be a Network, an AgentType or a sequence of them, got {types!r}")
        default = np.ones(1) if len(types) == 1 else np.array([t.share for t in types], dtype=float)
    w = default if weights is None else np.asarray(weights, dtype=float).reshape(-1)
    if w.shape != (len(types),):
        raise ValueError(f"weights must have one entry per type ({len(types)}), got {np.shape(weights)}")
    if not np.all(np.isfinite(w)) or np.any(w < 0) or not math.isclose(w.sum(), 1.0, abs_tol=1e-9):
        raise ValueError(
            f"weights (population shares P(phi)) must be >= 0 and sum to 1, got "
            f"{w.tolist()}; pass weights= explicitly for types whose shares do not"
        )
    return types, w / w.sum()


# ---------------------------------------------------------------------------------------------
# Assumption 2: the contraction condition


@dataclass(frozen=True)
class ContractionCondition:
    """The paper's Assumption 2 (contraction): ||A_cl(phi)|| + sum_phi' ||Q|| ||B K_2|| (1-||A_cl||)^-2 P(phi') < 1.

    Norms are spectral norms. ``value`` = max_phi ||A_cl(phi)|| + ``sum_term``; ``holds`` iff < 1.
    """

    value: float
    holds: bool
    acl_norms: tuple[float, ...]
    sum_term: float

    @property
    def max_acl_norm(self) -> float:
        return max(self.acl_norms)


def contraction_condition(types, weights=None) -> ContractionCondition:
    """Evaluate the contraction condition, Assumption 2 (Section V), for the types (and shares) of a game."""
    types, w = resolve_types(types, weights)
    norms, total = [], 0.0
    for t, p in zip(types, w):
        gains = lq_gains(t)
        a = float(np.linalg.norm(gains.A_cl, 2))
        norms.append(a)
        if p > 0:
            bk = float(np.linalg.norm(matmul(t.B, gains.K_2), 2))
            q = float(np.linalg.norm(t.Q, 2))
            total += math.inf if a >= 1.0 else q * bk / ((1.0 - a) * (1.0 - a)) * p
    value = max(norms) + total
    return ContractionCondition(
        value=float(value), holds=bool(value < 1.0), acl_norms=tuple(norms), sum_term=float(total)
    )


# ---------------------------------------------------------------------------------------------
# Stacked stationary form


@dataclass(frozen=True, eq=False)
class StackedForm:
    """Infinite-horizon MFE in stacked form: xbar_{k+1} = F xbar_k, g_k = G xbar_k.

    xbar stacks the type means (type-major, n_types * n); G stacks the co-states the same way.
    ``eigenvalues`` are F's (the stable generalised eigenvalues of the pencil).
    """

    F: np.ndarray
    G: np.ndarray
    eigenvalues: np.ndarray


def _blocks(types, gains):
    n = types[0].state_dim
    p = len(types)
    Acl = np.zeros((p * n, p * n))
    Hb = np.zeros((p * n, p * n))
    for i, (t, g) in enumerate(zip(types, gains)):
        sl = slice(i * n, (i + 1) * n)
        Acl[sl, sl] = g.A_cl
        Hb[sl, sl] = matmul(t.B, g.K_2)
    return Acl, Hb


def _qw(types, w) -> np.ndarray:
    """Stacked Q(phi) W with W = [P(1) I, ..., P(p) I] (mu = W xbar)."""
    n = types[0].state_dim
    Wm = np.kron(w[None, :], np.eye(n))
    return np.vstack([matmul(t.Q, Wm) for t in types])


# what both ways of finding no stacked form conclude (the CLI rewrites its advice for its users)
_NO_STACKED_FORM = (
    "no decaying stationary stacked form exists for these types (use tail='truncate' for a finite horizon)"
)


def stacked_form(types, weights=None) -> StackedForm:
    """F and G of the infinite-horizon MFE by ordered QZ on E s_{k+1} = M s_k, s = (xbar, g).

    E = [[I, blkdiag(B K_2)], [0, blkdiag(A_cl)^T]],  M = [[blkdiag(A_cl), 0], [Q W, I]].
    Raises ValueError when the pencil has not exactly n_types * n eigenvalues strictly inside the
    unit circle (no decaying stationary solution: e.g. a single type with A = 1, whose mean stays
    put), or when the stable subspace is not a graph over xbar.
    """
    types, w = resolve_types(types, weights)
    n, _ = check_game_dims(types)
    gains = [lq_gains(t) for t in types]
    d = len(types) * n
    Acl, Hb = _blocks(types, gains)
    I, Z0 = np.eye(d), np.zeros((d, d))
    E = np.block([[I, Hb], [Z0, Acl.T]])
    M = np.block([[Acl, Z0], [_qw(types, w), I]])
    try:
        _, _, alpha, beta, _, Zq = scipy.linalg.ordqz(M, E, sort="iuc", output="real")
    except ValueError:  # LAPACK cannot reorder when eigenvalues sit on or too near the unit circle
        raise ValueError(
            f"the MFE pencil's eigenvalues cannot be split at the unit circle (QZ reordering failed): {_NO_STACKED_FORM}"
        ) from None
    with np.errstate(divide="ignore", invalid="ignore"):
        mod = np.where(np.abs(beta) > 0, np.abs(alpha) / np.abs(beta), np.inf)
    n_stable = int(np.sum(mod < 1.0 - UNIT_CIRCLE_TOL))
    n_unit = int(np.sum(np.abs(mod - 1.0) <= UNIT_CIRCLE_TOL))
    if n_stable != d:
        raise ValueError(
            f"the MFE pencil has {n_stable} eigenvalues strictly inside the unit circle and {n_unit} "
            f"on it, {d} needed: {_NO_STACKED_FORM}"
        )
    if np.linalg.cond(Zq[:d, :d]) > 1e12:
        raise ValueError(
            "the stable deflating subspace of the MFE pencil is not a graph over the "
            "type means (Z11 singular): no stacked form g = G xbar"
        )
    # QZ decides existence; G itself comes from the doubling iteration on the same pencil, whose
    # arithmetic (unlike LAPACK's) does not depend on the CPU
    try:
        G = doubling(Acl, Acl.T, Hb, -_qw(types, w))
    except (FloatingPointError, ValueError, np.linalg.LinAlgError) as exc:
        raise ValueError(f"the stacked MFE form could not be computed ({exc})") from None
    # g_phi = -sum_j (A_cl^T)^j Q_phi mu_j vanishes for a type without state cost; the iteration
    # leaves rounding there, which exploitability would read as a gain
    for i, t in enumerate(types):
        if not np.any(t.Q):
            G[i * n : (i + 1) * n] = 0.0
    # F from G through the forward equation (I + Hb G) F = Acl; check the backward one
    F = solve(I + matmul(Hb, G), Acl)
    res = np.abs(matmul(Acl.T, G, F) - _qw(types, w) - G).max()
    if not np.isfinite(res) or res > 1e-8 * max(1.0, float(np.abs(G).max())):
        raise ValueError(f"the stacked MFE form is inaccurate (residual {res:.3g})")
    ev = _eigenvalues(F)
    ev = ev[np.argsort(-np.abs(ev))]
    return StackedForm(F=_frozen(F), G=_frozen(G), eigenvalues=ev)


# ---------------------------------------------------------------------------------------------
# The MF operator on a finite horizon


def _backward_g(AclT, Q, mu, g_tail):
    """g_k = A_cl^T g_{k+1} - Q mu_k, k = T..0, from g_{T+1} = g_tail. Shapes (p,n,n),(p,n,n),(T+1,n)."""
    T1 = mu.shape[0]
    g = np.empty((T1 + 1,) + g_tail.shape)
    g[T1] = g_tail
    Qmu = _apply(Q, mu[:, None, :])
    for k in range(T1 - 1, -1, -1):
        g[k] = _apply(AclT, g[k + 1]) - Qmu[k]
    return g


def _forward_x(Acl, Hb, x0, g):
    """xbar_{k+1} = A_cl xbar_k - B K_2 g_{k+1}, k = 0..T-1."""
    T1 = g.shape[0] - 1
    x = np.empty((T1,) + x0.shape)
    x[0] = x0
    Hg = _apply(Hb, g)
    for k in range(T1 - 1):
        x[k + 1] = _apply(Acl, x[k]) - Hg[k + 1]
    return x


def _apply(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """M[p] v[..., p] per type p: (p, i, j) matrices on (..., p, j) vectors, shape (..., p, i)."""
    return matmul(M, v[..., None])[..., 0]


@dataclass(frozen=True, eq=False)
class MeanFieldEquilibrium:
    """The MFE restricted to slots k = 0..horizon (see the module docstring for the tail).

    Attributes:
        types, weights: the game's types and P(phi).
        horizon: T; mu and xbar hold k = 0..T, g holds k = 0..T+1 (the controller uses g_{k+1}).
        tail: "stationary" (restriction of the infinite-horizon MFE) or "truncate" (mu = 0 past T).
        method: "direct" or "picard"; iterations: Picard iterations (0 for direct).
        gains: LQGains per type.
        mu: (T+1, n) MF trajectory mu*_k = sum_phi P(phi) xbar^phi_k.
        xbar: (T+1, n_types, n) type means.
        g: (T+2, n_types, n) co-states.
        g_tail: (n_types, n) the fixed g_{T+1} of the tail (G F^{T+1} xbar_0, or 0 if truncated).
        residual: sup_k ||mu_k - MF(mu)_k||_inf.
        F, G: stacked form (None if it does not exist), eigenvalues: F's eigenvalues.
        assumption: the contraction condition (Assumption 2) evaluated for these types.
    """

    types: tuple[AgentType, ...]
    weights: np.ndarray
    horizon: int
    tail: str
    method: str
    iterations: int
    gains: tuple[LQGains, ...]
    mu: np.ndarray
    xbar: np.ndarray
    g: np.ndarray
    g_tail: np.ndarray
    residual: float
    F: np.ndarray | None
    G: np.ndarray | None
    eigenvalues: np.ndarray | None
    assumption: ContractionCondition

    @property
    def n_types(self) -> int:
        return len(self.types)

    @property
    def state_dim(self) -> int:
        return self.mu.shape[1]

    @property
    def offsets(self) -> np.ndarray:
        """K_2 g_{k+1} per slot and type, shape (T+1, n_types, m): U_k = -K_1 Z_k - offsets[k]."""
        K2 = np.stack([gn.K_2 for gn in self.gains])
        return _apply(K2, self.g[1:])

    def operator(self, mu: np.ndarray) -> np.ndarray:
        """The MF operator on the horizon (same tail g_{T+1}): mu -> sum_phi P(phi) xbar^phi."""
        mu = np.asarray(mu, dtype=float).reshape(self.horizon + 1, self.state_dim)
        x, _ = _apply_operator(self.types, self.gains, mu, self.g_tail)
        return weighted_sum(self.weights, x, axis=1)


def _apply_operator(types, gains, mu, g_tail):
    AclT = np.stack([g.A_cl.T for g in gains])
    Acl = np.stack([g.A_cl for g in gains])
    Hb = np.stack([matmul(t.B, g.K_2) for t, g in zip(types, gains)])
    Q = np.stack([t.Q for t in types])
    x0 = np.stack([t.x0_mean for t in types])
    g = _backward_g(AclT, Q, mu, g_tail)
    return _forward_x(Acl, Hb, x0, g), g


def mean_field_equilibrium(
    types,
    horizon: int,
    tol: float = 1e-12,
    method: str = "direct",
    weights=None,
    tail: str = "stationary",
    max_iter: int = 100_000,
) -> MeanFieldEquilibrium:
    """Solve the MFE on slots 0..horizon.

    Args:
        types: a Network (P(phi) = counts / N), an AgentType, or a sequence of AgentType (shares).
        horizon: T >= 1.
        tol: Picard stops when sup-norm change < tol (the residual is reported in any case).
        method: "direct" (exact elimination) or "picard" (fixed-point iteration of MF).
        weights: P(phi), overriding the default.
        tail: "stationary" (default: restriction of the infinite-horizon MFE) or "truncate".
        max_iter: Picard iteration cap (a RuntimeWarning if reached; never an error).

    Warns AssumptionWarning when the paper's contraction condition (Assumption 2) fails (it does for the paper preset).
    """
    horizon, max_iter = _check_solver_options(horizon, max_iter, method, tail)
    types, w = resolve_types(types, weights)
    n, _ = check_game_dims(types)
    gains = tuple(lq_gains(t) for t in types)
    a3 = contraction_condition(types, w)
    _warn_unless_contraction(a3)
    x0 = np.stack([t.x0_mean for t in types])
    sf = _stacked_form_for_tail(types, w, tail)
    T1 = horizon + 1
    if tail == "stationary":
        x_stack = _stationary_means(sf.F, x0, T1)
        g_tail = matmul(sf.G, x_stack[T1]).reshape(x0.shape)
    else:
        g_tail = np.zeros(x0.shape)
    iterations = 0
    if method == "direct":
        xbar = x_stack[:T1].reshape((T1,) + x0.shape) if tail == "stationary" else _sweep(types, gains, w, x0, horizon)
        mu = weighted_sum(w, xbar, axis=1)
    else:
        mu, iterations = _picard(types, gains, w, x0, g_tail, T1, tol, max_iter)
    # the equilibrium's own xbar, g, and residual through the explicit operator
    x, g = _apply_operator(types, gains, mu, g_tail)
    residual = float(np.abs(mu - weighted_sum(w, x, axis=1)).max())
    if method == "picard":
        xbar = x
    return MeanFieldEquilibrium(
        types=types,
        weights=_frozen(w),
        horizon=horizon,
        tail=tail,
        method=method,
        iterations=iterations,
        gains=gains,
        mu=_frozen(mu),
        xbar=_frozen(xbar),
        g=_frozen(g),
        g_tail=_frozen(g_tail),
        residual=residual,
        F=None if sf is None else sf.F,
        G=None if sf is None else sf.G,
        eigenvalues=None if sf is None else sf.eigenvalues,
        assumption=a3,
    )


def _check_solver_options(horizon, max_iter, method: str, tail: str) -> tuple[int, int]:
    horizon = check_int("horizon", horizon, 1)
    max_iter = check_int("max_iter", max_iter, 1)
    check_choice("method", method, ("direct", "picard"))
    check_choice("tail", tail, ("stationary", "truncate"))
    return horizon, max_iter


def _warn_unless_contraction(a3: ContractionCondition) -> None:
    """AssumptionWarning, attributed to the caller of :func:`mean_field_equilibrium`."""
    if not a3.holds:
        warnings.warn(
            f"The contraction condition (Assumption 2) fails: max ||A_cl|| = {a3.max_acl_norm:.4g}, sum term "
            f"{a3.sum_term:.4g}, total {a3.value:.4g} >= 1; the MFE is computed anyway and its "
            "residual reported (the condition is sufficient, not necessary)",
            AssumptionWarning,
            stacklevel=3,
        )


def _stacked_form_for_tail(types, w, tail: str) -> StackedForm | None:
    """The stacked form; a truncated tail does without it (None) when it does not exist."""
    try:
        return stacked_form(types, w)
    except ValueError:
        if tail == "stationary":
            raise
        return None


def _stationary_means(F: np.ndarray, x0: np.ndarray, T1: int) -> np.ndarray:
    """Stacked type means xbar_k = F^k xbar_0, k = 0..T+1, shape (T+2, n_types * n)."""
    x_stack = np.empty((T1 + 1, x0.size))
    x_stack[0] = x0.reshape(-1)
    for k in range(T1):
        x_stack[k + 1] = matmul(F, x_stack[k])
    return x_stack


def _picard(types, gains, w, x0, g_tail, T1: int, tol: float, max_iter: int):
    """(mu, iterations) of mu <- MF(mu) from mu_k = mu_0; a RuntimeWarning if it stalls."""
    mu = np.broadcast_to(weighted_sum(w, x0), (T1, x0.shape[1])).copy()
    for iterations in range(1, max_iter + 1):  # noqa: B007 (returned after the loop)
        x, _ = _apply_operator(types, gains, mu, g_tail)
        new = weighted_sum(w, x, axis=1)
        step = float(np.abs(new - mu).max())
        mu = new
        if not np.isfinite(step):
            warnings.warn(
                "Picard iteration diverged (non-finite iterate); use method='direct'", RuntimeWarning, stacklevel=3
            )
            break
        if step < tol:
            break
    else:
        warnings.warn(
            f"Picard iteration did not reach tol = {tol:g} in {max_iter} iterations (last change {step:.3g})",
            RuntimeWarning,
            stacklevel=3,
        )
    return mu, iterations


def _sweep(types, gains, w, x0, horizon):
    """Exact elimination of the boundary-value problem with g_{T+1} = 0 (tail='truncate')."""
    p, n = x0.shape
    d = p * n
    Acl, Hb = _blocks(types, gains)
    Qw = _qw(types, w)
    P = np.zeros((d, d))
    Fk = np.empty((horizon, d, d))
    I = np.eye(d)
    # g_{k+1} = P_{k+1} xbar_{k+1}  =>  xbar_{k+1} = (I + Hb P_{k+1})^-1 Acl xbar_k = F_k xbar_k
    for k in range(horizon, -1, -1):
        F = solve(I + matmul(Hb, P), Acl)
        if k < horizon:
            Fk[k] = F
        P = matmul(Acl.T, P, F) - Qw
    x = np.empty((horizon + 1, d))
    x[0] = x0.reshape(-1)
    for k in range(horizon):
        x[k + 1] = matmul(Fk[k], x[k])
    return x.reshape(horizon + 1, p, n)


def mf_operator_norm(eq: MeanFieldEquilibrium) -> float:
    """Induced inf-norm of the linear part of the MF operator on eq's horizon (dense; small n*T).

    Below 1 for the paper preset although the contraction assumption fails (docs/theory.md §6.6).
    """
    T1, n = eq.horizon + 1, eq.state_dim
    if T1 * n > 4000:
        raise ValueError(f"horizon * n = {T1 * n} too large for the dense operator (max 4000)")
    L = np.zeros((T1 * n, T1 * n))
    for t, gn, pw in zip(eq.types, eq.gains, eq.weights):
        if pw == 0:
            continue
        # powers of A_cl: Pw[d] = A_cl^d
        Pw = np.empty((T1 + 1, n, n))
        Pw[0] = np.eye(n)
        for d in range(1, T1 + 1):
            Pw[d] = gn.A_cl @ Pw[d - 1]
        # Gm[j, l]: g_j = -sum_{l>=j} (A_cl^T)^(l-j) Q mu_l, j = 1..T (g_{T+1} is the fixed tail)
        j = np.arange(1, T1)[:, None]
        l = np.arange(T1)[None, :]
        dl = np.clip(l - j, 0, None)
        Gm = -np.einsum("jlba,bc->jlac", Pw[dl], t.Q) * (l >= j)[..., None, None]
        # Xm[k, j]: xbar_k = -sum_{j<k} A_cl^(k-1-j) B K_2 g_{j+1}, k = 0..T, j = 0..T-1
        k = np.arange(T1)[:, None]
        jj = np.arange(T1 - 1)[None, :]
        dk = np.clip(k - 1 - jj, 0, None)
        Xm = -np.einsum("kjab,bc->kjac", Pw[dk], t.B @ gn.K_2) * (jj < k)[..., None, None]
        Lphi = np.einsum("kjab,jlbc->kalc", Xm, Gm, optimize=True).reshape(T1 * n, T1 * n)
        L += pw * Lphi
    return float(np.abs(L).sum(axis=1).max())
