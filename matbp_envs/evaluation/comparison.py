"""Trained policies against the reference policies: the final evaluations and the comparison
tables' rows.

Used by the training scripts (their final evaluation) and by ``baselines/compare.py``. Every
policy of one table runs on the same seeds (common random numbers) on the batched core, so gaps
between policies are paired. Given a results store (:class:`~matbp_envs.evaluation.store.RunStore`),
the runs are kept there and a table built again computes only the runs the store lacks. The rows
go to file with :mod:`~matbp_envs.evaluation.records`, to text with
:mod:`~matbp_envs.evaluation.tables` and to a figure with :mod:`~matbp_envs.evaluation.figures`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from matbp_envs.evaluation.harness import consensus_runs, evaluate_scheduling, policy_key, run_config
from matbp_envs.evaluation.stats import paired_gap, summarise
from matbp_envs.evaluation.store import RunStore
from matbp_envs.evaluation.sweep import Task, run_sweep
from matbp_envs.model import Network
from matbp_envs.theory.mfe import AssumptionWarning

__all__ = ["SCHEDULER_LABELS", "evaluate_controllers", "scheduling_rows", "consensus_rows"]

SCHEDULER_LABELS = {"matbp": "MATB-P"}


def evaluate_controllers(
    network: Network,
    controller,
    scheduler: str,
    seeds: Sequence[int],
    horizon: int,
    burn_in: int = 0,
    references: Sequence[str] = ("mfe", "zero"),
    store: RunStore | None = None,
    command: str = "compare consensus",
) -> list[dict]:
    """Rows {controller, mean_cost, ci95, median, attempts_per_slot, per_run, gap_to_mfe, gap_ci95}.

    ``controller`` (an object, or None for the references alone) first, then the ``references``;
    the gap to the MFE controller (when among them) with its paired 95% half-width. ``store``:
    keep the runs there and compute only those it lacks (a controller object needs a
    ``store_key``, see :func:`~matbp_envs.evaluation.harness.policy_key`).
    """
    seeds = [int(s) for s in seeds]
    controllers = ([controller] if controller is not None else []) + list(references)
    tasks = [
        Task(
            run_config(
                command,
                network,
                horizon,
                burn_in,
                scheduler=policy_key(scheduler, store is None),
                controller=policy_key(c, store is None),
                max_age=None,
            ),
            seeds,
            consensus_runs,
            dict(network=network, scheduler=scheduler, controller=c, horizon=horizon, burn_in=burn_in),
        )
        for c in controllers
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        with np.errstate(over="ignore", invalid="ignore"):  # the zero controller diverges
            if store is None:
                with RunStore(":memory:") as memory:
                    per_controller = run_sweep(tasks, memory)
            else:
                per_controller = run_sweep(tasks, store)
            rows = []
            for c, runs in zip(controllers, per_controller):
                cost = np.array([r["mean_cost"] for r in runs])
                s = summarise(cost)
                rows.append(
                    {
                        "controller": c if isinstance(c, str) else getattr(c, "name", "rl"),
                        "mean_cost": s.mean,
                        "ci95": s.ci95,
                        "median": s.median,
                        "attempts_per_slot": float(np.mean([r["attempts_per_slot"] for r in runs])),
                        "per_run": cost.tolist(),
                    }
                )
    mfe = next((r for r in rows if r["controller"] == "mfe"), None)
    for r in rows:
        r["gap_to_mfe"], r["gap_ci95"] = (None, None) if mfe is None else paired_gap(r["per_run"], mfe["per_run"])
    return rows


def scheduling_rows(
    network: Network,
    alpha: float,
    policies: Sequence,
    seeds: Sequence[int],
    horizon: int,
    burn_in: int = 0,
    training: dict | None = None,
    store: RunStore | None = None,
    paired_to: dict | None = None,
) -> list[dict]:
    """CSV rows (:data:`~matbp_envs.evaluation.records.COLUMNS`): one per scheduler, then one for LB.

    ``alpha``: the capacity ratio the network was made with (recorded, C rounds it);
    ``training`` maps a policy's name to its artifact's training record (steps, seconds);
    ``store`` keeps the runs (see :func:`evaluate_controllers`); ``paired_to`` maps a policy's
    name to another policy of the table: its ``paired_gap`` is the mean over runs of the cost
    difference in percent of LB, with the 95% half-width ``paired_ci95`` of the paired interval.
    """
    bound, results = evaluate_scheduling(
        network, policies, seeds, horizon, burn_in, store=store, command="compare scheduling"
    )
    training, paired_to = training or {}, paired_to or {}
    by_name = {r.policy: r for r in results}
    for name, ref in paired_to.items():
        if name not in by_name or ref not in by_name:
            raise ValueError(f"paired_to: {name!r} -> {ref!r} names a policy not in {sorted(by_name)}")
    base = {
        "problem": "scheduling",
        "n_agents": network.n_agents,
        "capacity": network.capacity,
        "alpha": alpha,
        "p": network.erasure_prob,
        "n_runs": len(seeds),
        "horizon": horizon,
        "burn_in": burn_in,
        "gap_to_mfe": None,
    }
    rows = []
    for r in results:
        info = training.get(r.policy, {})
        ref = paired_to.get(r.policy)
        gap, half = None, None
        if ref is not None:
            gap, half = paired_gap(r.runs.mean_cost, by_name[ref].runs.mean_cost, bound)
        rows.append(
            {
                **base,
                "policy": r.policy,
                "mean_cost": r.cost.mean,
                "ci95": r.cost.ci95,
                "gap_to_lb": r.gap_to_bound,
                "attempts_per_slot": r.attempts_per_slot,
                "feasible": r.feasible,
                "train_timesteps": info.get("num_timesteps"),
                "train_seconds": info.get("wall_seconds"),
                "saturated": int(r.runs.saturated),
                "paired_to": ref,
                "paired_gap": gap,
                "paired_ci95": half,
            }
        )
    rows.append(
        {
            **base,
            "policy": "LB",
            "mean_cost": bound,
            "ci95": None,
            "gap_to_lb": 0.0,
            "attempts_per_slot": float(network.capacity),
            "feasible": True,
            "train_timesteps": None,
            "train_seconds": None,
            "saturated": None,
            "paired_to": None,
            "paired_gap": None,
            "paired_ci95": None,
        }
    )
    return rows


def consensus_rows(
    network: Network,
    alpha: float,
    controller,
    scheduler: str,
    seeds: Sequence[int],
    horizon: int,
    training: dict | None = None,
    store: RunStore | None = None,
) -> list[dict]:
    """CSV rows (:data:`~matbp_envs.evaluation.records.COLUMNS`): the controller, the MFE and the zero controller (``alpha``
    and ``store`` as in :func:`scheduling_rows`)."""
    training = training or {}
    rows = []
    for r in evaluate_controllers(network, controller, scheduler, seeds, horizon, store=store):
        info = training.get(r["controller"], {})
        rows.append(
            {
                "problem": f"consensus ({SCHEDULER_LABELS.get(scheduler, scheduler)})",
                "n_agents": network.n_agents,
                "capacity": network.capacity,
                "alpha": alpha,
                "p": network.erasure_prob,
                "n_runs": len(seeds),
                "horizon": horizon,
                "burn_in": 0,
                "policy": r["controller"],
                "mean_cost": r["mean_cost"],
                "ci95": r["ci95"],
                "gap_to_lb": None,
                "gap_to_mfe": r["gap_to_mfe"],
                "attempts_per_slot": r["attempts_per_slot"],
                "feasible": True,
                "train_timesteps": info.get("num_timesteps"),
                "train_seconds": info.get("wall_seconds"),
                "saturated": None,
                "paired_to": None if r["controller"] == "mfe" else "mfe",
                "paired_gap": None if r["controller"] == "mfe" else r["gap_to_mfe"],
                "paired_ci95": None if r["controller"] == "mfe" else r["gap_ci95"],
            }
        )
    return rows


# The names this module held before the tables, the CSV and the figure got modules of their own:
# kept for one version, with a warning that says where each went.
_MOVED = {
    "COLUMNS": "records",
    "TRAINING_COLUMNS": "records",
    "read_csv": "records",
    "training_row": "records",
    "read_training_csv": "records",
    "format_controller_table": "tables",
    "format_scheduler_table": "tables",
    "gap_line": "tables",
    "markdown": "tables",
    "DIVERGED_GAP": "figures",
    "plot": "figures",
}


def write_csv(rows: Sequence[dict], path) -> None:
    """Deprecated: :func:`matbp_envs.evaluation.records.write_csv` takes ``(path, rows)``."""
    from matbp_envs.evaluation import records

    warnings.warn(
        "matbp_envs.evaluation.comparison.write_csv(rows, path) is deprecated: use "
        "matbp_envs.evaluation.records.write_csv(path, rows)",
        DeprecationWarning,
        stacklevel=2,
    )
    records.write_csv(path, rows)


def __getattr__(name: str):
    if name not in _MOVED:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    module = f"matbp_envs.evaluation.{_MOVED[name]}"
    warnings.warn(
        f"matbp_envs.evaluation.comparison.{name} is deprecated: import it from {module}",
        DeprecationWarning,
        stacklevel=2,
    )
    return getattr(importlib.import_module(module), name)
