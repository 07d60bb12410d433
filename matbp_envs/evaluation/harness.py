"""Policy evaluation on the batched core: R independent runs at once, statistics streamed."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from matbp_envs.core.scheduling import SchedulingModel
from matbp_envs.core.streams import RawStream, channel_rng, scheduler_rng
from matbp_envs.model import Network, check_int
from matbp_envs.theory.relaxed import relaxed_solution
from matbp_envs.policies.schedulers import Scheduler, as_scheduler
from matbp_envs.evaluation.parallel import run_calls
from matbp_envs.evaluation.stats import Summary, summarise

__all__ = ["SchedulingRuns", "simulate_scheduling", "evaluate_scheduling", "PolicyResult",
           "simulate_consensus", "evaluate_consensus", "ConsensusResult"]


def _check_counts(horizon, burn_in) -> tuple[int, int]:
    return check_int("horizon", horizon, 1), check_int("burn_in", burn_in, 0)


@dataclass(frozen=True)
class SchedulingRuns:
    """Per-run results of one scheduler: averages over the slots after the burn-in."""

    policy: str
    seeds: np.ndarray
    mean_cost: np.ndarray          # cost per agent and slot
    attempts_per_slot: np.ndarray
    max_attempts: int              # largest number of attempts in any slot of any run
    saturated: int                 # agent-slots spent at the AoI cap
    enforces_capacity: bool


def simulate_scheduling(network: Network, scheduler: Scheduler | str, seeds: Sequence[int],
                        horizon: int, burn_in: int = 0, max_age: int | None = None,
                        backend: str | None = None) -> SchedulingRuns:
    """Run ``scheduler`` on ``network`` for every seed (one run each, all batched).

    ``backend``: the core's, "numba" or "numpy" (the same results), None: numpy.
    """
    horizon, burn_in = _check_counts(horizon, burn_in)
    seeds = np.asarray(seeds, dtype=np.int64).reshape(-1)
    if seeds.size == 0:
        raise ValueError("seeds must not be empty")
    scheduler = as_scheduler(scheduler, network, max_age)
    model = SchedulingModel(network, max_age=max_age, enforce_capacity=scheduler.enforces_capacity,
                            backend=backend)
    channel = model.channel_stream([channel_rng(int(s)) for s in seeds])
    sched = RawStream([scheduler_rng(int(s)) for s in seeds], network.n_agents)
    scheduler.reset(seeds.size)
    age = model.initial_age(seeds.size)
    total_cost = np.zeros(seeds.size)
    total_attempts = np.zeros(seeds.size)
    max_attempts = saturated = 0
    for k in range(burn_in + horizon):
        scores = scheduler.scores(age, sched)
        age, out = model.step(age, scores, channel)
        if k >= burn_in:
            total_cost += out.cost
            total_attempts += out.attempts
        max_attempts = max(max_attempts, int(out.attempts.max()))
        saturated += int(out.saturated.sum())
    return SchedulingRuns(scheduler.name or type(scheduler).__name__, seeds, total_cost / horizon,
                          total_attempts / horizon, max_attempts, saturated,
                          scheduler.enforces_capacity)


@dataclass(frozen=True)
class PolicyResult:
    """One row of an evaluation table."""

    policy: str
    cost: Summary
    attempts_per_slot: float
    gap_to_bound: float
    gap_ci95: float | None
    feasible: bool
    runs: SchedulingRuns

    def as_dict(self) -> dict:
        return {"policy": self.policy, "mean_cost": self.cost.mean, "ci95": self.cost.ci95,
                "gap_to_bound": self.gap_to_bound, "gap_ci95": self.gap_ci95,
                "attempts_per_slot": self.attempts_per_slot, "feasible": self.feasible,
                "n_runs": self.cost.n_runs, "saturated": self.runs.saturated}


def _chunks(seeds: Sequence[int], workers: int) -> list[list[int]]:
    seeds = [int(s) for s in seeds]
    k = max(1, min(check_int("workers", workers, 1), len(seeds)))
    return [list(c) for c in np.array_split(np.array(seeds, dtype=np.int64), k)]


def _merge_scheduling(parts: list[SchedulingRuns]) -> SchedulingRuns:
    return SchedulingRuns(parts[0].policy, np.concatenate([p.seeds for p in parts]),
                          np.concatenate([p.mean_cost for p in parts]),
                          np.concatenate([p.attempts_per_slot for p in parts]),
                          max(p.max_attempts for p in parts), sum(p.saturated for p in parts),
                          parts[0].enforces_capacity)


def evaluate_scheduling(network: Network, policies: Sequence[Scheduler | str], seeds: Sequence[int],
                        horizon: int, burn_in: int = 0, max_age: int | None = None, workers: int = 1,
                        backend: str | None = None):
    """Evaluate schedulers; returns (lower bound, list of :class:`PolicyResult`).

    ``policies``: scheduler objects or names (reference names or ``sb3:PATH``, resolved once here).
    ``workers`` > 1 splits the seeds of every policy over joblib worker processes; the results
    are those of the serial run (each run draws only from its own seed).
    """
    bound = relaxed_solution(network).lower_bound
    policies = [as_scheduler(p, network, max_age) for p in policies]
    chunks = _chunks(seeds, workers)
    calls = [(simulate_scheduling, (network, policy, chunk, horizon, burn_in, max_age, backend), {})
             for policy in policies for chunk in chunks]
    done = list(run_calls(calls, workers))
    rows = []
    for i in range(len(policies)):
        runs = _merge_scheduling(done[i * len(chunks):(i + 1) * len(chunks)])
        summary = summarise(runs.mean_cost)
        gap, gap_ci = summary.gap(bound)
        rows.append(PolicyResult(runs.policy, summary, float(runs.attempts_per_slot.mean()), gap,
                                 gap_ci, runs.enforces_capacity and runs.max_attempts <= network.capacity,
                                 runs))
    return bound, rows


def simulate_consensus(network: Network, scheduler="matbp", controller="mfe", seeds: Sequence[int] = (0,),
                       horizon: int = 500, burn_in: int = 0, x0_mean=None, x0_std=None,
                       max_age: int | None = None, backend: str | None = None):
    """Run the consensus game for every seed (batched); returns a ConsensusRuns.

    ``scheduler``: a scheduler's name (see :func:`~matbp_envs.policies.schedulers.make_scheduler`)
    or object; ``controller``: a controller's name ("mfe", "zero", "sb3:PATH") or an object with
    ``control(z, age, k)`` (and optionally ``reset(n_runs)``).
    """
    from matbp_envs.core.consensus import ConsensusModel
    from matbp_envs.policies.controllers import make_controller

    horizon, burn_in = _check_counts(horizon, burn_in)
    model = ConsensusModel(network, as_scheduler(scheduler, network, max_age), x0_mean=x0_mean,
                           x0_std=x0_std, max_age=max_age, backend=backend)
    if isinstance(controller, str):
        controller = make_controller(controller, model.network, burn_in + horizon)
    return model.rollout(controller, horizon, [int(s) for s in seeds], burn_in=burn_in)


@dataclass(frozen=True)
class ConsensusResult:
    """One row of a consensus evaluation: box-plot statistics of the per-run average cost."""

    scheduler: str
    controller: str
    cost: Summary
    attempts_per_slot: float
    run_costs: np.ndarray  # per run, in seed order
    feasible: bool = True   # C enforced and never exceeded (not so under the relaxed scheduler)
    max_attempts: int = 0   # the most attempts in any slot of any run

    def as_dict(self) -> dict:
        c = self.cost
        return {"scheduler": self.scheduler, "controller": self.controller, "median_cost": c.median,
                "q25": c.q25, "q75": c.q75, "mean_cost": c.mean, "ci95": c.ci95, "n_runs": c.n_runs,
                "attempts_per_slot": self.attempts_per_slot, "feasible": self.feasible,
                "max_attempts": self.max_attempts}


def evaluate_consensus(network: Network, scheduler: str = "matbp", controller="mfe",
                       seeds: Sequence[int] = range(10), horizon: int = 500, burn_in: int = 0,
                       x0_mean=None, x0_std=None, workers: int = 1, backend: str | None = None):
    """Evaluate one scheduler + controller; returns a :class:`ConsensusResult`.

    ``workers`` > 1 splits the seeds over joblib worker processes (same results).
    """
    from matbp_envs.core.consensus import with_initial_state
    from matbp_envs.policies.controllers import make_controller

    horizon, burn_in = _check_counts(horizon, burn_in)
    name = controller if isinstance(controller, str) else getattr(controller, "name", type(controller).__name__)
    scheduler_name = scheduler if isinstance(scheduler, str) else scheduler.name
    # names resolve once here, not in every worker (an MFE solve, a model load)
    scheduler = as_scheduler(scheduler, network)
    if isinstance(controller, str):
        controller = make_controller(controller, with_initial_state(network, x0_mean=x0_mean, x0_std=x0_std),
                                     burn_in + horizon)
    chunks = _chunks(seeds, workers)
    parts = list(run_calls([(simulate_consensus, (network, scheduler, controller, c, horizon, burn_in,
                                                  x0_mean, x0_std, None, backend), {})
                                for c in chunks], workers))
    cost = np.concatenate([p.mean_cost for p in parts])
    attempts = np.concatenate([p.attempts_per_slot for p in parts])
    result = ConsensusResult(scheduler_name, name, summarise(cost), float(attempts.mean()), cost,
                             feasible=all(p.feasible for p in parts),
                             max_attempts=max(p.max_attempts for p in parts))
    return result
