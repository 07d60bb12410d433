"""The comparison tables as text: the training scripts' final tables and lines, and the Markdown
page of ``baselines/compare.py``."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from matbp_envs.evaluation.harness import PolicyResult
from matbp_envs.evaluation.records import p_text
from matbp_envs.evaluation.text import fixed

__all__ = ["format_controller_table", "format_scheduler_table", "gap_line", "markdown"]


def _pct(x, decimals: int = 2, signed: bool = False) -> str:
    return "n/a" if x is None else fixed(x, decimals, signed) + "%"


def format_controller_table(rows: Sequence[dict]) -> str:
    """The rows of :func:`evaluate_controllers` as a text table."""
    lines = [f"{'controller':>14} {'mean cost':>12} {'95% CI':>10} {'gap to MFE':>11} {'+/-':>7}"]
    for r in rows:
        ci = "n/a" if r["ci95"] is None else f"{r['ci95']:.4g}"
        gci = r.get("gap_ci95")
        gci = fixed(gci)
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
    own = _pct(gap, signed=True) + ("" if half is None else f" +- {_pct(half)}")
    refs = ", ".join(f"{k} {_pct(v, signed=True)}" for k, v in references.items())
    return f"gap to {yardstick}: {name} {own}" + (f" ({refs} on the same seeds)" if refs else "")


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
            f"## Scheduling (`matbp/Scheduling-v0`), alpha = {r0['alpha']}, p = {p_text(r0['p'])}",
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
            f"## Consensus (`consensus_v0`) under {under}, alpha = {r0['alpha']}, p = {p_text(r0['p'])}",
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
