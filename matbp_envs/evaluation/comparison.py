"""Trained policies against the reference policies: evaluation tables, CSV, Markdown and figure.

Used by the training scripts (their final evaluation) and by ``baselines/compare.py``. Every
policy of one table runs on the same seeds (common random numbers) on the batched core, so gaps
between policies are paired. Given a results store (:class:`~matbp_envs.evaluation.store.RunStore`),
the runs are kept there and a table built again computes only the runs the store lacks; the CSV
(:func:`write_csv`) is written whole or not at all.
"""

from __future__ import annotations

import csv
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from matbp_envs.evaluation.harness import PolicyResult, consensus_runs, evaluate_scheduling, policy_key, run_config
from matbp_envs.evaluation.stats import paired_gap, summarise
from matbp_envs.evaluation.store import RunStore
from matbp_envs.evaluation.store import write_csv as export_csv
from matbp_envs.evaluation.sweep import Task, run_sweep
from matbp_envs.model import Network
from matbp_envs.theory.mfe import AssumptionWarning

__all__ = [
    "COLUMNS",
    "DIVERGED_GAP",
    "evaluate_controllers",
    "format_controller_table",
    "format_scheduler_table",
    "gap_line",
    "scheduling_rows",
    "consensus_rows",
    "write_csv",
    "read_csv",
    "markdown",
    "plot",
]

COLUMNS = (
    "problem",
    "n_agents",
    "capacity",
    "alpha",
    "p",
    "policy",
    "mean_cost",
    "ci95",
    "gap_to_lb",
    "gap_to_mfe",
    "attempts_per_slot",
    "feasible",
    "n_runs",
    "horizon",
    "burn_in",
    "train_timesteps",
    "train_seconds",
)
# A policy this far (in percent) above its yardstick has diverged: the figure names it, no bar.
DIVERGED_GAP = 1000.0
SCHEDULER_LABELS = {"matbp": "MATB-P"}


def _pct(x, spec: str = ".2f", big: str = ".3g") -> str:
    return "n/a" if x is None else (format(x, spec) if abs(x) < 1e6 else format(x, big)) + "%"


# ----------------------------------------------------------------------------- final evaluations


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


def format_controller_table(rows: Sequence[dict]) -> str:
    """The rows of :func:`evaluate_controllers` as a text table."""
    lines = [f"{'controller':>14} {'mean cost':>12} {'95% CI':>10} {'gap to MFE':>11} {'+/-':>7}"]
    for r in rows:
        ci = "n/a" if r["ci95"] is None else f"{r['ci95']:.4g}"
        gci = r.get("gap_ci95")
        gci = "n/a" if gci is None else (f"{gci:.2f}" if abs(gci) < 1e6 else f"{gci:.2g}")
        lines.append(
            f"{r['controller'][:14]:>14} {r['mean_cost']:>12.6g} {ci:>10} {_pct(r['gap_to_mfe']):>11} {gci:>7}"
        )
    return "\n".join(lines)


def format_scheduler_table(bound: float, rows: Sequence[PolicyResult]) -> str:
    """The rows of :func:`~matbp_envs.evaluation.harness.evaluate_scheduling` as a text table."""
    lines = [f"{'policy':>12} {'mean cost':>11} {'95% CI':>9} {'gap to LB':>10}"]
    for r in rows:
        ci = "n/a" if r.cost.ci95 is None else f"{r.cost.ci95:.4g}"
        note = "  (some agents starve at the AoI cap: train longer)" if r.cost.mean > 100 * bound else ""
        lines.append(f"{r.policy:>12} {r.cost.mean:>11.5g} {ci:>9} {_pct(r.gap_to_bound):>10}{note}")
    return "\n".join(lines)


def gap_line(yardstick: str, name: str, gap: float, half: float | None, references: dict) -> str:
    """One line: the gap of ``name`` to the yardstick, with the references' gaps beside it."""
    own = _pct(gap, "+.2f", "+.3g") + ("" if half is None else f" +- {_pct(half, '.2f', '.2g')}")
    refs = ", ".join(f"{k} {_pct(v, '+.2f', '+.3g')}" for k, v in references.items())
    return f"gap to {yardstick}: {name} {own}" + (f" ({refs} on the same seeds)" if refs else "")


# ----------------------------------------------------------------------------- comparison tables


def scheduling_rows(
    network: Network,
    alpha: float,
    policies: Sequence,
    seeds: Sequence[int],
    horizon: int,
    burn_in: int = 0,
    training: dict | None = None,
    store: RunStore | None = None,
) -> list[dict]:
    """CSV rows (:data:`COLUMNS`): one per scheduler, then one for LB.

    ``alpha``: the capacity ratio the network was made with (recorded, C rounds it);
    ``training`` maps a policy's name to its artifact's training record (steps, seconds);
    ``store`` keeps the runs (see :func:`evaluate_controllers`).
    """
    bound, results = evaluate_scheduling(
        network, policies, seeds, horizon, burn_in, store=store, command="compare scheduling"
    )
    training = training or {}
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
    """CSV rows (:data:`COLUMNS`): the controller, the MFE and the zero controller (``alpha``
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
            }
        )
    return rows


def _p_text(p) -> str | float:
    """p of the rows: one number, or one per type as ``0.1/0.2/0.4`` (one CSV cell)."""
    return "/".join(repr(float(q)) for q in p) if isinstance(p, (tuple, list)) else p


def write_csv(rows: Sequence[dict], path) -> None:
    """The rows as a CSV of :data:`COLUMNS` (None as an empty cell), written atomically."""
    export_csv(path, COLUMNS, [{**r, "p": _p_text(r.get("p"))} for r in rows])


_INTS = ("n_agents", "capacity", "n_runs", "horizon", "burn_in", "train_timesteps")
_FLOATS = ("alpha", "p", "mean_cost", "ci95", "gap_to_lb", "gap_to_mfe", "attempts_per_slot", "train_seconds")


def read_csv(path) -> list[dict]:
    """The rows of :func:`write_csv`, typed again (empty cells are None)."""
    with open(path, newline="") as fh:
        raw = list(csv.DictReader(fh))
    if raw and set(raw[0]) != set(COLUMNS):
        raise ValueError(f"{path}: columns must be {COLUMNS}, got {tuple(raw[0])}")
    rows = []
    for r in raw:
        row = {}
        for k, v in r.items():
            if v == "":
                row[k] = None
            elif k in _INTS:
                row[k] = int(v)
            elif k == "p" and "/" in v:
                row[k] = tuple(float(q) for q in v.split("/"))
            elif k in _FLOATS:
                row[k] = float(v)
            elif k == "feasible":
                row[k] = v == "True"
            else:
                row[k] = v
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------- Markdown


def _num(x, spec=".5g"):
    if x is None:
        return ""
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(x)
    return format(float(x), spec)


def _md_pct(x):
    if x is None:
        return ""
    return f"{x:.1f}%" if abs(x) < 1e5 else f"{x:.2e}%"


def _trained(rows, unit: str, loaded_from: str | None) -> str:
    """'trained for T unit (S s)' per network, from the models' training records."""
    parts = []
    for r in rows:
        if r["policy"] == "ppo":
            t = "?" if r["train_timesteps"] is None else f"{r['train_timesteps']:,}"
            sec = "" if r["train_seconds"] is None else f", {r['train_seconds']:.0f} s"
            parts.append(f"{t} {unit}{sec}" + (f" at N = {r['n_agents']}" if r["problem"] == "scheduling" else ""))
    src = f"loaded from {loaded_from}, " if loaded_from else ""
    return f"{src}trained for " + "; ".join(parts) if parts else "not evaluated"


def markdown(rows: Sequence[dict], run: str, command: str, loaded_from: str | None = None) -> str:
    """The tables of the rows; ``run`` names the run (full, quick), ``command`` rebuilds it."""
    lines = [
        f"# RL agents vs reference policies ({run} run)",
        "",
        "Cost per agent and slot, mean over runs with the 95% CI half-width; every policy of a "
        "table on the same seeds (common random numbers).",
        "",
    ]
    sched = [r for r in rows if r["problem"] == "scheduling"]
    if sched:
        r0 = sched[0]
        lines += [
            f"## Scheduling (`matbp/Scheduling-v0`), alpha = {r0['alpha']}, p = {_p_text(r0['p'])}",
            "",
            f"{r0['n_runs']} runs x {r0['horizon']} slots after {r0['burn_in']} burn-in; PPO "
            f"{_trained(sched, 'env steps', loaded_from)}.",
            "",
        ]
        lines += [
            "| N | C | policy | mean cost | 95% CI | gap to LB | attempts/slot |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in sched:
            note = "" if r["feasible"] else " (C not enforced)"
            lines.append(
                f"| {r['n_agents']} | {r['capacity']} | {r['policy']}{note} | {_num(r['mean_cost'])} | "
                f"{_num(r['ci95'], '.3g')} | {_md_pct(r['gap_to_lb'])} | "
                f"{_num(r['attempts_per_slot'], '.3f')} |"
            )
        lines.append("")
    cons = [r for r in rows if r["problem"].startswith("consensus")]
    if cons:
        r0 = cons[0]
        under = r0["problem"][len("consensus (") : -1]
        lines += [
            f"## Consensus (`consensus_v0`) under {under}, N = {r0['n_agents']}, alpha = {r0['alpha']}, p = {_p_text(r0['p'])}",
            "",
            f"{r0['n_runs']} runs x {r0['horizon']} slots; PPO (parameter "
            f"sharing) {_trained(cons, 'agent-steps', loaded_from)}.",
            "",
            "| controller | mean cost | 95% CI | gap to MFE |",
            "|---|---|---|---|",
        ]
        for r in cons:
            lines.append(
                f"| {r['policy']} | {_num(r['mean_cost'])} | {_num(r['ci95'], '.3g')} | {_md_pct(r['gap_to_mfe'])} |"
            )
        lines.append("")
    lines.append(f"Command: `{command}`")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- figure


def _value_labels(ax, x, vals, err, fontsize) -> None:
    for xi, v, e in zip(x, vals, err):
        if np.isfinite(v):
            ax.annotate(
                f"{v:.1f}",
                (xi, v + e if v >= 0 else v - e),
                xytext=(0, 2 if v >= 0 else -2),
                textcoords="offset points",
                ha="center",
                va="bottom" if v >= 0 else "top",
                fontsize=fontsize,
            )


def _diverged_note(diverged: list[str]) -> str:
    return "diverge, not drawn:\n" + "\n".join(diverged)


def plot(rows: Sequence[dict], path, diverged_gap: float = DIVERGED_GAP):
    """Gap to LB (scheduling) and to the MFE controller (consensus) in percent, linear axes.

    Bars: the mean gap over runs; error bars: the mean cost's 95% half-width in percent of the
    yardstick. Policies more than ``diverged_gap`` percent above it are named in a note, not drawn.
    Returns the (closed) matplotlib figure.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sched = [r for r in rows if r["problem"] == "scheduling"]
    cons = [r for r in rows if r["problem"].startswith("consensus")]
    panels = [p for p in (sched, cons) if p]
    if not panels:
        raise ValueError("plot needs scheduling or consensus rows, got none")
    fig, axes = plt.subplots(
        1,
        len(panels),
        figsize=(6.5 * len(panels), 4.2),
        squeeze=False,
        gridspec_kw={"width_ratios": [3, 1][: len(panels)] if len(panels) == 2 else None},
    )
    ax_iter = iter(axes[0])
    if sched:
        ax = next(ax_iter)
        ns = list(dict.fromkeys(r["n_agents"] for r in sched))
        kept = [r for r in sched if r["policy"] != "LB"]
        diverged = [r for r in kept if r["gap_to_lb"] > diverged_gap]
        names = {r["policy"] for r in diverged}
        policies = [p for p in dict.fromkeys(r["policy"] for r in kept) if p not in names]
        width = 0.8 / len(ns)
        for j, n in enumerate(ns):
            by = {r["policy"]: r for r in sched if r["n_agents"] == n}
            lb = by["LB"]["mean_cost"]
            x = np.arange(len(policies)) + (j - (len(ns) - 1) / 2) * width
            vals = [by[p]["gap_to_lb"] if p in by else np.nan for p in policies]
            err = [100.0 * (by[p]["ci95"] or 0.0) / lb if p in by else 0.0 for p in policies]
            ax.bar(x, vals, width, yerr=err, capsize=2, label=f"N = {n}")
            _value_labels(ax, x, vals, err, fontsize=6)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xticks(np.arange(len(policies)), policies, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel("gap to LB (%)")
        r0 = sched[0]
        ax.set_title(f"scheduling, alpha = {r0['alpha']}, p = {_p_text(r0['p'])}", fontsize=10)
        ax.legend(fontsize=8, loc="upper left")
        if diverged:
            ax.text(
                0.99,
                0.97,
                _diverged_note([f"{r['policy']} at N = {r['n_agents']}: +{r['gap_to_lb']:.3g}%" for r in diverged]),
                transform=ax.transAxes,
                ha="right",
                va="top",
                fontsize=7,
                bbox={"boxstyle": "round", "fc": "w", "ec": "0.7"},
            )
    if cons:
        ax = next(ax_iter)
        kept = [r for r in cons if r["policy"] != "mfe"]
        diverged = [r for r in kept if r["gap_to_mfe"] > diverged_gap]
        drawn = [r for r in kept if r not in diverged]
        mfe = next(r for r in cons if r["policy"] == "mfe")
        names = [r["policy"] for r in drawn]
        vals = [r["gap_to_mfe"] for r in drawn]
        err = [100.0 * (r["ci95"] or 0.0) / mfe["mean_cost"] for r in drawn]
        x = np.arange(len(names))
        ax.bar(x, vals, 0.5, yerr=err, capsize=3, color=["C2" if n == "ppo" else "C7" for n in names])
        _value_labels(ax, x, vals, err, fontsize=7)
        band = 100.0 * (mfe["ci95"] or 0.0) / mfe["mean_cost"]
        ax.axhspan(-band, band, color="0.85", zorder=0, label="MFE controller, 95% CI")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xticks(x, names)
        ax.set_xlim(-1, max(1, len(names)))
        ax.legend(fontsize=7, loc="upper left")
        ax.set_ylabel("gap to the MFE controller (%)")
        r0 = cons[0]
        ax.set_title(
            f"{r0['problem']}, N = {r0['n_agents']},\nalpha = {r0['alpha']}, p = {_p_text(r0['p'])}", fontsize=10
        )
        if diverged:
            ax.text(
                0.97,
                0.97,
                _diverged_note([f"{r['policy']}: +{r['gap_to_mfe']:.3g}%" for r in diverged]),
                transform=ax.transAxes,
                ha="right",
                va="top",
                fontsize=7,
                bbox={"boxstyle": "round", "fc": "w", "ec": "0.7"},
            )
        top = max([1.0, band, *(v + e for v, e in zip(vals, err))])
        ax.set_ylim(min([-band, *(v - e for v, e in zip(vals, err))]) * 1.3, 1.6 * top)
    fig.text(
        0.005,
        0.005,
        "error bars: 95% CI of the mean cost over runs, in percent of the yardstick (LB or the MFE controller's mean)",
        fontsize=7,
        color="0.3",
    )
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(Path(path), dpi=110)
    plt.close(fig)  # out of pyplot's registry; the returned figure stays inspectable
    return fig
