"""Reference schedulers, batched over runs and agents.

A scheduler maps the ages an RL agent observes, shape (R, N), to priority scores in [-1, 1]
(float32): score > 0 requests a slot, and if more than C request, the C highest scores are sent,
ties to the larger AoI, then at random (:func:`matbp_envs.core.scheduling.select_attempts`). So
every scheduler here is exactly an action of ``matbp/Scheduling-v0``, and the env enforces C.

| name          | score                                                       |
|---------------|-------------------------------------------------------------|
| `matbp`       | 1 if the relaxed policy requests, else -1 (paper's MATB-P)  |
| `matbp-wc`    | 1 if requested, else 0.5: idle slots go to the oldest       |
| `relaxed`     | as `matbp`, run with the capacity *not* enforced            |
| `whittle`     | increasing in the Whittle index W(tau) of the agent's type  |
| `greedy-age`  | 1 for all: the C largest AoIs                               |
| `greedy-cost` | increasing in c(tau): the C largest slot costs              |
| `round-robin` | 1 for the next C agents in a fixed cyclic order             |
| `random`      | uniform: C agents uniformly at random                       |
| `optimal`     | the exact optimum of small networks (RVI, theory.optimal)   |
| `sb3:PATH`    | a trained stable-baselines3 policy (``PATH.zip`` + ``PATH.json``) |

``sb3:PATH`` loads through :data:`SB3_SCHEDULER_LOADER`
(:func:`matbp_envs.integrations.sb3_scheduler.load_sb3_scheduler`, imported when called).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from matbp_envs.core.scheduling import ScoreRule, aoi_cap, rule_scores
from matbp_envs.model import Network
from matbp_envs.model.numerics import log1p
from matbp_envs.policies.entry_points import load_entry_point, sb3_path
from matbp_envs.theory.aoi import cost
from matbp_envs.theory.optimal import OptimalSolution, optimal_solution
from matbp_envs.theory.relaxed import relaxed_solution
from matbp_envs.theory.whittle import whittle_index

__all__ = [
    "Scheduler",
    "RuleScheduler",
    "OptimalScheduler",
    "SCHEDULERS",
    "SB3_SCHEDULER_LOADER",
    "make_scheduler",
    "as_scheduler",
    "monotone_score",
]

SB3_SCHEDULER_LOADER = "matbp_envs.integrations.sb3_scheduler:load_sb3_scheduler"


def monotone_score(values: np.ndarray) -> np.ndarray:
    """An order-preserving map of reals into (0, 1) (float32) that keeps huge values apart."""
    s = np.sign(values) * log1p(np.abs(values))
    return (0.5 + 0.5 * s / (1.0 + np.abs(s))).astype(np.float32)


class Scheduler:
    """Base class: ``scores(age, rngs)`` for a batch; ``act(observation, rng)`` for one env.

    ``rngs`` is one generator per run (or a :class:`~matbp_envs.core.streams.RawStream` of width N
    over them); a scheduler that randomises draws one raw value per agent and slot.

    Args:
        network: the network the scheduler was built for (its types, C and p).
        max_age: the AoI cap of the env it drives (default as the envs choose it).
    """

    name = ""
    enforces_capacity = True
    # A reference scheduler reads a RawStream and returns float32 scores in [-1, 1]: the cores
    # use its scores as they are. A trained or user scheduler leaves this False and is checked.
    raw_stream_scores = False

    def __init__(self, network: Network, max_age: int | None = None):
        if not isinstance(network, Network):
            raise TypeError(f"network must be a Network (see make_network), got {network!r}")
        self.network = network
        self.max_age = aoi_cap(network, max_age)
        self.type_index = network.type_index
        self._offset = self.type_index * (self.max_age + 1)

    def reset(self, n_runs: int = 1) -> None:
        """Start of an episode; stateless schedulers ignore it."""

    def scores(self, age: np.ndarray, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        raise NotImplementedError

    def score_rule(self) -> ScoreRule | None:
        """The scores as data for the compiled rollouts (the same bits as :meth:`scores`), or
        None: this scheduler's scores are code (see :class:`RuleScheduler`)."""
        return None

    def act(self, observation: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """The action for one ``matbp/Scheduling-v0`` observation (AoI in column 0)."""
        age = np.asarray(observation)[:, 0].astype(np.int64)[None]
        rng = np.random.default_rng() if rng is None else rng
        return self.scores(age, [rng])[0]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.network.describe()})"


class RuleScheduler(Scheduler):
    """A scheduler whose scores are a :class:`~matbp_envs.core.scheduling.ScoreRule`, written
    once (``_score_rule``): :meth:`scores` evaluates it with
    :func:`~matbp_envs.core.scheduling.rule_scores`, the compiled rollouts in the kernels. A
    subclass that overrides ``scores`` has no rule (:meth:`score_rule` is None) and runs slot by
    slot. The round-robin pointer is the scheduler's state, one per run, restarted by
    :meth:`reset`.
    """

    raw_stream_scores = True
    _pointer = None

    def _score_rule(self) -> ScoreRule:
        raise NotImplementedError

    def score_rule(self) -> ScoreRule | None:
        """The rule that :meth:`scores` evaluates (None if a subclass computes its scores otherwise)."""
        return self._score_rule() if type(self).scores is RuleScheduler.scores else None

    def reset(self, n_runs: int = 1) -> None:
        self.__dict__.pop("_pointer", None)  # back to the class's None: a stateless rule pickles as built

    def scores(self, age, rngs):
        age = np.asarray(age)
        pointer = self._pointer
        if pointer is not None and pointer.shape[0] != age.shape[0]:
            pointer = None  # another batch of runs: a fresh start
        rule = self._score_rule()
        out, pointer = rule_scores(rule, age, rngs, pointer)
        if rule.kind == "round-robin":  # the only rule with a state: the others keep none
            self._pointer = pointer
        return out


class MATBP(RuleScheduler):
    """MATB-P: the relaxed policy's requests; above C, the C oldest (idle capacity stays idle)."""

    name = "matbp"
    idle_score = -1.0

    def __init__(self, network: Network, max_age: int | None = None):
        super().__init__(network, max_age)
        self.solution = relaxed_solution(network)
        self.kappa = self.solution.thresholds[self.type_index]
        self.eta = self.solution.boundary_prob[self.type_index]
        self._randomised = bool(np.any(self.eta < 1.0))
        # attempt at the boundary iff a 53-bit uniform integer falls below eta * 2**53
        self._eta_int = np.round(self.eta * 2.0**53).astype(np.uint64)

    def _score_rule(self):
        return ScoreRule(
            "threshold", kappa=self.kappa, eta_int=self._eta_int, randomised=self._randomised, idle=self.idle_score
        )


class WorkConservingMATBP(MATBP):
    """Extension (not in the paper): MATB-P that fills idle slots, largest AoI first."""

    name = "matbp-wc"
    idle_score = 0.5


class Relaxed(MATBP):
    """The relaxed policy itself; it may exceed C in a slot, so it runs with C not enforced."""

    name = "relaxed"
    enforces_capacity = False


class Whittle(RuleScheduler):
    """The C agents with the largest Whittle index W(tau_i) of their type (and its link's p)."""

    name = "whittle"

    def __init__(self, network: Network, max_age: int | None = None):
        super().__init__(network, max_age)
        network.check_relaxed_finite()
        self.index = np.stack(
            [
                whittle_index(t, p, self.max_age) if c else np.zeros(self.max_age + 1)  # a type without agents
                for t, c, p in zip(network.types, network.counts, network.erasure_probs)
            ]
        )
        self._table = monotone_score(self.index)

    def _score_rule(self):
        return ScoreRule("table", table=self._table, offset=self._offset)


class GreedyAge(RuleScheduler):
    """The C agents with the largest AoI."""

    name = "greedy-age"

    def _score_rule(self):
        return ScoreRule(
            "table", table=np.ones((1, self.max_age + 1), np.float32), offset=np.zeros(self.network.n_agents, np.int64)
        )


class GreedyCost(RuleScheduler):
    """The C agents with the largest slot cost c(tau) (myopic)."""

    name = "greedy-cost"

    def __init__(self, network: Network, max_age: int | None = None):
        super().__init__(network, max_age)
        self._table = monotone_score(np.stack([cost(t, np.arange(self.max_age + 1)) for t in network.types]))

    def _score_rule(self):
        return ScoreRule("table", table=self._table, offset=self._offset)


class RoundRobin(RuleScheduler):
    """C agents per slot in the fixed cyclic order 0, 1, ..., N-1, 0, ... (one pointer per run)."""

    name = "round-robin"

    def _score_rule(self):  # the cyclic order from its start (a reset)
        return ScoreRule("round-robin", capacity=self.network.capacity)


class Random(RuleScheduler):
    """C agents uniformly at random."""

    name = "random"

    def _score_rule(self):
        return ScoreRule("random")


class OptimalScheduler(Scheduler):
    """The optimal policy of (P1) for small networks, from
    :func:`~matbp_envs.theory.optimal.optimal_solution` (docs/theory.md, "The exact optimum").

    It runs the solution's policy pi+: the agents of each type are ranked by age (oldest first,
    ties by index), ages above the solved cap M are seen at M, the state is looked up in the
    policy table and the k_phi oldest of each type get score 1, the others -1 (exactly C
    requests); where more than C agents are at M, the C oldest. Its average cost is within the
    solution's ``bounds[0]`` and ``upper_bound`` for every env cap up to ``env_max_age``. A state
    outside the table (none is reachable from the envs' start, every age 0) gets the C largest
    slot costs.

    Args:
        network: the network (small: a network whose reduced chain has more than
            ``theory.optimal.MAX_STATES`` states is refused with a ValueError saying so).
        max_age: the AoI cap of the env it drives.
        solution: a solved :class:`~matbp_envs.theory.optimal.OptimalSolution` for ``network``
            (default: solved with the default cap and limits, once per network and process).
    """

    name = "optimal"
    raw_stream_scores = True

    def __init__(self, network: Network, max_age: int | None = None, solution: OptimalSolution | None = None):
        super().__init__(network, max_age)
        if solution is None:
            try:
                solution = optimal_solution(network)
            except ValueError as exc:
                raise ValueError(f"the optimal scheduler solves small networks only: {exc}") from None
        if not isinstance(solution, OptimalSolution):
            raise TypeError(f"solution must be an OptimalSolution, got {solution!r}")
        if solution.counts != tuple(network.counts) or solution.capacity != network.capacity:
            raise ValueError(
                f"solution is for counts {solution.counts} and C = {solution.capacity}, not for {network.describe()}"
            )
        self.solution = solution
        starts = np.concatenate(([0], np.cumsum(network.counts)))
        self._blocks = [(int(starts[i]), int(starts[i + 1])) for i in range(network.n_types)]
        slot_costs = monotone_score(np.stack([cost(t, np.arange(self.max_age + 1)) for t in network.types]))
        self._fallback = ScoreRule("table", table=slot_costs, offset=self._offset)

    def scores(self, age, rngs):
        age = np.asarray(age, dtype=np.int64)
        rows = age.shape[0]
        sol = self.solution
        orders, canon = [], np.empty_like(age)
        for lo, hi in self._blocks:
            order = np.argsort(-age[:, lo:hi], axis=1, kind="stable")  # oldest first, ties by index
            orders.append(order)
            canon[:, lo:hi] = np.minimum(np.take_along_axis(age[:, lo:hi], order, axis=1), sol.max_age)
        idx, found = sol.lookup(canon)
        action = sol.policy[idx]
        take = sol.actions[np.maximum(action, 0)]  # (R, n_types)
        out = np.empty(age.shape, dtype=np.float32)
        for t, ((lo, hi), order) in enumerate(zip(self._blocks, orders)):
            chosen = np.arange(hi - lo)[None, :] < take[:, t : t + 1]  # by rank
            block = np.empty((rows, hi - lo), dtype=np.float32)
            np.put_along_axis(block, order, np.where(chosen, np.float32(1.0), np.float32(-1.0)), axis=1)
            out[:, lo:hi] = block
        crowded = found & (action < 0)
        if crowded.any():  # more than C at the cap: the C largest true ages
            out[crowded] = self._top(-age[crowded])
        if not found.all():  # not reachable from the start: the C largest slot costs
            fallback, _ = rule_scores(self._fallback, np.minimum(age[~found], self.max_age))
            out[~found] = self._top(-fallback)
        return out

    def _top(self, key: np.ndarray) -> np.ndarray:
        # 1 for the C smallest keys (ties by index), -1 for the others
        order = np.argsort(key, axis=1, kind="stable")
        top = np.arange(key.shape[1])[None, :] < self.network.capacity
        out = np.empty(key.shape, dtype=np.float32)
        np.put_along_axis(out, order, np.where(top, np.float32(1.0), np.float32(-1.0)), axis=1)
        return out


SCHEDULERS: dict[str, Callable[..., Scheduler]] = {
    cls.name: cls
    for cls in (
        MATBP,
        WorkConservingMATBP,
        Whittle,
        GreedyAge,
        GreedyCost,
        RoundRobin,
        Random,
        Relaxed,
        OptimalScheduler,
    )
}


def make_scheduler(name: str, network: Network, max_age: int | None = None) -> Scheduler:
    """Build a scheduler by its name (see the table in this module's docstring).

    ``"sb3:PATH"`` loads a trained policy for ``network`` (another network than the training one,
    with the same N and number of types, warns).
    """
    if not isinstance(name, str):
        raise TypeError(f"name must be a scheduler name (str), got {name!r}")
    path = sb3_path(name)
    if path is not None:
        return load_entry_point(SB3_SCHEDULER_LOADER)(path, network, max_age)
    if name not in SCHEDULERS:
        raise ValueError(f"unknown scheduler {name!r}; choose one of {sorted(SCHEDULERS)} or sb3:PATH")
    return SCHEDULERS[name](network, max_age)


def as_scheduler(scheduler, network: Network, max_age: int | None = None):
    """A scheduler's name (reference or ``sb3:PATH``) resolved for ``network``; any other
    scheduler passed through."""
    if isinstance(scheduler, str):
        return make_scheduler(scheduler, network, max_age)
    return scheduler
