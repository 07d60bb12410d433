"""The exact optimum of the hard-capacity problem (P1) for small networks (docs/theory.md §4.5).

Relative value iteration (RVI) over the joint AoI state, reduced by symmetry: agents of one type
share a cost and a link, so they are exchangeable and the state is, per type, the multiset of
ages (stored as the ages sorted in decreasing order). Ages saturate at a cap M (the envs' rule:
tau_{k+1} = min(tau_k + 1, M) unless delivered), so the chain is the envs' chain with
``max_age = M`` and its optimum g_M is exact for that chain.

Two reductions of the actions, both proved by a pathwise coupling (same erasure draws) that keeps
every type's sorted ages componentwise no larger, so that every slot costs no more (c is
non-decreasing):

- *Attempt exactly C.* Attempting one more agent changes its next age from min(tau + 1, M) to 0
  or leaves it: never larger.
- *Within a type, the oldest first.* Let policy pi attempt k agents of a type at ranks
  s_1 < ... < s_k of its sorted ages x, and pi' the k oldest of y <= x (ranks n-k+1..n). Pair the
  i-th attempted of each and share their erasure. Removing rank r >= s from y and rank s from x
  keeps y <= x (for j < s: y_j <= x_j; for s <= j < r: y_j <= y_{j+1} <= x_{j+1}; for j >= r:
  y_{j+1} <= x_{j+1}); removing the delivered pairs top down, adding 1 (capped) and the zeros of
  the deliveries keeps it. So pi' (history-dependent: it simulates pi) costs no more than pi, and
  a stationary policy of the restricted MDP is optimal among all.

An action is then k = (k_phi) with sum k = C, 0 <= k_phi <= N_phi: attempt the k_phi oldest of
each type. The 2^C delivery patterns of the attempted agents give the successors.

*States.* From the start (every age 0), agents delivered at slot t - j - 1 have age j and at most
C are delivered per slot, so the reachable set is: at every age j < M at most C agents, except at
the largest occupied age (the agents never delivered yet). It is closed, and entered by every
run; it is enumerated from the start state by breadth-first search.

*RVI.* With the aperiodicity transform P -> (P + I)/2 (same gain, same optimal policies),
h <- T h - (T h)(0). For every h the increment d = T h - h brackets the optimal gain:
min d <= g_M <= max d (summing c(x_k) + (P h)(x_k) >= h(x_k) + min d along any policy's path, and
the same with <= max d along the greedy policy's). RVI stops when max d - min d < tol.

*Truncation bound.* Let M' >= M be any larger cap (the envs' default, ``env_max_age``).

- Lower: g_M <= g_{M'}. The chain capped at M is the chain capped at M' seen through
  min(tau, M) (lumpable for every action), with costs c(min(tau, M)) <= c(tau); every policy of
  the larger chain is a history-dependent policy of the smaller one (an agent's true age is the
  time since its last delivery), and stationary policies are optimal among those.
- Upper: a policy pi+ of the M'-chain. Agents whose true age is >= M (lumped age M) are attempted
  first, oldest first; the rest of the C attempts as an optimised lumped policy chooses. Agent i
  enters lumped age M with rank r <= N among the agents there; ranks only fall (later entrants
  are younger), the oldest is attempted in every slot and delivered with probability
  >= 1 - p_max, and once i's rank is <= C it is attempted in every slot. So its time D at lumped
  age M satisfies D <=_st G_0 + G_1 + ... + G_K, K = N - C, independent geometrics with success
  1 - p_phi (G_0) and 1 - p_max (the rest), and the cost above c(M) that the visit adds is at most
  X_phi = E sum_{s < D} [c(min(M + s, M')) - c(M)] (computed exactly below from the pmf of D,
  which is log-concave, so its tail past the last term is bounded by a geometric series). Charge
  X_phi when an agent of type phi enters age M (expected count: those at M - 1 not attempted,
  plus p_phi times those attempted), restrict the lumped actions to "every agent at M is
  attempted" (or, when more than C are at M, C of them: then the split over types is whatever
  oldest-first gives, so the upper RVI takes the maximum there). For every h, telescoping as
  above gives cost(pi+) <= max d+, the largest increment of this min/max operator. So
  g_{M'} <= max d+.

So g_{M'} is in [min d, max d + truncation_bound] with truncation_bound = max(0, max d+ - max d).
All arithmetic is elementwise numpy (gathers, products and sums in a fixed order, minima), so the
results have the same bits on every CPU.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from matbp_envs.model import Network, check_int, check_real
from matbp_envs.theory.aoi import cost, default_max_age

__all__ = ["OptimalSolution", "optimal_solution", "count_states", "excess_per_visit", "fitting_cap", "MAX_STATES"]

MAX_STATES = 400_000  # the default limit: memory ~ states x actions x 2^C successors


@dataclass(frozen=True, eq=False)
class OptimalSolution:
    """The optimal average cost of (P1) and an optimal policy, on the chain capped at ``max_age``.

    Attributes:
        average_cost: g_M, cost per agent and slot (the midpoint of ``bounds``).
        bounds: (lower, upper) RVI bracket of g_M.
        truncation_bound: the optimum with any cap M' in [max_age, env_max_age] is in
            [bounds[0], bounds[1] + truncation_bound].
        upper_bound: bounds[1] + truncation_bound.
        max_age: the cap M.
        env_max_age: the largest cap M' the truncation bound covers.
        n_states: states of the reduced chain.
        iterations: RVI iterations.
        actions: (n_actions, n_types) int: attempts per type (the oldest of each type).
        keys: (n_states,) sorted int64 codes of the states (see :meth:`encode`).
        policy: (n_states,) the policy pi+ whose average cost on the chain with any cap M' in
            [max_age, env_max_age] is at most ``upper_bound``: an index into ``actions``
            (attempt the ``actions[policy]`` oldest of each type, which includes every agent at
            the cap), or -1 where more than C agents are at the cap (attempt the C with the
            largest true ages). What :class:`~matbp_envs.policies.schedulers.OptimalScheduler` runs.
        truncated_policy: (n_states,) index into ``actions`` of an optimal action of the chain
            capped at ``max_age`` itself (average cost g_M in ``bounds``).
        relative_value: (n_states,) h, with h(all ages 0) = 0.
        counts: agents per type.
        capacity: C.
    """

    average_cost: float
    bounds: tuple[float, float]
    truncation_bound: float
    upper_bound: float
    max_age: int
    env_max_age: int
    n_states: int
    iterations: int
    actions: np.ndarray
    keys: np.ndarray
    policy: np.ndarray
    truncated_policy: np.ndarray
    relative_value: np.ndarray
    counts: tuple[int, ...]
    capacity: int

    def encode(self, ages: np.ndarray) -> np.ndarray:
        """Codes of canonical states: ages (R, N) in [0, max_age], each type's block in decreasing
        order, read as digits in base max_age + 1."""
        return _encode(ages, self.max_age)

    def lookup(self, ages: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(state index, found) for canonical ages (R, N)."""
        key = self.encode(ages)
        idx = np.minimum(np.searchsorted(self.keys, key), self.keys.size - 1)
        return idx, self.keys[idx] == key


def _encode(ages: np.ndarray, max_age: int) -> np.ndarray:
    key = np.zeros(ages.shape[0], dtype=np.int64)
    for i in range(ages.shape[1]):
        key = key * (max_age + 1) + ages[:, i]
    return key


def _canonical(ages: np.ndarray, bounds: list[tuple[int, int]]) -> np.ndarray:
    out = np.empty_like(ages)
    for lo, hi in bounds:
        out[:, lo:hi] = np.sort(ages[:, lo:hi], axis=1)[:, ::-1]
    return out


def count_states(counts, capacity: int, max_age: int, limit: int | None = None) -> int:
    """How many states the reduced chain can have: every age below ``max_age`` holds at most C
    agents, except the largest occupied one (exact count of that set; the reachable set is
    contained in it). With ``limit``, stops as soon as the count is known to exceed it and returns
    a number above ``limit`` (a lower bound of the count)."""
    counts = tuple(counts)
    # ways[r]: fillings of ages 0..j-1 (each at most C agents) leaving r agents per type. Each
    # filling has its own completion (the rest at age j), so block + the fillings seen so far is
    # a lower bound of the count at every step.
    ways = {counts: 1}
    placements = [x for x in itertools.product(*(range(n + 1) for n in counts)) if sum(x) <= capacity]
    block = 0
    for _ in range(max_age):
        block += sum(w for r, w in ways.items() if sum(r) > capacity)  # all the rest at this age
        nxt: dict = {}
        seen = 0
        for r, w in ways.items():
            for x in placements:
                if all(a <= b for a, b in zip(x, r)):
                    key = tuple(b - a for a, b in zip(x, r))
                    nxt[key] = nxt.get(key, 0) + w
                    seen += w
            if limit is not None and block + seen > limit:
                return block + seen
        ways = nxt
    return block + sum(ways.values())


def excess_per_visit(agent_type, p: float, p_max: float, n_ahead: int, max_age: int, env_max_age: int) -> float:
    """X = E sum_{s < D} [c(min(M + s, M')) - c(M)], D = G_0 + G_1 + ... + G_K (an upper bound of
    the cost above c(M) of one visit of an agent to the cap under pi+).

    G_0 ~ Geometric(1 - p), G_1..G_K ~ Geometric(1 - p_max) on {1, 2, ...}, K = ``n_ahead``,
    M = ``max_age``, M' = ``env_max_age``. With S = M' - M and Delta(s) = c(M + s) - c(M),
    X = sum_{s<S} P(D > s) Delta(s) + Delta(S) E(D - S)^+. The pmf of D is computed to a length L
    past its mode; it is log-concave (a sum of independent geometrics), so pmf(d+1)/pmf(d) <= r :=
    pmf(L)/pmf(L-1) for d >= L and the terms past L are bounded by geometric series (the result
    is an upper bound, tight to about 1e-13 relative).
    """
    check_real("p", p, 0.0, 1.0, open_hi=True)
    check_real("p_max", p_max, p, 1.0, open_hi=True)
    n_ahead = check_int("n_ahead", n_ahead, 0)
    max_age = check_int("max_age", max_age, 0)
    env_max_age = check_int("env_max_age", env_max_age, max_age)
    big_s = env_max_age - max_age
    c = cost(agent_type, np.arange(max_age, env_max_age + 1))
    delta = c - c[0]
    length = big_s + 64
    while True:
        pmf = _sojourn_pmf([p] + [p_max] * n_ahead, length)
        last, prev = float(pmf[length]), float(pmf[length - 1])
        ratio = last / prev if prev > 0.0 else 0.0
        if last == 0.0:
            tail_mass = tail_over = 0.0
        elif ratio < 1.0:  # past the mode
            tail_mass = last * ratio / (1.0 - ratio)  # bounds P(D > L)
            tail_over = last * ((length - big_s) * ratio / (1.0 - ratio) + ratio / ((1.0 - ratio) * (1.0 - ratio)))
        else:
            tail_mass = tail_over = np.inf
        surv = np.cumsum(pmf[::-1])[::-1]  # surv[d] = P(D >= d) up to L, without the tail
        body = spread = 0.0
        for s in range(1, big_s):
            body += (float(surv[s + 1]) + tail_mass) * float(delta[s])
            spread += float(delta[s])
        over = 0.0
        for w, m in zip(range(1, length - big_s + 1), pmf[big_s + 1 :]):
            over += w * float(m)
        total = body + float(delta[big_s]) * (over + tail_over)
        tail = tail_mass * spread + float(delta[big_s]) * tail_over if last else 0.0
        if last < 1e-250 or tail <= 1e-13 * total or length >= 1 << 20:
            return float(total)
        length *= 2


def _sojourn_pmf(ps, length: int) -> np.ndarray:
    """pmf on 0..length of the sum of independent Geometric(1 - p) on {1, 2, ...}, p in ``ps``:
    f_j(d) = p_j f_j(d - 1) + (1 - p_j) f_{j-1}(d - 1), one plain recursion per term."""
    pmf = np.zeros(length + 1)
    pmf[0] = 1.0
    for pp in ps:
        q = 1.0 - pp
        prev = pmf.tolist()
        new = [0.0] * (length + 1)
        for d in range(1, length + 1):
            new[d] = pp * new[d - 1] + q * prev[d - 1]
        pmf = np.array(new)
    return pmf


def _actions(counts, capacity: int) -> np.ndarray:
    ks = [k for k in itertools.product(*(range(n + 1) for n in counts)) if sum(k) == capacity]
    return np.array(ks, dtype=np.int64).reshape(-1, len(counts))


def _check_network(network: Network) -> None:
    if not isinstance(network, Network):
        raise TypeError(f"network must be a Network (see make_network), got {network!r}")


def optimal_solution(
    network: Network,
    max_age: int | None = None,
    tol: float = 1e-9,
    max_states: int = MAX_STATES,
    max_iter: int = 200_000,
    env_max_age: int | None = None,
) -> OptimalSolution:
    """The optimal average cost per agent and slot under the hard capacity, by RVI.

    Args:
        network: the network (small: see ``max_states``).
        max_age: the AoI cap M of the solved chain (default :func:`fitting_cap`: :func:`default_cap`,
            or below it the largest cap whose chain has at most ``max_states`` states).
        tol: RVI stops when the span of the increment (lower and upper chains) is below ``tol``
            times max(1, the cost).
        max_states: refuse chains with more states (a ValueError says how many).
        max_iter: refuse to iterate longer (a ValueError with the bracket reached).
        env_max_age: the largest cap the truncation bound covers (default: the envs' cap).
    """
    _check_network(network)
    env_max_age = default_max_age(network.types) if env_max_age is None else check_int("env_max_age", env_max_age, 2)
    max_states = check_int("max_states", max_states, 1)
    max_age = fitting_cap(network, max_states) if max_age is None else check_int("max_age", max_age, 2)
    if max_age > env_max_age:
        raise ValueError(f"max_age = {max_age} exceeds env_max_age = {env_max_age}")
    tol = check_real("tol", tol, 0.0, open_lo=True)
    max_iter = check_int("max_iter", max_iter, 1)
    return _solve(network, max_age, tol, max_states, max_iter, env_max_age)


def fitting_cap(network: Network, max_states: int = MAX_STATES) -> int:
    """:func:`default_cap`, or the largest cap down to half of it whose reduced chain has at most
    ``max_states`` states (a lower cap would mostly measure the truncation); :func:`default_cap`
    if none has (the solver then refuses it, saying how many states it has)."""
    top = default_cap(network)
    for cap in range(top, max(2, top // 2) - 1, -1):
        if count_states(network.counts, network.capacity, cap, limit=max_states) <= max_states:
            return cap
    return top


def default_cap(network: Network) -> int:
    """The default cap M: 4 N / C + 8 slots (C agents served per slot, an age rarely passes a few
    rounds of N / C), at most the envs' cap."""
    return int(min(4 * network.n_agents // network.capacity + 8, default_max_age(network.types)))


@lru_cache(maxsize=8)
def _solve(network: Network, max_age: int, tol: float, max_states: int, max_iter: int, env_max_age: int):
    counts, cap, n = network.counts, network.capacity, network.n_agents
    bound = count_states(counts, cap, max_age, limit=max_states)
    if bound > max_states:
        raise ValueError(
            f"{network.describe()} with max_age = {max_age} has at least {bound} reduced states, more than "
            f"max_states = {max_states} (lower max_age, or raise max_states if memory allows)"
        )
    if (max_age + 1) ** n >= 1 << 62:
        raise ValueError(f"(max_age + 1)^N = {max_age + 1}^{n} does not fit the int64 state codes")
    ps = np.array(network.erasure_probs, dtype=float)
    tix = network.type_index
    starts = np.concatenate(([0], np.cumsum(counts)))
    blocks = [(int(starts[i]), int(starts[i + 1])) for i in range(len(counts))]
    actions = _actions(counts, cap)
    # per action: the attempted positions (the first k_phi of each block: the oldest) and the
    # delivery patterns with their probabilities (the same for every state)
    moves = []
    for k in actions:
        pos = [blocks[t][0] + j for t in range(len(counts)) for j in range(k[t])]
        pats = []
        for bits in itertools.product((0, 1), repeat=len(pos)):
            prob = 1.0
            for b, i in zip(bits, pos):
                prob = prob * ((1.0 - ps[tix[i]]) if b else ps[tix[i]])
            if prob > 0.0:
                pats.append((np.array([i for b, i in zip(bits, pos) if b], dtype=np.int64), prob))
        moves.append((np.array(pos, dtype=np.int64), pats))

    def successors(ages, pats):
        grown = np.minimum(ages + 1, max_age)
        for delivered, prob in pats:
            nxt = grown.copy()
            nxt[:, delivered] = 0
            yield _canonical(nxt, blocks), prob

    # breadth-first search from the start state
    start = np.zeros((1, n), dtype=np.int64)
    seen = _encode(start, max_age)
    found = [start]
    frontier = start
    while frontier.shape[0]:
        new = [s for _, pats in moves for s, _ in successors(frontier, pats)]
        new = np.concatenate(new)
        keys, first = np.unique(_encode(new, max_age), return_index=True)
        fresh = ~np.isin(keys, seen)
        frontier = new[first[fresh]]
        seen = np.union1d(seen, keys[fresh])
        found.append(frontier)
    states = np.concatenate(found)
    order = np.argsort(_encode(states, max_age))
    states = states[order]
    keys = _encode(states, max_age)
    n_s, n_a = states.shape[0], actions.shape[0]

    # the successors as gathers: per action and delivery pattern, the successor of every state
    # (int32 indices) and the pattern's probability (the same for every state)
    succ = []
    for _, pats in moves:
        succ.append(
            [
                (np.searchsorted(keys, _encode(nxt, max_age)).astype(np.int32), 0.5 * prob)  # 0.5: the lazy chain
                for nxt, prob in successors(states, pats)
            ]
        )

    def expect(h):
        # (rows, n_a, n_s): sum over the patterns of prob * h(successor), in a fixed order (the
        # same bits everywhere)
        q = np.empty((h.shape[0], n_a, n_s))
        for a, pats in enumerate(succ):
            idx, prob = pats[0]
            acc = prob * np.take(h, idx, axis=1)
            for idx, prob in pats[1:]:
                acc += prob * np.take(h, idx, axis=1)
            q[:, a] = acc
        return q

    table = np.stack([cost(t, np.arange(max_age + 1)) for t in network.types])
    stage = np.zeros(n_s)
    for i in range(n):  # in agent order: the same bits everywhere
        stage = stage + table[tix[i], states[:, i]]
    stage = stage / n

    # the upper chain: agents at M first; excess charged on entering M
    at_cap = np.stack([(states[:, lo:hi] == max_age).sum(axis=1) for lo, hi in blocks], axis=1)
    overflow = at_cap.sum(axis=1) > cap
    must = np.all(actions[:, None, :] >= at_cap[None, :, :], axis=2)  # (n_a, n_s)
    within = np.all(actions[:, None, :] <= at_cap[None, :, :], axis=2)
    p_max = float(ps[np.array(counts) > 0].max())
    excess = np.array(
        [
            excess_per_visit(t, float(p), p_max, n - cap, max_age, env_max_age) if c else 0.0
            for t, c, p in zip(network.types, counts, ps)
        ]
    )
    entering = np.zeros((n_a, n_s))
    for a, (pos, _) in enumerate(moves):
        tried = np.zeros(n, dtype=bool)
        tried[pos] = True
        for i in range(n):
            near = states[:, i] == max_age - 1
            weight = excess[tix[i]] * (ps[tix[i]] if tried[i] else 1.0) / n
            entering[a] = entering[a] + near * weight
    up_min = np.where(must, 0.0, np.inf) + entering  # the upper chain's two operators
    up_max = np.where(within, 0.0, -np.inf) + entering

    h = np.zeros((2, n_s))  # row 0: the chain capped at M; row 1: the upper chain
    it = 0
    while True:
        it += 1
        q = expect(h)
        t_h = np.empty_like(h)
        t_h[0] = stage + np.minimum.reduce(q[0], axis=0) + 0.5 * h[0]
        v_up = np.where(overflow, np.maximum.reduce(q[1] + up_max, axis=0), np.minimum.reduce(q[1] + up_min, axis=0))
        t_h[1] = stage + v_up + 0.5 * h[1]
        d = t_h - h
        lo, hi = d.min(axis=1), d.max(axis=1)
        h = t_h - t_h[:, :1]
        scale = max(1.0, abs(float(hi[0])))
        if hi[0] - lo[0] < tol * scale and hi[1] - lo[1] < tol * scale:
            break
        if it >= max_iter:
            raise ValueError(
                f"RVI did not reach tol = {tol} in {max_iter} iterations: the optimum is in "
                f"[{lo[0]:.10g}, {hi[0]:.10g}] (raise max_iter or tol)"
            )
    # the greedy policies of the last h: their costs are within the last bracket (the largest
    # increment does not grow along the iteration)
    q = expect(h)
    truncated_policy = q[0].argmin(axis=0)
    # pi+: the upper chain's minimiser; where more than C agents are at the cap, -1 (the C oldest)
    policy = np.where(overflow, -1, (q[1] + up_min).argmin(axis=0))
    lower, upper = float(lo[0]), float(hi[0])
    trunc = max(0.0, float(hi[1]) - upper)
    for arr in (actions, keys, policy, truncated_policy, h):
        arr.setflags(write=False)
    return OptimalSolution(
        average_cost=0.5 * (lower + upper),
        bounds=(lower, upper),
        truncation_bound=trunc,
        upper_bound=upper + trunc,
        max_age=int(max_age),
        env_max_age=int(env_max_age),
        n_states=int(n_s),
        iterations=it,
        actions=actions,
        keys=keys,
        policy=policy,
        truncated_policy=truncated_policy,
        relative_value=h[0],
        counts=tuple(counts),
        capacity=int(cap),
    )
