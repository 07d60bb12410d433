"""The comparison figure: gap to LB (scheduling) and to the MFE controller (consensus)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from matbp_envs.evaluation.records import p_text

__all__ = ["DIVERGED_GAP", "plot"]

# A policy this far (in percent) above its yardstick has diverged: the figure names it, no bar.
DIVERGED_GAP = 1000.0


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
        ax.set_title(f"scheduling, alpha = {r0['alpha']}, p = {p_text(r0['p'])}", fontsize=10)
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
        ax.set_title(f"{r0['problem']}, N = {ns},\nalpha = {r0['alpha']}, p = {p_text(r0['p'])}", fontsize=10)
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
