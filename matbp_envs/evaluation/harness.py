"""Policy evaluation on the batched core: R independent runs at once, statistics streamed.

The evaluations keep their runs in a results store (:class:`~matbp_envs.evaluation.store.RunStore`,
one in memory unless one is given) under their full configuration and seed: given a store on
disk, an evaluation run again, interrupted or with more seeds, computes only the runs it lacks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from matbp_envs.core.backend import resolve_backend
from matbp_envs.core.scheduling import SchedulingModel, SchedulingRuns
from matbp_envs.envs.spec import ConsensusSpec, SchedulingSpec
from matbp_envs.evaluation.stats import Summary, summarise
from matbp_envs.evaluation.store import RunStore, check_seeds, file_digest, network_config
from matbp_envs.evaluation.sweep import Task, run_sweep
from matbp_envs.model import Network, check_int, renamed_keyword
from matbp_envs.policies.entry_points import sb3_path
from matbp_envs.policies.schedulers import Scheduler, as_scheduler
from matbp_envs.theory.relaxed import relaxed_solution

__all__ = [
    "SchedulingRuns",
    "simulate_scheduling",
    "evaluate_scheduling",
    "PolicyResult",
    "simulate_consensus",
    "evaluate_consensus",
    "ConsensusResult",
    "scheduling_runs",
    "consensus_runs",
    "policy_key",
    "run_config",
    "problem_spec",
]


# what a stored run of each kind holds (checked when read)
SCHEDULING_FIELDS = ("mean_cost", "attempts_per_slot", "max_attempts", "saturated")
CONSENSUS_FIELDS = ("mean_cost", "attempts_per_slot", "max_attempts", "feasible")


def _check_counts(horizon, burn_in) -> tuple[int, int]:
    return check_int("horizon", horizon, 1), check_int("burn_in", burn_in, 0)


@renamed_keyword("backend", "core")
def simulate_scheduling(
    network: Network,
    scheduler: Scheduler | str,
    seeds: Sequence[int],
    horizon: int,
    burn_in: int = 0,
    max_age: int | None = None,
    core: str | None = None,
) -> SchedulingRuns:
    """Run ``scheduler`` on ``network`` for every seed (one run each, all batched).

    ``core``: the simulation core, "numba" or "numpy" (the same results; ``backend=`` is its old
    name); None: numba if installed
    (numpy for a small job while numba is not loaded: :func:`~matbp_envs.core.backend.default_backend`).
    """
    horizon, burn_in = _check_counts(horizon, burn_in)
    seeds = np.asarray(seeds, dtype=np.int64).reshape(-1)
    if seeds.size == 0:
        raise ValueError("seeds must not be empty")
    scheduler = as_scheduler(scheduler, network, max_age)
    core = resolve_backend(core, seeds.size * network.n_agents * (burn_in + horizon))
    model = SchedulingModel(network, max_age=max_age, enforce_capacity=scheduler.enforces_capacity, core=core)
    return model.rollout(scheduler, horizon, seeds, burn_in=burn_in)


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
        return {
            "policy": self.policy,
            "mean_cost": self.cost.mean,
            "ci95": self.cost.ci95,
            "gap_to_bound": self.gap_to_bound,
            "gap_ci95": self.gap_ci95,
            "attempts_per_slot": self.attempts_per_slot,
            "feasible": self.feasible,
            "n_runs": self.cost.n_runs,
            "saturated": self.runs.saturated,
        }


def policy_key(policy, in_memory: bool = False):
    """How a scheduler or controller is named in a run's configuration.

    A name stands for itself; ``sb3:PATH`` for the SHA-256 of the model and its sidecar (moving
    the files changes nothing, retraining does); an object for its ``store_key`` attribute.
    Objects without one can only be kept in a store in memory (``in_memory``).
    """
    if isinstance(policy, str):
        path = sb3_path(policy)
        if path is None:
            return policy
        from matbp_envs.integrations.artifacts import model_path, sidecar_path

        try:
            return {"sb3": file_digest(model_path(path)), "sidecar": file_digest(sidecar_path(path))}
        except OSError as exc:
            raise ValueError(f"{policy}: cannot read the model ({exc.strerror}: {exc.filename})") from None
    key = getattr(policy, "store_key", None)
    if key is not None:
        return key
    if in_memory:
        return {"object": f"{type(policy).__qualname__}@{id(policy):x}"}
    raise ValueError(
        f"a results store on disk needs schedulers and controllers named by a string or "
        f"carrying a store_key, got {policy!r}"
    )


def run_config(command: str, network: Network, horizon: int, burn_in: int, **policy) -> dict:
    """A run's configuration: ``command``, the network (with its initial states), horizon,
    burn-in, the package version and ``policy`` (scheduler, controller, max_age)."""
    from matbp_envs import __version__

    return {
        "command": command,
        "version": __version__,
        "network": network_config(network),
        "horizon": int(horizon),
        "burn_in": int(burn_in),
        **policy,
    }


@renamed_keyword("backend", "core")
def scheduling_runs(
    network: Network,
    scheduler,
    seeds: Sequence[int],
    horizon: int,
    burn_in: int = 0,
    max_age: int | None = None,
    core: str | None = None,
) -> list[dict]:
    """:func:`simulate_scheduling` as one row per seed (what a results store keeps of a run)."""
    runs = simulate_scheduling(network, scheduler, seeds, horizon, burn_in, max_age, core)
    return [
        {
            "seed": int(s),
            "mean_cost": float(c),
            "attempts_per_slot": float(a),
            "max_attempts": int(m),
            "saturated": int(k),
        }
        for s, c, a, m, k in zip(
            runs.seeds, runs.mean_cost, runs.attempts_per_slot, runs.run_max_attempts, runs.run_saturated
        )
    ]


PROGRESS_BATCHES = 20  # at most, per task, when a progress bar is shown
PROGRESS_WIDTH = 1 << 15  # runs x agents per slot of a batch, at least: numpy's per-call cost stays small


def progress_batches(n_seeds: int, n_agents: int, workers: int, progress: bool) -> int:
    """Batches per task: one per worker, or with a progress bar more (so that it moves), each of
    at least :data:`PROGRESS_WIDTH` agent-runs. Batching changes no result (each run draws from
    its own seed)."""
    if not progress:
        return workers
    per_batch = -(-PROGRESS_WIDTH // n_agents)
    return max(workers, min(PROGRESS_BATCHES, -(-n_seeds // per_batch)))


def _sweep(tasks: list[Task], store: RunStore | None, workers: int, progress: bool = False, chunks: int = 1):
    """The rows of every task, from ``store`` or (None) a store in memory for this call only."""
    if store is not None:
        return run_sweep(tasks, store, workers, progress=progress, chunks=chunks)
    with RunStore(":memory:") as memory:
        return run_sweep(tasks, memory, workers, progress=progress, chunks=chunks)


def _task_core(core: str | None, progress: bool, work: int) -> str | None:
    """The core of a task split for a progress bar: chosen for the whole task's ``work``
    (agent-slots), as it would be unsplit, not for each smaller batch."""
    return resolve_backend(core, work) if progress else core


def _seed_list(seeds) -> list[int]:
    seeds = check_seeds(seeds)
    if not seeds:
        raise ValueError("seeds must not be empty")
    return seeds


def problem_spec(cls, network, horizon, **settings):
    """``network`` if it is a spec of ``cls`` (the other arguments then None), else the spec of
    ``network`` and the settings (``horizon`` needed)."""
    given = {k: v for k, v in settings.items() if v is not None}
    if isinstance(network, cls):
        if horizon is not None or given:
            extra = ", ".join(f"{k}={v!r}" for k, v in ({"horizon": horizon} | given).items() if v is not None)
            raise ValueError(f"a {cls.__name__} already fixes its settings; got also {extra}")
        return network
    if horizon is None:
        raise TypeError(f"horizon is needed when network is a Network, not a {cls.__name__}")
    return cls(network, horizon=horizon, **given)


def _key_max_age(spec) -> int | None:
    return None if spec.default_max_age else spec.max_age  # how stores have keyed the default cap


@renamed_keyword("backend", "core")
def evaluate_scheduling(
    network: Network | SchedulingSpec,
    policies: Sequence[Scheduler | str],
    seeds: Sequence[int],
    horizon: int | None = None,
    burn_in: int = 0,
    max_age: int | None = None,
    workers: int = 1,
    core: str | None = None,
    store: RunStore | None = None,
    command: str = "evaluate scheduling",
    progress: bool = False,
):
    """Evaluate schedulers; returns (lower bound, list of :class:`PolicyResult`).

    ``network``: a :class:`~matbp_envs.envs.spec.SchedulingSpec` (its horizon, AoI cap and core;
    ``horizon``, ``max_age`` and ``core`` then left out), or a network with ``horizon``.
    ``policies``: scheduler objects or names (reference names or ``sb3:PATH``, resolved once here).
    ``workers`` > 1 splits the seeds of every policy over joblib worker processes; the results
    are those of the serial run (each run draws only from its own seed). ``store``: keep the
    runs there (under ``command`` and the full configuration) and compute only those it lacks;
    ``core`` (as in :func:`simulate_scheduling`) is not part of a run's configuration, since
    both cores give the same bits.
    """
    spec = problem_spec(SchedulingSpec, network, horizon, max_age=max_age, core=core)
    network, horizon, max_age, core = spec.network, spec.horizon, spec.max_age, spec.core
    burn_in = check_int("burn_in", burn_in, 0)
    workers = check_int("workers", workers, 1)
    seeds = _seed_list(seeds)
    bound = relaxed_solution(network).lower_bound
    keys = [policy_key(p, in_memory=store is None) for p in policies]
    resolved = [as_scheduler(p, network, max_age) for p in policies]
    core = _task_core(core, progress, len(seeds) * network.n_agents * (burn_in + horizon))
    tasks = [
        Task(
            run_config(command, network, horizon, burn_in, scheduler=key, max_age=_key_max_age(spec)),
            seeds,
            scheduling_runs,
            dict(network=network, scheduler=policy, horizon=horizon, burn_in=burn_in, max_age=max_age, core=core),
            SCHEDULING_FIELDS,
        )
        for key, policy in zip(keys, resolved)
    ]
    per_policy = _sweep(
        tasks, store, workers, progress, progress_batches(len(seeds), network.n_agents, workers, progress)
    )
    rows = []
    for policy, runs in zip(resolved, per_policy):
        runs = SchedulingRuns(
            policy.name or type(policy).__name__,
            np.array([r["seed"] for r in runs], dtype=np.int64),
            np.array([r["mean_cost"] for r in runs]),
            np.array([r["attempts_per_slot"] for r in runs]),
            max(r["max_attempts"] for r in runs),
            sum(r["saturated"] for r in runs),
            policy.enforces_capacity,
            np.array([r["max_attempts"] for r in runs]),
            np.array([r["saturated"] for r in runs]),
        )
        summary = summarise(runs.mean_cost)
        gap, gap_ci = summary.gap(bound)
        rows.append(
            PolicyResult(
                runs.policy,
                summary,
                float(runs.attempts_per_slot.mean()),
                gap,
                gap_ci,
                runs.enforces_capacity and runs.max_attempts <= network.capacity,
                runs,
            )
        )
    return bound, rows


@renamed_keyword("backend", "core")
def simulate_consensus(
    network: Network,
    scheduler="matbp",
    controller="mfe",
    seeds: Sequence[int] = (0,),
    horizon: int = 500,
    burn_in: int = 0,
    x0_mean=None,
    x0_std=None,
    max_age: int | None = None,
    core: str | None = None,
    z_prior: str = "mean",
):
    """Run the consensus game for every seed (batched); returns a ConsensusRuns.

    ``scheduler``: a scheduler's name (see :func:`~matbp_envs.policies.schedulers.make_scheduler`)
    or object; ``controller``: a controller's name ("mfe", "zero", "sb3:PATH") or an object with
    ``control(z, age, k)`` (and optionally ``reset(n_runs)``).
    """
    from matbp_envs.core.consensus import ConsensusModel
    from matbp_envs.policies.controllers import make_controller

    horizon, burn_in = _check_counts(horizon, burn_in)
    seeds = [int(s) for s in seeds]
    core = resolve_backend(core, len(seeds) * network.n_agents * (burn_in + horizon))
    model = ConsensusModel(
        network,
        as_scheduler(scheduler, network, max_age),
        x0_mean=x0_mean,
        x0_std=x0_std,
        max_age=max_age,
        z_prior=z_prior,
        core=core,
    )
    if isinstance(controller, str):
        controller = make_controller(controller, model.network, burn_in + horizon)
    return model.rollout(controller, horizon, seeds, burn_in=burn_in)


@dataclass(frozen=True)
class ConsensusResult:
    """One row of a consensus evaluation: box-plot statistics of the per-run average cost."""

    scheduler: str
    controller: str
    cost: Summary
    attempts_per_slot: float
    run_costs: np.ndarray  # per run, in seed order
    feasible: bool = True  # C enforced and never exceeded (not so under the relaxed scheduler)
    max_attempts: int = 0  # the most attempts in any slot of any run

    def as_dict(self) -> dict:
        c = self.cost
        return {
            "scheduler": self.scheduler,
            "controller": self.controller,
            "median_cost": c.median,
            "q25": c.q25,
            "q75": c.q75,
            "mean_cost": c.mean,
            "ci95": c.ci95,
            "n_runs": c.n_runs,
            "attempts_per_slot": self.attempts_per_slot,
            "feasible": self.feasible,
            "max_attempts": self.max_attempts,
        }


@renamed_keyword("backend", "core")
def consensus_runs(
    network: Network,
    scheduler,
    controller,
    seeds: Sequence[int],
    horizon: int,
    burn_in: int = 0,
    x0_mean=None,
    x0_std=None,
    core: str | None = None,
    max_age: int | None = None,
    z_prior: str = "mean",
) -> list[dict]:
    """:func:`simulate_consensus` as one row per seed (what a results store keeps of a run)."""
    runs = simulate_consensus(
        network, scheduler, controller, seeds, horizon, burn_in, x0_mean, x0_std, max_age, core, z_prior
    )
    return [
        {
            "seed": int(s),
            "mean_cost": float(c),
            "attempts_per_slot": float(a),
            "max_attempts": int(m),
            "feasible": bool(runs.enforces_capacity and (runs.capacity is None or m <= runs.capacity)),
        }
        for s, c, a, m in zip(seeds, runs.mean_cost, runs.attempts_per_slot, runs.run_max_attempts)
    ]


@renamed_keyword("backend", "core")
def evaluate_consensus(
    network: Network | ConsensusSpec,
    scheduler: str | None = None,
    controller="mfe",
    seeds: Sequence[int] = range(10),
    horizon: int | None = None,
    burn_in: int = 0,
    x0_mean=None,
    x0_std=None,
    workers: int = 1,
    core: str | None = None,
    store: RunStore | None = None,
    command: str = "evaluate consensus",
    progress: bool = False,
):
    """Evaluate one scheduler + controller; returns a :class:`ConsensusResult`.

    ``network``: a :class:`~matbp_envs.envs.spec.ConsensusSpec` (its scheduler, horizon, initial
    state, AoI cap, prior and core; those arguments then left out), or a network, with
    ``scheduler`` (default ``"matbp"``), ``horizon`` (default 500) and the initial state.
    ``workers`` > 1 splits the seeds over joblib worker processes (same results); ``store`` and
    ``progress`` as in :func:`evaluate_scheduling`.
    """
    from matbp_envs.policies.controllers import make_controller

    if isinstance(network, ConsensusSpec):
        spec = problem_spec(
            ConsensusSpec, network, horizon, scheduler=scheduler, x0_mean=x0_mean, x0_std=x0_std, core=core
        )
    else:
        spec = ConsensusSpec.from_kwargs(
            network=network,
            horizon=500 if horizon is None else horizon,
            scheduler=scheduler or "matbp",
            x0_mean=x0_mean,
            x0_std=x0_std,
            core=core,
        )
    started, scheduler, horizon, core = spec.network, spec.scheduler, spec.horizon, spec.core
    burn_in = check_int("burn_in", burn_in, 0)
    workers = check_int("workers", workers, 1)
    seeds = _seed_list(seeds)
    name = controller if isinstance(controller, str) else getattr(controller, "name", type(controller).__name__)
    scheduler_name = scheduler if isinstance(scheduler, str) else scheduler.name
    prior = {} if spec.z_prior == "mean" else {"z_prior": spec.z_prior}  # the keys of stores before the prior
    config = run_config(
        command,
        started,
        horizon,
        burn_in,
        scheduler=policy_key(scheduler, store is None),
        controller=policy_key(controller, store is None),
        max_age=_key_max_age(spec),
        **prior,
    )
    # names resolve once here, not in every worker (an MFE solve, a model load), and only when
    # some run is missing
    if store is None or store.missing(config, seeds):
        scheduler = as_scheduler(scheduler, started, spec.max_age)
        if isinstance(controller, str):
            controller = make_controller(controller, started, burn_in + horizon)
    core = _task_core(core, progress, len(seeds) * started.n_agents * (burn_in + horizon))
    task = Task(
        config,
        seeds,
        consensus_runs,
        dict(
            network=started,
            scheduler=scheduler,
            controller=controller,
            horizon=horizon,
            burn_in=burn_in,
            core=core,
            max_age=spec.max_age,
            z_prior=spec.z_prior,
        ),
        CONSENSUS_FIELDS,
    )
    (runs,) = _sweep(
        [task], store, workers, progress, progress_batches(len(seeds), started.n_agents, workers, progress)
    )
    cost = np.array([r["mean_cost"] for r in runs])
    attempts = np.array([r["attempts_per_slot"] for r in runs])
    return ConsensusResult(
        scheduler_name,
        name,
        summarise(cost),
        float(attempts.mean()),
        cost,
        feasible=all(r["feasible"] for r in runs),
        max_attempts=max(r["max_attempts"] for r in runs),
    )
