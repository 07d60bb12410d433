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
    "TRAINING_COLUMNS",
    "training_row",
    "read_training_csv",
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
    "saturated",
    "paired_to",
    "paired_gap",
    "paired_ci95",
)
# Rows of the training table (training_row, read_training_csv).
TRAINING_COLUMNS = (
    "problem",
    "policy",
    "model",
    "n_agents",
    "env_steps",
    "agent_steps",
    "wall_seconds",
    "cpu_seconds",
    "env_steps_per_cpu_s",
    "agent_steps_per_cpu_s",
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
    paired_to: dict | None = None,
) -> list[dict]:
    """CSV rows (:data:`COLUMNS`): one per scheduler, then one for LB.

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
                "saturated": None,
                "paired_to": None if r["controller"] == "mfe" else "mfe",
                "paired_gap": None if r["controller"] == "mfe" else r["gap_to_mfe"],
                "paired_ci95": None if r["controller"] == "mfe" else r["gap_ci95"],
            }
        )
    return rows


def _p_text(p) -> str | float:
    """p of the rows: one number, or one per type as ``0.1/0.2/0.4`` (one CSV cell)."""
    return "/".join(repr(float(q)) for q in p) if isinstance(p, (tuple, list)) else p


def write_csv(rows: Sequence[dict], path) -> None:
    """The rows as a CSV of :data:`COLUMNS` (None as an empty cell), written atomically."""
    export_csv(path, COLUMNS, [{**r, "p": _p_text(r.get("p"))} for r in rows])


_INTS = ("n_agents", "capacity", "n_runs", "horizon", "burn_in", "train_timesteps", "saturated")
_FLOATS = (
    "alpha",
    "p",
    "mean_cost",
    "ci95",
    "gap_to_lb",
    "gap_to_mfe",
    "attempts_per_slot",
    "train_seconds",
    "paired_gap",
    "paired_ci95",
)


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


def training_row(policy: str, model: str, meta: dict) -> dict:
    """A row of :data:`TRAINING_COLUMNS` from a model's sidecar ``meta``: its steps, seconds and
    rates per CPU-second (one torch thread: wall time on a shared machine depends on its load).
    The scheduling script counts env steps, the consensus one agent-steps (N per env step)."""
    t = meta.get("training", {})
    n = int(sum(meta["network"]["counts"]))
    steps, cpu = t.get("num_timesteps"), t.get("cpu_seconds")
    env_steps = None if steps is None else (steps if meta["problem"] == "scheduling" else steps / n)
    rate = None if not (env_steps and cpu) else env_steps / cpu
    return {
        "problem": meta["problem"],
        "policy": policy,
        "model": model,
        "n_agents": n,
        "env_steps": None if env_steps is None else int(round(env_steps)),
        "agent_steps": None if env_steps is None else int(round(env_steps * n)),
        "wall_seconds": t.get("wall_seconds"),
        "cpu_seconds": cpu,
        "env_steps_per_cpu_s": None if rate is None else round(rate, 1),
        "agent_steps_per_cpu_s": None if rate is None else int(round(rate * n)),
    }


def read_training_csv(path) -> list[dict]:
    """The rows of a training CSV (:data:`TRAINING_COLUMNS`), typed again."""
    with open(path, newline="") as fh:
        raw = list(csv.DictReader(fh))
    if raw and tuple(raw[0]) != TRAINING_COLUMNS:
        raise ValueError(f"{path}: columns must be {TRAINING_COLUMNS}, got {tuple(raw[0])}")
    ints = ("n_agents", "env_steps", "agent_steps", "agent_steps_per_cpu_s")
    floats = ("wall_seconds", "cpu_seconds", "env_steps_per_cpu_s")
    return [
        {k: None if v == "" else int(v) if k in ints else float(v) if k in floats else v for k, v in r.items()}
        for r in raw
    ]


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


def _gap_cell(gap, half) -> str:
    if gap is None:
        return ""
    if abs(gap) >= 1e5:
        return f"{gap:.2e}%"
    return f"{gap:+.2f}%" + ("" if half is None else f" +- {half:.2f}%")


def _by_n(rows) -> dict[int, list[dict]]:
    out: dict[int, list[dict]] = {}
    for r in rows:
        out.setdefault(r["n_agents"], []).append(r)
    return out


def markdown(
    rows: Sequence[dict],
    run: str,
    command: str,
    training: Sequence[dict] | None = None,
    notes: Sequence[str] | None = None,
) -> str:
    """The tables of the rows; ``run`` names the run (full, quick), ``command`` rebuilds it,
    ``training`` are rows of training throughput (model, steps, seconds, rates), ``notes`` lines
    printed before the command."""
    lines = [
        f"# RL agents vs reference policies ({run} run)",
        "",
        "Cost per agent and slot, mean over runs with the 95% CI half-width; every policy of one "
        "network on the same seeds (common random numbers).",
        "",
    ]
    sched = [r for r in rows if r["problem"] == "scheduling"]
    if sched:
        r0, groups = sched[0], _by_n(sched)
        runs = sorted({(r["n_runs"], r["horizon"], r["burn_in"]) for r in sched})
        budget = "; ".join(
            f"{k} runs x {h} slots after {b} burn-in (N = "
            + ", ".join(
                f"{n:,}" for n, g in groups.items() if (g[0]["n_runs"], g[0]["horizon"], g[0]["burn_in"]) == (k, h, b)
            )
            + ")"
            for k, h, b in runs
        )
        policies = [p for p in dict.fromkeys(r["policy"] for r in sched) if p != "LB"]
        cell = {(r["policy"], r["n_agents"]): r for r in sched}
        head = " | ".join(f"N = {n:,} (C = {g[0]['capacity']:,})" for n, g in groups.items())
        lines += [
            f"## Scheduling (`matbp/Scheduling-v0`), alpha = {r0['alpha']}, p = {_p_text(r0['p'])}",
            "",
            f"{budget}. Gap to LB with the 95% CI half-width of the mean cost (LB is exact):",
            "",
            f"| policy | {head} |",
            "|---|" + "---|" * len(groups),
        ]
        for p in policies:
            cells = []
            for n in groups:
                r = cell.get((p, n))
                cells.append(
                    ""
                    if r is None
                    else _gap_cell(
                        r["gap_to_lb"], None if r["ci95"] is None else 100 * r["ci95"] / cell[("LB", n)]["mean_cost"]
                    )
                )
            lines.append(f"| {p} | " + " | ".join(cells) + " |")
        lines.append("| LB | " + " | ".join(_num(cell[("LB", n)]["mean_cost"]) for n in groups) + " |")
        paired = [p for p in policies if any(cell.get((p, n), {}).get("paired_to") for n in groups)]
        if paired:
            lines += [
                "",
                "Paired gap to the policy it started from (mean over runs of the cost difference in "
                "percent of LB, with its 95% half-width, same seeds):",
                "",
                f"| policy | against | {' | '.join(f'N = {n:,}' for n in groups)} |",
                "|---|---|" + "---|" * len(groups),
            ]
            for p in paired:
                refs = {cell[(p, n)]["paired_to"] for n in groups if (p, n) in cell}
                cells = [
                    _gap_cell(cell[(p, n)]["paired_gap"], cell[(p, n)]["paired_ci95"]) if (p, n) in cell else ""
                    for n in groups
                ]
                lines.append(f"| {p} | {', '.join(sorted(refs))} | " + " | ".join(cells) + " |")
        starving = [
            f"{r['policy']} at N = {r['n_agents']:,}: {r['saturated']}" for r in sched if (r.get("saturated") or 0) > 0
        ]
        lines += [
            "",
            "Agent-slots at the AoI cap (starving agents): "
            + ("; ".join(starving) if starving else "none, for every policy at every N")
            + ".",
            "",
            "| N | C | policy | mean cost | 95% CI | gap to LB | attempts/slot | at cap |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in sched:
            note = "" if r["feasible"] else " (C not enforced)"
            lines.append(
                f"| {r['n_agents']} | {r['capacity']} | {r['policy']}{note} | {_num(r['mean_cost'])} | "
                f"{_num(r['ci95'], '.3g')} | {_md_pct(r['gap_to_lb'])} | "
                f"{_num(r['attempts_per_slot'], '.3f')} | {_num(r.get('saturated'))} |"
            )
        lines.append("")
    cons = [r for r in rows if r["problem"].startswith("consensus")]
    if cons:
        r0 = cons[0]
        under = r0["problem"][len("consensus (") : -1]
        lines += [
            f"## Consensus (`consensus_v0`) under {under}, alpha = {r0['alpha']}, p = {_p_text(r0['p'])}",
            "",
            f"{r0['n_runs']} runs x {r0['horizon']} slots; the PPO controllers are parameter-shared "
            "(one per-agent policy), each trained at the N of its name. Gap to the MFE controller "
            "with its paired 95% half-width:",
            "",
            "| N | C | controller | mean cost | 95% CI | gap to MFE |",
            "|---|---|---|---|---|---|",
        ]
        for r in cons:
            lines.append(
                f"| {r['n_agents']} | {r['capacity']} | {r['policy']} | {_num(r['mean_cost'])} | "
                f"{_num(r['ci95'], '.3g')} | {_gap_cell(r['gap_to_mfe'], r.get('paired_ci95'))} |"
            )
        lines.append("")
    if training:
        lines += [
            "## Training",
            "",
            "Steps and time of each model's training (from its sidecar), on a 2-core machine shared "
            "with other jobs; the rates are per CPU-second of the training process (one torch thread):",
            "",
            "| policy | model | trained at N | env steps | agent-steps | wall s | CPU s | env steps/CPU-s | agent-steps/CPU-s |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for t in training:
            lines.append(
                f"| {t['policy']} | `{t['model']}` | {t['n_agents']:,} | {_int(t['env_steps'])} | "
                f"{_int(t['agent_steps'])} | {_num(t['wall_seconds'], '.0f')} | {_num(t['cpu_seconds'], '.0f')} | "
                f"{_int(t['env_steps_per_cpu_s'])} | {_int(t['agent_steps_per_cpu_s'])} |"
            )
        lines.append("")
    for note in notes or ():
        lines += [note, ""]
    lines.append(f"Command: `{command}`")
    return "\n".join(lines) + "\n"


def _int(x) -> str:
    return "" if x is None else f"{round(x):,}"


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


def _diverged_note(ax, x: float, diverged: list[str]) -> None:
    """The policies left out of the bars, named in a box at the top right of ``ax``."""
    ax.text(
        x,
        0.97,
        "diverge, not drawn:\n" + "\n".join(diverged),
        transform=ax.transAxes,
        ha="right",
        va="top",
        fontsize=7,
        bbox={"boxstyle": "round", "fc": "w", "ec": "0.7"},
    )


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
            _diverged_note(
                ax, 0.99, [f"{r['policy']} at N = {r['n_agents']}: +{r['gap_to_lb']:.3g}%" for r in diverged]
            )
    if cons:
        ax = next(ax_iter)
        kept = [r for r in cons if r["policy"] != "mfe"]
        diverged = [r for r in kept if r["gap_to_mfe"] > diverged_gap]
        drawn = [r for r in kept if r not in diverged]
        mfe = {r["n_agents"]: r for r in cons if r["policy"] == "mfe"}
        several = len(mfe) > 1
        names = [r["policy"] + (f"\nN = {r['n_agents']}" if several else "") for r in drawn]
        vals = [r["gap_to_mfe"] for r in drawn]
        err = [100.0 * (r["ci95"] or 0.0) / mfe[r["n_agents"]]["mean_cost"] for r in drawn]
        x = np.arange(len(names))
        ax.bar(x, vals, 0.5, yerr=err, capsize=3, color=["C7" if r["policy"] == "zero" else "C2" for r in drawn])
        _value_labels(ax, x, vals, err, fontsize=7)
        band = max(100.0 * (m["ci95"] or 0.0) / m["mean_cost"] for m in mfe.values())
        ax.axhspan(-band, band, color="0.85", zorder=0, label="MFE controller, 95% CI")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=7 if several else None)
        ax.set_xlim(-1, max(1, len(names)))
        ax.legend(fontsize=7, loc="upper left")
        ax.set_ylabel("gap to the MFE controller (%)")
        r0 = cons[0]
        ns = ", ".join(str(n) for n in mfe)
        ax.set_title(f"{r0['problem']}, N = {ns},\nalpha = {r0['alpha']}, p = {_p_text(r0['p'])}", fontsize=10)
        if diverged:
            _diverged_note(
                ax, 0.97, [f"{r['policy']} at N = {r['n_agents']}: +{r['gap_to_mfe']:.3g}%" for r in diverged]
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
