"""Epsilon-Nash, measured: exploitability of the MFE policy in the N-agent game (Section V, Theorem 5).

For each N and type phi: fix the N-1 others on the MFE policy; agent i (of type phi) plays either
the MFE policy or its best response (BR). Exploitability eps = J_i(MFE) - J_i(BR) >= 0, computed
from exact mean/covariance recursions (no Monte Carlo).

Information structure. Agent i's BR is taken over policies adapted to its *own* decoder history
(Z_i, its AoI, k): the decentralised structure of the MFG, and what an RL agent of consensus_v0
observes (not the paper's centralised I^{C_i}, which would let it track the others' noise).
The others' states are then independent of agent i's information, and with
mu^N = (1/N) sum_j X_j,

    ||X_i - mu^N||_Q^2 = ||X_i - r_k||^2_{Q'} + (others' fluctuation, policy-independent),
    Q' = (1 - 1/N)^2 Q,   r_k = sum_{j != i} xbar^{phi_j}_k / (N - 1),

so the BR is an LQ tracking problem with weight Q' and reference r (docs/theory.md §7.2). The
others' means xbar^phi_k are the MFE type means (their mean dynamics do not depend on the
schedule); beyond the horizon they follow the stacked form xbar_{k+1} = F xbar_k.

Decoder. The scheduler looks at ages only, so agent i's AoI process is exogenous to its control;
the error e = X - Z is zero-mean, orthogonal to Z, with covariance a function of the AoI, and the
innovation delta_k = Z_k - A Z_{k-1} - B U_{k-1} is a martingale difference. Certainty equivalence
then makes the BR linear in Z with deterministic gains, and both costs depend on the schedule only
through D_k = Cov(delta_k) and E_k = Cov(e_k) (:class:`DeliveryMoments`). ``information="full"``:
Z = X (every slot delivers; D_0 = x0_cov, D_k = C_W, E_k = 0): exact LQ. ``"decoder"``: agent i's AoI
follows the *relaxed* policy of Proposition 1 (randomised threshold, independent of the others),
solved exactly as a Markov chain; this ignores the hard-capacity coupling of MATB-P, which
vanishes as N grows (Section IV). Any other AoI law enters through ``moments=`` (e.g.
:func:`delivery_moments_from_ages` on simulated MATB-P ages). Slot convention as in
``matbp_envs.core.consensus``: the BS schedules from tau_k, a delivery in slot k sets Z_k = X_k,
the age seen with Z_k is tau_{k+1}, and the decoder's prior is Z = x0_mean (``z_prior="mean"``).

Horizon. The paper's game has an infinite horizon; on a window of T slots we value the future
after T by the BR problem's own infinite-horizon value function V'(Z_T) = Z_T^T K' Z_T + 2 g'_T^T Z_T
(``terminal="value"``, default). Then the BR is the stationary BR policy U = -K'_1 Z - K'_2 g'_{k+1},
eps >= 0 exactly, eps = 0 at N = infinity, and no end-of-horizon effect enters.
``terminal="none"`` is the literal T-slot game (BR by a time-varying Riccati sweep); there eps
contains an O(1/T) horizon effect that does not vanish with N.

eps is reported per slot: (total over the window, terminal included) / T.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from matbp_envs.model import AgentType, Network, check_choice, check_int_sequence, counts_from_shares, make_network
from matbp_envs.model.numerics import line_fit, log, matmul, solve, weighted_sum
from matbp_envs.theory.mfe import (
    MeanFieldEquilibrium,
    check_game_dims,
    dare_gains,
    doubling,
    mean_field_equilibrium,
    resolve_types,
)

__all__ = [
    "DeliveryMoments",
    "full_information_moments",
    "relaxed_delivery_moments",
    "delivery_moments_from_ages",
    "Exploitability",
    "exploitability",
    "policy_cost",
    "best_response",
    "centralised_exploitability",
]


@dataclass(frozen=True, eq=False)
class DeliveryMoments:
    """How the schedule enters agent i's costs, per slot k = 0..T.

    D[k] = Cov(delta_k), the innovation Z_k - A Z_{k-1} - B U_{k-1} (D[0] = Cov(Z_0));
    E[k] = Cov(e_k), e_k = X_k - Z_k. Shapes (T+1, n, n).
    """

    D: np.ndarray
    E: np.ndarray


def _error_covs(agent_type: AgentType, size: int) -> np.ndarray:
    """P(a) = sum_{l=1..a} A^{l-1} C_W (A^{l-1})^T for a = 0..size-1."""
    A, C = agent_type.A, agent_type.C_W
    n = A.shape[0]
    P = np.zeros((size, n, n))
    for a in range(1, size):
        P[a] = matmul(A, P[a - 1], A.T) + C
    return P


def full_information_moments(agent_type: AgentType, horizon: int) -> DeliveryMoments:
    """Z = X at every slot: D_0 = x0_cov, D_k = C_W, E_k = 0."""
    n = agent_type.state_dim
    D = np.broadcast_to(agent_type.C_W, (horizon + 1, n, n)).copy()
    D[0] = agent_type.x0_cov
    return DeliveryMoments(D=D, E=np.zeros((horizon + 1, n, n)))


def relaxed_delivery_moments(agent_type: AgentType, p: float, kappa: int, eta: float, horizon: int) -> DeliveryMoments:
    """Exact moments under the randomised threshold policy (attempt if tau > kappa, w.p. eta at
    tau == kappa), erasure p, tau_0 = 0, decoder prior x0_mean: a Markov chain on the age.

    Ages beyond a cap M with (max(p, p rho(A)^2))^(M - kappa) < 1e-30 are lumped at M.
    """
    if not (0.0 <= p < 1.0):
        raise ValueError(f"p must be in [0, 1), got {p}")
    if p * agent_type.spectral_radius**2 >= 1.0:
        raise ValueError(f"type {agent_type.label}: p * rho(A)^2 >= 1, the error covariance diverges")
    decay = max(p, p * agent_type.spectral_radius**2)
    extra = 2 if decay == 0.0 else int(math.ceil(30 * log(10.0) / -log(decay))) + 2
    M = int(kappa) + extra
    P = _error_covs(agent_type, M + 2)
    ages = np.arange(M + 1)
    attempt = np.where(ages > kappa, 1.0, np.where(ages == kappa, float(eta), 0.0))
    succ = attempt * (1.0 - p)
    n = agent_type.state_dim
    A, S0 = agent_type.A, agent_type.x0_cov
    D = np.empty((horizon + 1, n, n))
    E = np.empty((horizon + 1, n, n))
    ever = np.zeros(M + 1)  # P(tau_k = t, some delivery before slot k)
    never = 1.0  # P(no delivery before slot k); then tau_k = k
    # never * C0, C0 = Cov of X_k - x0 propagated (A^k S0 A^k^T + P(k)): the product, as C0 alone
    # overflows for rho(A) > 1 on long horizons (and 0 * inf is NaN) while never * C0 -> 0
    nC0 = S0.copy()
    for k in range(horizon + 1):
        s_never = succ[min(k, M)]
        D[k] = weighted_sum(ever * succ, P[1 : M + 2]) + s_never * nC0
        E[k] = weighted_sum(ever * (1.0 - succ), P[1 : M + 2]) + (1 - s_never) * nC0
        new = np.zeros(M + 1)
        new[0] = (ever * succ).sum() + never * s_never
        stay = ever * (1.0 - succ)
        new[1:] = stay[:-1]
        new[M] += stay[M]
        ever = new
        nC0 = (1.0 - s_never) * (matmul(A, nC0, A.T) + never * agent_type.C_W)
        never *= 1.0 - s_never
    return DeliveryMoments(D=D, E=E)


def delivery_moments_from_ages(agent_type: AgentType, ages: np.ndarray) -> DeliveryMoments:
    """Moments from simulated ages of agents of one type (any scheduler, e.g. MATB-P).

    ``ages``: int array (..., T+1) of the age seen with Z_k, i.e. tau_{k+1} (0 if slot k delivered),
    for agents of this type (leading axes: runs and agents, averaged over). Exact given the age
    law, up to its sampling error; the decoder prior is x0_mean.
    """
    ages = np.asarray(ages)
    if ages.ndim < 1 or not np.issubdtype(ages.dtype, np.integer) or np.any(ages < 0):
        raise ValueError("ages must be a non-negative integer array (..., T+1)")
    a = ages.reshape(-1, ages.shape[-1])
    T1 = a.shape[1]
    k = np.arange(T1)
    prev = np.concatenate([np.zeros((a.shape[0], 1), dtype=a.dtype), a[:, :-1]], axis=1)
    never_before = prev == k[None, :]  # tau_k = k: nothing delivered before slot k
    delivered = a == 0
    P = _error_covs(agent_type, int(a.max()) + 2)
    A, n = agent_type.A, agent_type.state_dim
    C0 = np.empty((T1, n, n))
    C0[0] = agent_type.x0_cov
    for j in range(1, T1):
        C0[j] = matmul(A, C0[j - 1], A.T) + agent_type.C_W
    # innovation covariance of a delivery at slot k: P(tau_k + 1), or C0_k if never delivered
    inno_ever = P[prev + 1]
    cov_k = np.where(never_before[..., None, None], C0[None], inno_ever)
    D = (delivered[..., None, None] * cov_k).mean(axis=0)
    # error covariance at slot k: 0 if delivered, else P(a_k) (or C0_k if never delivered by k)
    err = np.where((never_before & ~delivered)[..., None, None], C0[None], P[a])
    E = (~delivered[..., None, None] * err).mean(axis=0)
    return DeliveryMoments(D=D, E=E)


# ---------------------------------------------------------------------------------------------
# Exact costs of linear policies and the best response (batched over a leading axis)


def policy_cost(A, B, Qp, R, L, v, r, m0, moments: DeliveryMoments, terminal=None):
    """Exact expected cost of U_k = -L_k Z_k - v_k, k = 0..T-1, for one agent tracking r.

    Returns (running cost per slot (T,), terminal value E[Z_T^T P_T Z_T + 2 p_T^T Z_T]).
    L: (T, m, n) or (m, n); v: (T, m); r: (T+1, n); terminal: (P_T, p_T) or None.
    Running cost at k: E||X_k - r_k||^2_Q' + E||U_k||^2_R with X = Z + e, e orthogonal to Z.
    """
    T = v.shape[0]
    L = np.broadcast_to(L, (T,) + np.shape(L)[-2:])
    m, S = np.array(m0, dtype=float), moments.D[0].copy()
    out = np.empty(T)
    for k in range(T):
        d = m - r[k]
        u = matmul(L[k], m) + v[k]
        out[k] = (
            matmul(d, Qp, d)
            + np.trace(matmul(Qp, S + moments.E[k]))
            + matmul(u, R, u)
            + np.trace(matmul(L[k].T, R, L[k], S))
        )
        Acl = A - matmul(B, L[k])
        m = matmul(Acl, m) - matmul(B, v[k])
        S = matmul(Acl, S, Acl.T) + moments.D[k + 1]
    term = 0.0
    if terminal is not None:
        PT, pT = terminal
        term = float(np.trace(matmul(PT, S + np.outer(m, m))) + 2 * matmul(pT, m))
    return out, term


def best_response(A, B, Qp, R, r, terminal):
    """The BR (L_k, v_k) of the tracking problem, terminal (P_T, p_T): backward Riccati sweep."""
    T = r.shape[0] - 1
    P, pv = terminal
    n, mdim = B.shape
    L = np.empty((T, mdim, n))
    v = np.empty((T, mdim))
    for k in range(T - 1, -1, -1):
        H = R + matmul(B.T, P, B)
        L[k] = solve(H, matmul(B.T, P, A))
        v[k] = solve(H, matmul(B.T, pv))
        Acl = A - matmul(B, L[k])
        P = Qp + matmul(A.T, P, Acl)
        P = 0.5 * (P + P.T)
        pv = matmul(Acl.T, pv) - matmul(Qp, r[k])
    return L, v


def _stein(AT, F, C):
    """X = AT X F + C (X: n x d), by the Kronecker form (small)."""
    n, d = C.shape
    M = np.eye(n * d) - np.kron(F.T, AT)
    return solve(M, C.reshape(-1, order="F")).reshape((n, d), order="F")


# ---------------------------------------------------------------------------------------------
# The measurement


@dataclass(frozen=True, eq=False)
class Exploitability:
    """eps[N, phi] = J_i(MFE) - J_i(BR) per slot, and the costs, for agent i of type phi.

    Attributes:
        n_agents: the N's; type_labels: one per type; counts: (len N, n_types) N_phi.
        epsilon: (len N, n_types), per slot, terminal value included (NaN where N_phi = 0).
        cost_mfe, cost_br: true per-slot cost of agent i over the window (consensus cost with
            mu^N, including the others' fluctuation), without the terminal value.
        slopes: log-log slope of eps against N per type (least squares over the list);
        slope_max: the slope of max_phi eps.
        information, terminal, horizon: what was computed.
    """

    n_agents: tuple[int, ...]
    type_labels: tuple[str, ...]
    counts: np.ndarray
    epsilon: np.ndarray
    cost_mfe: np.ndarray
    cost_br: np.ndarray
    slopes: np.ndarray
    slope_max: float
    information: str
    terminal: str
    horizon: int

    @property
    def relative(self) -> np.ndarray:
        return self.epsilon / self.cost_mfe

    def table(self) -> str:
        head = f"{'N':>6}  " + "  ".join(f"{'eps ' + l:>14}  {'eps/J':>9}" for l in self.type_labels)
        lines = [
            f"exploitability of the MFE policy ({self.information} information, "
            f"terminal={self.terminal}, T={self.horizon}), per slot",
            head,
        ]
        for i, n in enumerate(self.n_agents):
            lines.append(
                f"{n:>6}  "
                + "  ".join(
                    f"{self.epsilon[i, j]:>14.4e}  {self.relative[i, j]:>9.2e}" for j in range(len(self.type_labels))
                )
            )
        if len(self.n_agents) >= 2:  # a slope needs two N's
            lines.append(
                "slope  "
                + "  ".join(f"{s:>14.3f}  {'':>9}" for s in self.slopes)
                + f"   (max over types: {self.slope_max:.3f}; the paper's bound: -0.5)"
            )
        return "\n".join(lines)


def _counts(shares: np.ndarray, n: int) -> np.ndarray:
    return np.array(counts_from_shares(n, shares))


def _slope(ns, eps) -> float:
    ok = np.isfinite(eps) & (eps > 0)
    if ok.sum() < 2:
        return float("nan")
    return float(line_fit(log(np.asarray(ns, float)[ok]), log(eps[ok]))[0])


def _resolve(network_or_params, capacity_ratio, erasure_prob):
    if isinstance(network_or_params, Network):
        net = network_or_params
        shares = np.array(net.counts, dtype=float) / net.n_agents
        alpha = net.capacity / net.n_agents if capacity_ratio is None else capacity_ratio
        p = net.erasure_prob if erasure_prob is None else erasure_prob
        return net.types, shares, alpha, p
    if isinstance(network_or_params, str):
        network_or_params = {"preset": network_or_params}
    if isinstance(network_or_params, dict):
        kw = dict(network_or_params)
        kw.setdefault("n_agents", 900)
        if capacity_ratio is not None:
            kw["capacity_ratio"] = capacity_ratio
        if erasure_prob is not None:
            kw["erasure_prob"] = erasure_prob
        return _resolve(make_network(**kw), None, None)
    types, shares = resolve_types(network_or_params)
    return (
        types,
        shares,
        0.25 if capacity_ratio is None else capacity_ratio,
        0.2 if erasure_prob is None else erasure_prob,
    )


def exploitability(
    network_or_params,
    n_agents_list: Sequence[int] = (9, 30, 90, 300, 900),
    horizon: int = 500,
    information: str = "full",
    terminal: str = "value",
    equilibrium: MeanFieldEquilibrium | None = None,
    capacity_ratio: float | None = None,
    erasure_prob: float | Sequence[float] | None = None,
    moments: Callable[[Network], Sequence[DeliveryMoments]] | None = None,
) -> Exploitability:
    """Exploitability of the MFE policy for every N in ``n_agents_list`` and every type.

    Args:
        network_or_params: a Network (its types, shares counts/N, C/N and p), a dict of
            :func:`~matbp_envs.model.make_network` keywords, a preset name, or a sequence of
            AgentType (their shares; then ``capacity_ratio``/``erasure_prob``, default 0.25/0.2).
            ``erasure_prob`` is one p for every type or one per type.
        n_agents_list: the N's (agents split over types by largest remainder).
        horizon: T, the window (slots 0..T-1).
        information: "full" (Z = X) or "decoder" (AoI of the relaxed policy, exact chain; or
            ``moments``).
        terminal: "value" (default: infinite-horizon continuation after T) or "none".
        equilibrium: a solved MFE (tail="stationary", horizon >= T); default: solved here with the
            limiting shares P(phi).
        moments: for "decoder", a function network -> one DeliveryMoments per type (horizon+1
            slots), replacing the relaxed chain (e.g. from simulated MATB-P ages).
    """
    _check_options(information, terminal, moments)
    types, shares, alpha, p = _resolve(network_or_params, capacity_ratio, erasure_prob)
    check_game_dims(types)
    ns = _population_sizes(n_agents_list)
    equilibrium = _stationary_equilibrium(equilibrium, types, shares, horizon)
    T = int(horizon)
    eps = np.full((len(ns), len(types)), np.nan)
    cost_mfe = np.full_like(eps, np.nan)
    cost_br = np.full_like(eps, np.nan)
    counts_all = np.zeros((len(ns), len(types)), dtype=int)
    for a, N in enumerate(ns):
        counts = _counts(shares, N)
        counts_all[a] = counts
        mom = _agent_moments(types, counts, N, alpha, p, T, information, moments)
        covx = _others_state_covs(types, counts, equilibrium, mom, T)
        for j, t in enumerate(types):
            if counts[j]:
                eps[a, j], cost_mfe[a, j], cost_br[a, j] = _type_exploitability(
                    t, j, counts, N, equilibrium, mom[j], covx, T, terminal
                )
    slopes = np.array([_slope(ns, eps[:, j]) for j in range(len(types))])
    return Exploitability(
        n_agents=ns,
        type_labels=tuple(t.label for t in types),
        counts=counts_all,
        epsilon=eps,
        cost_mfe=cost_mfe,
        cost_br=cost_br,
        slopes=slopes,
        slope_max=_slope(ns, np.nanmax(eps, axis=1)),
        information=information,
        terminal=terminal,
        horizon=T,
    )


def _check_options(information: str, terminal: str, moments) -> None:
    check_choice("information", information, ("full", "decoder"))
    check_choice("terminal", terminal, ("value", "none"))
    if moments is not None and information != "decoder":
        raise ValueError("moments= applies to information='decoder'")


def _population_sizes(n_agents_list) -> tuple[int, ...]:
    ns = check_int_sequence("n_agents_list", n_agents_list, 2)
    if not ns:
        raise ValueError(f"n_agents_list must hold integers >= 2, got {n_agents_list!r}")
    return ns


def _stationary_equilibrium(equilibrium, types, shares, horizon) -> MeanFieldEquilibrium:
    """The MFE the others play (solved with the limiting shares unless given): stationary tail."""
    if equilibrium is None:
        equilibrium = mean_field_equilibrium(types, horizon, weights=shares)
    if equilibrium.tail != "stationary" or equilibrium.F is None:
        raise ValueError(
            "exploitability needs an equilibrium with tail='stationary' (the others' "
            "means beyond the window follow the stacked form)"
        )
    if equilibrium.horizon < horizon:
        raise ValueError(f"the equilibrium covers {equilibrium.horizon} slots, {horizon} needed")
    return equilibrium


def _agent_moments(types, counts, N, alpha, p, T, information, moments) -> list:
    """Agent i's D_k, E_k per type in the N-agent game (None for a type with no agent); each
    type's AoI law on its own link (``p``: one erasure probability, or one per type)."""
    if information == "full":
        return [full_information_moments(t, T) for t in types]
    C = int(math.floor(alpha * N + 0.5))
    net = Network(types=types, counts=tuple(int(c) for c in counts), capacity=C, erasure_prob=p)
    if moments is not None:
        return list(moments(net))
    from matbp_envs.theory.relaxed import relaxed_solution

    sol = relaxed_solution(net)
    return [
        relaxed_delivery_moments(t, net.erasure_probs[j], int(sol.thresholds[j]), float(sol.boundary_prob[j]), T)
        if counts[j]
        else None
        for j, t in enumerate(types)
    ]


def _others_state_covs(types, counts, equilibrium, mom, T) -> list:
    """Cov(X_k), k < T, per type of an agent on the MFE policy (zeros for a type with no agent)."""
    n = types[0].state_dim
    covx = []
    for j, t in enumerate(types):
        if counts[j] == 0 or mom[j] is None:
            covx.append(np.zeros((T, n, n)))
            continue
        covx.append(_mfe_state_cov(t, equilibrium.gains[j], mom[j], T))
    return covx


def _type_exploitability(
    t: AgentType, j: int, counts, N: int, equilibrium, mom: DeliveryMoments, covx, T: int, terminal: str
) -> tuple[float, float, float]:
    """(eps_phi(N), J_i(MFE), J_i(BR)) per slot for agent i of type phi = j."""
    n = t.state_dim
    others, Qp, r = _tracking_problem(t, j, counts, N, equilibrium, T)
    value = _continuation_value(t, others, N, Qp, equilibrium, T)
    L_br, v_br = best_response(t.A, t.B, Qp, t.R, r, value if terminal == "value" else (np.zeros((n, n)), np.zeros(n)))
    value_T = value if terminal == "value" else None
    run_m, term_m = policy_cost(
        t.A, t.B, Qp, t.R, equilibrium.gains[j].K_1, equilibrium.offsets[:T, j], r, t.x0_mean, mom, value_T
    )
    run_b, term_b = policy_cost(t.A, t.B, Qp, t.R, L_br, v_br, r, t.x0_mean, mom, value_T)
    fluct = _others_fluctuation(t, others, covx, N)
    return ((run_m.sum() + term_m - run_b.sum() - term_b) / T, (run_m.sum() + fluct) / T, (run_b.sum() + fluct) / T)


def _tracking_problem(t: AgentType, j: int, counts, N: int, equilibrium, T: int):
    """Agent i's BR problem: the others' counts, the weight Q' = (1 - 1/N)^2 Q, the reference r."""
    others = counts.astype(float).copy()
    others[j] -= 1
    scale = (1.0 - 1.0 / N) ** 2
    Qp = scale * t.Q
    r = weighted_sum(others, equilibrium.xbar[: T + 1], axis=1) / (N - 1)
    return others, Qp, r


def _continuation_value(t: AgentType, others, N: int, Qp, equilibrium, T: int):
    """(K', g'_T) of the BR problem's value after the window, V'(Z) = Z^T K' Z + 2 g'_T^T Z.

    K' solves the DARE with Q'; beyond T the reference is r = C_r xbar with xbar_{k+1} = F xbar_k,
    so g'_T = Gamma xbar_T with Gamma = A'_cl^T Gamma F - Q' C_r (a Stein equation).
    """
    gains_p = dare_gains(t.A, t.B, Qp, t.R, t.label)
    Cw = np.kron(others[None, :] / (N - 1), np.eye(t.state_dim))  # r = Cw xbar (stacked)
    Gam = _stein(gains_p.A_cl.T, equilibrium.F, -matmul(Qp, Cw))
    return gains_p.K, matmul(Gam, equilibrium.xbar[T].reshape(-1))


def _others_fluctuation(t: AgentType, others, covx, N: int) -> float:
    """sum_k (1/N^2) sum_{j != i} tr(Q Cov X_j,k): the others' fluctuation in agent i's cost."""
    var_s = sum(others[q] * covx[q] for q in range(len(covx)))  # (T, n, n)
    return float((t.Q[None] * np.swapaxes(var_s, -1, -2)).sum()) / (N * N)


def _mfe_state_cov(t: AgentType, gains, mom: DeliveryMoments, T: int) -> np.ndarray:
    """Cov(X_k) = Cov(Z_k) + E_k, k < T, of an agent on the MFE policy (means do not matter)."""
    S = mom.D[0].copy()
    out = np.empty((T,) + S.shape)
    for k in range(T):
        out[k] = S + mom.E[k]
        S = matmul(gains.A_cl, S, gains.A_cl.T) + mom.D[k + 1]
    return out


def _stationary_cost(A, B, Q, R, L, W) -> float:
    """Average cost per slot of s' = (A - B L) s + w, w ~ (0, W), u = -L s."""
    Acl = A - matmul(B, L)
    n = Acl.shape[0]
    # S = Acl S Acl^T + W, row-major vec: (I - Acl (x) Acl) vec S = vec W
    S = solve(np.eye(n * n) - np.kron(Acl, Acl), W.reshape(-1)).reshape(n, n)
    return float(np.trace(matmul(Q + matmul(L.T, R, L), S)))


def centralised_exploitability(
    network_or_params,
    n_agents_list: Sequence[int] = (9, 30, 90, 300, 900),
    capacity_ratio: float | None = None,
    erasure_prob: float | None = None,
) -> Exploitability:
    """Exploitability against deviations that see the *others'* states too (the paper's I^{C_i}).

    Full information, stationary regime, fluctuation part only: under the MFE policy each other
    agent's deviation from its type mean follows x~' = A_cl x~ + w, so agent i can observe and track
    the others' mean deviation delta_phi per type (delta_phi' = A_cl,phi delta_phi + wbar_phi,
    Cov wbar_phi = C_W,phi / N'_phi, N'_phi the *other* agents of type phi). Its best response is the
    LQ problem on s = (x~_i, delta_1, ..., delta_K) with cost ||(1-1/N) x~_i - sum_phi (N'_phi/N)
    delta_phi||_Q^2 + ||u||_R^2; the MFE policy is u = -K_1 x~_i. The mean (tracking) part of the
    exploitability is the same as for decentralised deviations and is not included, so this is a
    lower bound on the centralised exploitability; it decays like 1/N (the decentralised one like
    1/N^2), both faster than the paper's O(1/sqrt(min N_phi)).
    """
    types, shares, _, _ = _resolve(network_or_params, capacity_ratio, erasure_prob)
    check_game_dims(types)
    K = len(types)
    gains = [dare_gains(t.A, t.B, t.Q, t.R, t.label) for t in types]
    ns = _population_sizes(n_agents_list)
    eps = np.full((len(ns), K), np.nan)
    cost_mfe = np.full((len(ns), K), np.nan)
    counts = np.array([_counts(shares, N) for N in ns])
    for a, N in enumerate(ns):
        for i, t in enumerate(types):
            if counts[a, i] == 0:
                continue
            others = counts[a].astype(float)
            others[i] -= 1
            A, B, W, Q, L_mfe = _fluctuation_system(i, others, N, types, gains)
            P = doubling(A, A.T, matmul(B, solve(t.R, B.T)), Q, symmetric=True)
            L_br = solve(t.R + matmul(B.T, P, B), matmul(B.T, P, A))
            cost_mfe[a, i] = _stationary_cost(A, B, Q, t.R, L_mfe, W)
            eps[a, i] = cost_mfe[a, i] - _stationary_cost(A, B, Q, t.R, L_br, W)
    slopes = np.array([_slope(ns, eps[:, j]) for j in range(K)])
    return Exploitability(
        ns,
        tuple(t.label for t in types),
        counts,
        eps,
        cost_mfe,
        cost_mfe - eps,
        slopes,
        _slope(ns, np.nanmax(eps, axis=1)),
        "centralised (fluctuation)",
        "stationary",
        0,
    )


def _fluctuation_system(i: int, others, N: int, types, gains):
    """Agent i's LQ problem on s = (x~_i, delta_phi for the types with other agents).

    Returns (A, B, W, Q, L_mfe): dynamics, noise covariance, state weight of
    ||(1-1/N) x~_i - sum_phi (N'_phi/N) delta_phi||_Q^2, and the MFE policy u = -K_1 x~_i.
    """
    t = types[i]
    n, m = t.state_dim, t.control_dim
    blocks = [j for j in range(len(types)) if others[j] > 0]
    dim = n * (1 + len(blocks))
    A = np.zeros((dim, dim))
    W = np.zeros((dim, dim))
    A[:n, :n], W[:n, :n] = t.A, t.C_W
    M = np.zeros((n, dim))
    M[:, :n] = (1 - 1 / N) * np.eye(n)
    for b, j in enumerate(blocks, start=1):
        sl = slice(b * n, (b + 1) * n)
        A[sl, sl] = gains[j].A_cl
        W[sl, sl] = types[j].C_W / others[j]
        M[:, sl] = -(others[j] / N) * np.eye(n)
    B = np.zeros((dim, m))
    B[:n] = t.B
    Q = matmul(M.T, t.Q, M)
    L_mfe = np.zeros((m, dim))
    L_mfe[:, :n] = gains[i].K_1
    return A, B, W, Q, L_mfe
