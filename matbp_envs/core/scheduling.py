"""The batched scheduling step: R independent runs of N agents as (R, N) arrays.

One slot (docs/theory.md §1.3): the slot costs c(tau_k); the BS turns priority scores into at most
C attempts; each attempt is erased with the probability p of the agent's type; tau_{k+1} = 0
after a delivery, else min(tau_k + 1, max_age). Every face (Gymnasium env, PettingZoo env,
harness) steps through here.

Randomness: run r draws only from its own generator, a fixed amount per slot (one raw 64-bit value
per agent: its low 32 bits decide the erasure, its top bits the tie-break), so its trajectory
depends neither on which other runs share its batch nor on the block size of a :class:`~matbp_envs.core.streams.RawStream`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from matbp_envs.core.backend import resolve_backend
from matbp_envs.core.streams import RawStream, as_raw_stream, channel_rng, scheduler_rng
from matbp_envs.model import Network, check_int, check_real_array, renamed_attribute, renamed_keyword
from matbp_envs.theory.aoi import COST_CEILING, cost, default_max_age

__all__ = [
    "SchedulingModel",
    "SchedulingRuns",
    "SlotOutcome",
    "ScoreRule",
    "rule_scores",
    "SchedulingTotals",
    "select_attempts",
    "check_scores",
    "aoi_cap",
]

COST_LIMIT = 1e300  # an explicit max_age may go up to here (the default stops at COST_CEILING)

_SCORE_BITS = 30  # bit patterns of float32 scores in (0, 1] are < 2**30


def select_attempts(
    scores: np.ndarray,
    age: np.ndarray,
    capacity: int | None,
    rngs,
    age_bits: int = 11,
    tie_raw: np.ndarray | None = None,
) -> np.ndarray:
    """Agents with score > 0 request; if more than ``capacity`` do, send the C highest scores.

    Ties go to the larger AoI, then at random: by the top bits of one raw 64-bit draw per agent
    (``tie_raw``, drawn from ``rngs`` when not given) and, in the rare rows where those collide at
    the boundary, by bits 32-40 of it (bits 0-31 are the erasure's), then by index: exact up
    to events of probability ~ k / 2**32 for k tied agents. ``scores`` is float32 in [-1, 1]; ``age`` an integer array
    below 2**age_bits; ``capacity`` None (no limit) or at least 1. Returns the boolean (R, N)
    mask of attempts.
    """
    request = scores > 0
    if capacity is None:
        return request
    if capacity < 1:
        raise ValueError(f"capacity must be None or at least 1, got {capacity}")
    if tie_raw is None:
        tie_raw = as_raw_stream(rngs, scores.shape[1]).next()
    n_request = np.count_nonzero(request, axis=1)
    over = np.flatnonzero(n_request > capacity)
    if over.size == 0:
        return request
    n = scores.shape[1]
    rand_bits = 64 - _SCORE_BITS - age_bits
    whole = over.size == scores.shape[0]  # skip the row selections when every run overflows
    s, a, t, q = (scores, age, tie_raw, request) if whole else (scores[over], age[over], tie_raw[over], request[over])
    # One uint64 key orders (score, age, random bits) lexicographically.
    key = np.ascontiguousarray(s).view(np.uint32).astype(np.uint64) << np.uint64(64 - _SCORE_BITS)
    key |= a.astype(np.uint64) << np.uint64(rand_bits)
    # Non-requesters keep only their random bits: below every requester (whose score bits are
    # set), and distinct, which keeps the partition fast.
    key *= q
    key |= t >> np.uint64(64 - rand_bits)
    kth = np.partition(key, n - capacity, axis=1)[:, n - capacity, None]
    rows = key >= kth
    for j in np.flatnonzero(np.count_nonzero(rows, axis=1) != capacity):
        # the random bits collided at the boundary: order the tied agents by further bits
        tied = np.flatnonzero(key[j] == kth[j])
        rows[j] = key[j] > kth[j]
        need = capacity - int(rows[j].sum())
        width = max(0, 32 - rand_bits)
        low = (t[j, tied] >> np.uint64(32)) & np.uint64((1 << width) - 1)
        rows[j, tied[np.argsort(-low.astype(np.float64), kind="stable")[:need]]] = True
    if whole:
        return rows
    send = request.copy()
    send[over] = rows
    return send


def _kernels():
    """The compiled kernels, imported (and numba with them) only when the numba core runs."""
    from matbp_envs.core import kernels

    return kernels


@dataclass(frozen=True)
class SlotOutcome:
    """What one slot did, per run (arrays of shape (R,)) and per agent (masks of shape (R, N))."""

    cost: np.ndarray | None  # mean c(tau_k) over agents (None if not asked for)
    requests: np.ndarray  # agents with score > 0
    attempts: np.ndarray  # packets sent
    deliveries: np.ndarray  # packets not erased
    saturated: np.ndarray  # agents whose AoI sits at max_age after the slot
    sent: np.ndarray
    delivered: np.ndarray


@dataclass(frozen=True)
class ScoreRule:
    """A reference scheduler's scores as data, so that a compiled rollout computes them itself.

    ``kind``: ``"table"`` (score ``table[type, tau]``, per agent at ``offset + tau`` of the
    flattened table), ``"threshold"`` (1 if tau > kappa, or tau = kappa and the agent's raw draw
    ``>> 11`` is below ``eta_int``, when ``randomised``; tau >= kappa otherwise; else ``idle``),
    ``"random"`` (``((raw >> 40) + 1) * 2**-24``) or ``"round-robin"`` (1 for the next
    ``capacity`` agents of a cyclic order starting at 0, else -1). Randomised kinds read one raw
    draw per agent and slot from the scheduler's generator. :func:`rule_scores` evaluates it in
    numpy, the kernels in the compiled rollouts: the same bits.
    """

    kind: str
    table: np.ndarray | None = None  # float32 (n_types, width)
    offset: np.ndarray | None = None  # (N,) type * width
    kappa: np.ndarray | None = None  # (N,) int
    eta_int: np.ndarray | None = None  # (N,) uint64
    randomised: bool = False
    idle: float = -1.0
    capacity: int = 0


def rule_scores(
    rule: ScoreRule, age: np.ndarray, rngs=None, pointer: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """The scores of ``rule`` for ages of shape (R, N): float32 (R, N), and the pointer of the
    next slot.

    ``rngs``: one generator per run, or a RawStream of width N over them; the randomised kinds (a
    randomised threshold, random) take one raw draw per agent from it, the others draw nothing
    (``rngs`` may then be None). ``pointer``: for ``"round-robin"``, each run's start in the cyclic
    order, shape (R,) (None: 0, a fresh start), returned advanced by ``capacity`` mod N; the other
    kinds return it as given.
    """
    age = np.asarray(age)
    n = age.shape[1]
    if rule.kind == "table":
        return np.asarray(rule.table, dtype=np.float32).reshape(-1)[rule.offset + age], pointer
    if rule.kind == "threshold":
        if rule.randomised:
            raw = as_raw_stream(rngs, n).next()
            request = (age > rule.kappa) | ((age == rule.kappa) & ((raw >> np.uint64(11)) < rule.eta_int))
        else:
            request = age >= rule.kappa
        return np.where(request, np.float32(1.0), np.float32(rule.idle)), pointer
    if rule.kind == "random":
        raw = as_raw_stream(rngs, n).next()
        # 24 random bits -> (0, 1] exactly representable in float32
        return ((raw >> np.uint64(40)) + np.uint64(1)).astype(np.float32) * np.float32(2.0**-24), pointer
    if rule.kind == "round-robin":
        start = np.zeros(age.shape[0], dtype=np.int64) if pointer is None else np.asarray(pointer, dtype=np.int64)
        if start.shape != age.shape[:1]:
            raise ValueError(f"pointer must have shape ({age.shape[0]},), one per run, got {start.shape}")
        turn = (np.arange(n) - start[:, None]) % n < rule.capacity
        return np.where(turn, np.float32(1.0), np.float32(-1.0)), (start + rule.capacity) % n
    raise ValueError(f"rule.kind must be 'table', 'threshold', 'random' or 'round-robin', got {rule.kind!r}")


@dataclass(frozen=True)
class SchedulingTotals:
    """Per-run sums of :meth:`SchedulingModel.rollout_rule` (arrays of shape (R,))."""

    cost: np.ndarray  # summed mean slot costs after the burn-in
    attempts: np.ndarray  # summed attempts after the burn-in
    max_attempts: np.ndarray  # the most attempts in any slot
    saturated: np.ndarray  # agent-slots at the AoI cap, every slot


@dataclass(frozen=True)
class SchedulingRuns:
    """Per-run results of one scheduler (:meth:`SchedulingModel.rollout`): averages over the
    slots after the burn-in."""

    policy: str
    seeds: np.ndarray
    mean_cost: np.ndarray  # cost per agent and slot
    attempts_per_slot: np.ndarray
    max_attempts: int  # largest number of attempts in any slot of any run
    saturated: int  # agent-slots spent at the AoI cap
    enforces_capacity: bool
    run_max_attempts: np.ndarray | None = None  # per run: max_attempts, saturated
    run_saturated: np.ndarray | None = None


class SchedulingModel:
    """Precomputed arrays of one network for the batched step.

    Args:
        network: the :class:`~matbp_envs.model.Network`.
        max_age: AoI cap (default: the largest tau <= 1000 with c(tau) <= 1e100 for every type).
        enforce_capacity: False runs the relaxed problem (any number of attempts per slot).
        core: ``"numba"`` (the compiled slot), ``"numpy"`` (the readable reference: the same
            bits) or None: numba if installed (:func:`~matbp_envs.core.backend.default_backend`);
            ``backend=`` is its old name.
    """

    @renamed_keyword("backend", "core")
    def __init__(
        self, network: Network, max_age: int | None = None, enforce_capacity: bool = True, core: str | None = None
    ):
        self.core = resolve_backend(core)
        max_age = aoi_cap(network, max_age)
        table = np.stack([cost(t, np.arange(max_age + 1)) for t in network.types])
        self.network = network
        self.max_age = int(max_age)
        self.enforce_capacity = bool(enforce_capacity)
        self.capacity = network.capacity if enforce_capacity else None
        self.n_agents = network.n_agents
        self.type_index = network.type_index
        self.cost_table = table
        self._flat_cost = table.reshape(-1)
        self._offset = self.type_index * (self.max_age + 1)
        self.age_bits = max(1, self.max_age.bit_length())
        self._scratch: dict = {}  # the compiled slot's work arrays, by batch shape
        # erased iff the low 32 bits of the agent's draw fall below its p * 2**32 (p to 2**-32);
        # one threshold per agent, from its type's link
        self.erasure_cuts = np.ascontiguousarray(np.round(network.agent_erasure_probs * 2.0**32), dtype=np.uint64)

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_scratch"] = {}
        return state

    # old names, kept until the next minor version
    erasure_thresholds = renamed_attribute("erasure_thresholds", "erasure_cuts")
    backend = renamed_attribute("backend", "core")

    def initial_age(self, n_runs: int = 1) -> np.ndarray:
        return np.zeros((n_runs, self.n_agents), dtype=np.int64)

    def slot_cost(self, age: np.ndarray) -> np.ndarray:
        """c(tau) of every agent, shape of ``age``."""
        return self._flat_cost[self._offset + age]

    def channel_stream(self, rngs: Sequence[np.random.Generator], block: int = 32) -> RawStream:
        """The draws :meth:`step` consumes: one raw 64-bit value per agent and slot."""
        return RawStream(rngs, self.n_agents, block)

    def step(self, age: np.ndarray, scores: np.ndarray, rngs, with_cost: bool = True) -> tuple[np.ndarray, SlotOutcome]:
        """Advance every run one slot; returns the next ages and the outcome.

        ``rngs``: the runs' channel generators, or the :meth:`channel_stream` over them (faster;
        the same draws). ``with_cost=False`` skips the AoI cost (``outcome.cost`` is None), for
        callers that pay their own cost, like the consensus game.
        """
        n = self.n_agents
        raw = as_raw_stream(rngs, n).next()
        if self.core == "numba":
            return self._compiled_step(age, scores, raw, with_cost)
        costs = self.slot_cost(age).mean(axis=1) if with_cost else None
        sent = select_attempts(scores, age, self.capacity, None, self.age_bits, raw)
        erased = (raw & np.uint64(0xFFFFFFFF)) < self.erasure_cuts
        delivered = sent & ~erased
        next_age = np.minimum(age + 1, self.max_age)
        next_age *= ~delivered
        outcome = SlotOutcome(
            cost=costs,
            requests=(scores > 0).sum(axis=1),
            attempts=sent.sum(axis=1),
            deliveries=delivered.sum(axis=1),
            saturated=(next_age == self.max_age).sum(axis=1),
            sent=sent,
            delivered=delivered,
        )
        return next_age, outcome

    def rollout(
        self,
        scheduler,
        horizon: int,
        seeds: Sequence[int],
        *,
        burn_in: int = 0,
        on_slot: Callable[[int, np.ndarray], None] | None = None,
    ) -> SchedulingRuns:
        """One run per seed of ``burn_in + horizon`` slots from age 0, for any scheduler object
        (``scores(age, rngs)``, ``reset(n_runs)``, ``name``, ``enforces_capacity``).

        Run r draws its channel from ``channel_rng(seeds[r])`` and gives the scheduler
        ``scheduler_rng(seeds[r])``. On the numba core a scheduler that describes its scores as data
        (:meth:`score_rule`) runs every slot in one compiled call (:meth:`rollout_rule`); otherwise,
        or when ``on_slot(k, age)`` is to see the ages after every slot k, slot by slot. The same
        bits either way.
        """
        horizon, burn_in = check_int("horizon", horizon, 1), check_int("burn_in", burn_in, 0)
        seeds = np.asarray(seeds, dtype=np.int64).reshape(-1)
        if seeds.size == 0:
            raise ValueError("seeds must not be empty")
        if bool(scheduler.enforces_capacity) != self.enforce_capacity:
            raise ValueError(
                f"scheduler {scheduler.name or type(scheduler).__name__!r} has enforces_capacity="
                f"{scheduler.enforces_capacity}, this model enforce_capacity={self.enforce_capacity}: build the "
                "model with the scheduler's rule"
            )
        scheduler.reset(seeds.size)
        name = scheduler.name or type(scheduler).__name__
        rule = getattr(scheduler, "score_rule", lambda: None)() if self.core == "numba" and on_slot is None else None
        channel = [channel_rng(int(s)) for s in seeds]
        if rule is not None:
            totals = self.rollout_rule(rule, channel, [scheduler_rng(int(s)) for s in seeds], horizon, burn_in)
            return SchedulingRuns(
                name,
                seeds,
                totals.cost / horizon,
                totals.attempts / horizon,
                int(totals.max_attempts.max()),
                int(totals.saturated.sum()),
                self.enforce_capacity,
                totals.max_attempts,
                totals.saturated,
            )
        stream = self.channel_stream(channel)
        sched = RawStream([scheduler_rng(int(s)) for s in seeds], self.n_agents)
        age = self.initial_age(seeds.size)
        total_cost = np.zeros(seeds.size)
        total_attempts = np.zeros(seeds.size)
        max_attempts = np.zeros(seeds.size, dtype=np.int64)
        saturated = np.zeros(seeds.size, dtype=np.int64)
        for k in range(burn_in + horizon):
            age, out = self.step(age, scheduler.scores(age, sched), stream)
            if k >= burn_in:
                total_cost += out.cost
                total_attempts += out.attempts
            np.maximum(max_attempts, out.attempts, out=max_attempts)
            saturated += out.saturated
            if on_slot is not None:
                on_slot(k, age)
        return SchedulingRuns(
            name,
            seeds,
            total_cost / horizon,
            total_attempts / horizon,
            int(max_attempts.max()),
            int(saturated.sum()),
            self.enforce_capacity,
            max_attempts,
            saturated,
        )

    def rollout_rule(self, rule: ScoreRule, channel_rngs, scheduler_rngs, horizon: int, burn_in: int = 0):
        """Every slot of R runs from age 0 in one compiled call (the numba core only).

        ``rule``: the scores (a reference scheduler's :meth:`score_rule`); the generators are
        the runs' fresh channel and scheduler streams. Gives the bits of stepping :meth:`step`
        slot by slot with that scheduler; returns a :class:`SchedulingTotals`.
        """
        if self.core != "numba":
            raise ValueError(f"rollout_rule runs on the numba core, this model's core is {self.core!r}")
        if len(channel_rngs) != len(scheduler_rngs) or not distinct_generators(channel_rngs, scheduler_rngs):
            raise ValueError(
                "channel_rngs and scheduler_rngs must hold one generator per run each, none shared "
                "(runs run apart, each drawing from its own)"
            )
        age = self.initial_age(len(channel_rngs))
        cost, attempts, max_attempts, saturated = _kernels().scheduling_rollout(
            rule,
            channel_rngs,
            scheduler_rngs,
            age,
            self.capacity,
            self.age_bits,
            self.erasure_cuts,
            self.max_age,
            self._flat_cost,
            self._offset,
            burn_in,
            horizon,
        )
        return SchedulingTotals(cost, attempts, max_attempts, saturated)

    def _compiled_step(self, age, scores, raw, with_cost):
        next_age, sent, delivered, costs, counts = _kernels().scheduling_slot(
            age,
            scores,
            raw,
            self.capacity,
            self.age_bits,
            self.erasure_cuts,
            self.max_age,
            self._flat_cost,
            self._offset,
            bool(with_cost),
            self._scratch,
        )
        outcome = SlotOutcome(
            cost=costs,
            requests=counts[:, 0],
            attempts=counts[:, 1],
            deliveries=counts[:, 2],
            saturated=counts[:, 3],
            sent=sent,
            delivered=delivered,
        )
        return next_age, outcome


def distinct_generators(*groups) -> bool:
    """No generator object appears twice across ``groups`` (a compiled rollout runs each run
    apart, which equals the slot-by-slot order only when runs share no generator)."""
    gens = [g for group in groups for g in group]
    return len({id(g) for g in gens}) == len(gens)


def check_scores(scores, shape: tuple, name: str = "scores") -> np.ndarray:
    """Priority scores as float32 clipped to [-1, 1] (any finite real, e.g. 1e300, clips).

    TypeError for values that are not real numbers (bool, complex, strings, objects); ValueError
    for a wrong shape or NaN/inf.
    """
    return check_real_array(name, scores, shape, -1.0, 1.0).astype(np.float32, copy=False)


def _first_overflow(agent_type, limit: float, taus: np.ndarray) -> int | None:
    """The first tau in ``taus`` with c(tau) above ``limit`` (or not a number), or None."""
    bad = np.flatnonzero(~(cost(agent_type, taus) <= limit))
    return None if bad.size == 0 else int(taus[bad[0]])


def _overflowing_type(network: Network, limit: float, taus: np.ndarray) -> str:
    """Which type's slot cost overflows first, and from which tau."""
    first = [(_first_overflow(t, limit, taus), i) for i, t in enumerate(network.types)]
    tau, i = min((f, i) for f, i in first if f is not None)
    absent = " (it has no agents: leave it out of agent_types)" if network.counts[i] == 0 else ""
    return f"the slot cost c(tau) of type {i} ({network.types[i].label}){absent} exceeds {limit:g} from tau = {tau}"


def aoi_cap(network: Network, max_age=None) -> int:
    """The AoI cap of the envs, schedulers and harness for ``network``.

    None: the largest tau <= 1000 with c(tau) <= 1e100 for every type (what
    :func:`~matbp_envs.theory.aoi.default_max_age` gives). An explicit cap must be an integer in
    [1, 65535] at which every c(tau) stays below 1e300. A type whose cost overflows is named.
    """
    if max_age is None:
        max_age = default_max_age(network.types)
        if max_age < 1:
            raise ValueError(
                f"{_overflowing_type(network, COST_CEILING, np.arange(2))}, so no AoI "
                "cap (max_age) keeps the costs finite"
            )
        return max_age
    max_age = check_int("max_age", max_age)
    if not (1 <= max_age < 1 << 16):
        raise ValueError(f"max_age must be in [1, 65535], got {max_age}")
    taus = np.arange(int(max_age) + 1)
    if any(_first_overflow(t, COST_LIMIT, taus) is not None for t in network.types):
        fallback = default_max_age(network.types)
        hint = f"; use at most {fallback}" if fallback >= 1 else ""
        raise ValueError(f"max_age = {max_age} is too large: {_overflowing_type(network, COST_LIMIT, taus)}{hint}")
    return int(max_age)
