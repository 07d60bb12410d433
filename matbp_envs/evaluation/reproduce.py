"""``matbp reproduce``: the paper's Section VI figures, measured.

- fig1: average weighted AoI against N (C = 0.25 N, p = 0.2, T = 5000) for the relaxed policy (C not
  enforced) and MATB-P, with LB and other schedulers, plus the fitted decay of MATB-P's gap to LB.
  The paper does not state Fig. 1's types: we use the three Fig. 2 types in equal shares.
- fig2-capacity / fig2-erasure: N = 900, MATB-P + MFE, T = 500, box plots of the average cost per
  agent against alpha (p = 0.2) and against p (alpha = 0.45).
- heterogeneity (beyond the paper): links that differ by type, p = (0.2 - d, 0.2, 0.2 + d) for the
  paper's types A = 0.5, 1, 1.15, d from 0 to 0.2, at N = 96 and N = 900, C = N/4: each
  scheduler's gap to the lower bound (which is recomputed for every d) against d.

Every run is kept in the results store (``OUT/results.sqlite`` unless told otherwise) under its
full configuration and seed; each figure's CSV is an export of the runs it asks for, so a rerun,
after an interrupt or with other settings, computes exactly the runs the store lacks.
"""

from __future__ import annotations

import dataclasses
import io
import os
from dataclasses import dataclass

import numpy as np

from matbp_envs.core.backend import resolve_backend
from matbp_envs.evaluation.harness import run_config
from matbp_envs.evaluation.stats import summarise
from matbp_envs.evaluation.store import RunStore, atomic_write, write_csv
from matbp_envs.evaluation.sweep import STORE_NAME, Task, run_sweep
from matbp_envs.model import make_network, renamed_attribute, renamed_keyword
from matbp_envs.model.numerics import line_fit, log

__all__ = ["FIGURES", "reproduce", "ReproduceConfig", "fit_decay", "store_path", "het_links"]

FIG1_POLICIES = ("relaxed", "matbp", "whittle", "matbp-wc", "greedy-cost")
FIG1_FIELDS = ("n_agents", "capacity", "erasure", "policy", "seed", "mean_cost", "attempts_per_slot", "lower_bound")
FIG2_FIELDS = ("alpha", "erasure", "n_agents", "capacity", "scheduler", "controller", "seed", "mean_cost")
HET_POLICIES = ("matbp", "matbp-wc", "whittle", "greedy-cost")
HET_FIELDS = (
    "spread",
    "erasure",
    "n_agents",
    "capacity",
    "policy",
    "seed",
    "mean_cost",
    "attempts_per_slot",
    "lower_bound",
    "gap_to_lb",
)
HET_CENTRE = 0.2


@dataclass(frozen=True)
class ReproduceConfig:
    quick: bool = False
    seeds: int | None = None  # per point; default 10 (fig1) / 100 (fig2), quick: 3 / 8
    workers: int = 1
    parallel_backend: str = "loky"  # joblib's, for workers > 1
    progress: bool = True
    store: str | None = None  # the results store; default OUT/results.sqlite
    core: str | None = None  # the simulation core, "numba" or "numpy" (None: the default)

    def __post_init__(self):
        if self.seeds is not None and (not isinstance(self.seeds, int) or self.seeds < 2):
            raise ValueError(f"seeds must be an integer >= 2, got {self.seeds!r}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {self.workers!r}")
        if self.parallel_backend not in ("loky", "ray", "threading", "multiprocessing"):
            raise ValueError(
                f"parallel_backend must be loky, ray, threading or multiprocessing, got {self.parallel_backend!r}"
            )
        if self.core is not None:
            resolve_backend(self.core)


# the joblib backend's old name (before the simulation core was named core everywhere)
ReproduceConfig.__init__ = renamed_keyword("backend", "parallel_backend")(ReproduceConfig.__init__)
ReproduceConfig.backend = renamed_attribute("backend", "parallel_backend")


def _fig1_task(
    n_agents: int, policy: str, seeds: list[int], horizon: int, burn_in: int, core: str | None = None
) -> list[dict]:
    from matbp_envs.evaluation.harness import simulate_scheduling
    from matbp_envs.theory.relaxed import relaxed_solution

    net = make_network(n_agents, capacity_ratio=0.25, erasure_prob=0.2)
    runs = simulate_scheduling(net, policy, seeds, horizon, burn_in, core=core)
    lb = relaxed_solution(net).lower_bound
    return [
        dict(
            n_agents=n_agents,
            capacity=net.capacity,
            erasure=0.2,
            policy=policy,
            seed=int(s),
            mean_cost=float(c),
            attempts_per_slot=float(a),
            lower_bound=lb,
        )
        for s, c, a in zip(runs.seeds, runs.mean_cost, runs.attempts_per_slot)
    ]


def fit_decay(n: np.ndarray, gap: np.ndarray) -> dict:
    """Fit log(gap) against log(N) (polynomial) and against N (exponential); R^2 of each."""
    n, gap = np.asarray(n, float), np.asarray(gap, float)
    ok = gap > 0
    n, gap = n[ok], gap[ok]
    if n.size < 3:
        return {"points": int(n.size)}
    y = log(gap)
    out = {"points": int(n.size)}
    for name, x in (("polynomial", log(n)), ("exponential", n)):
        slope, intercept = line_fit(x, y)
        resid = y - (slope * x + intercept)
        out[name] = {"slope": float(slope), "r2": float(1 - resid.var() / y.var())}
    out["better"] = max(("polynomial", "exponential"), key=lambda k: out[k]["r2"])
    return out


def _config(figure: str, network, horizon: int, burn_in: int, scheduler: str, controller: str | None) -> dict:
    """Everything a run of ``figure`` depends on, but its seed."""
    return run_config(
        f"reproduce {figure}", network, horizon, burn_in, scheduler=scheduler, controller=controller, max_age=None
    )


def _export(tasks: list[Task], out_dir: str, name: str, fields, cfg: ReproduceConfig) -> list[dict]:
    """Run what the store lacks, then write ``name.csv``: the tasks' runs in task and seed order."""
    with RunStore(store_path(out_dir, cfg)) as store:
        per_task = run_sweep(tasks, store, cfg.workers, cfg.parallel_backend, cfg.progress, desc=name)
    rows = [r for rows in per_task for r in rows]
    write_csv(os.path.join(out_dir, f"{name}.csv"), fields, rows)
    return rows


def _fig1(out_dir: str, cfg: ReproduceConfig) -> str:
    grid = [5, 10, 20, 40] if cfg.quick else [5, 10, 15, 20, 30, 40, 50, 60, 70, 80, 90, 100]
    horizon, burn_in = (500, 100) if cfg.quick else (5000, 500)
    seeds = list(range(cfg.seeds or (3 if cfg.quick else 10)))
    tasks = [
        Task(
            _config("fig1", make_network(n, capacity_ratio=0.25, erasure_prob=0.2), horizon, burn_in, p, None),
            seeds,
            _fig1_task,
            dict(n_agents=n, policy=p, horizon=horizon, burn_in=burn_in, core=cfg.core),
        )
        for n in grid
        for p in FIG1_POLICIES
    ]
    rows = _export(tasks, out_dir, "fig1", FIG1_FIELDS, cfg)
    table = {}
    for r in rows:
        table.setdefault((r["n_agents"], r["policy"]), []).append(r["mean_cost"])
    bounds = {r["n_agents"]: r["lower_bound"] for r in rows}
    lines = [
        f"fig1: C = 0.25 N, p = 0.2, T = {horizon} (+{burn_in} burn-in), {len(seeds)} seeds; "
        "mean cost per agent and slot (95% CI)",
        f"{'N':>5} {'LB':>8} " + " ".join(f"{p:>18}" for p in FIG1_POLICIES),
    ]
    gaps = []
    for n in grid:
        cells = []
        for p in FIG1_POLICIES:
            s = summarise(table[(n, p)])
            cells.append(f"{s.mean:>9.3f} +/- {s.ci95:<5.3f}")
        gaps.append(summarise(table[(n, "matbp")]).mean - bounds[n])
        lines.append(f"{n:>5} {bounds[n]:>8.3f} " + " ".join(cells))
    fit = fit_decay(np.array(grid), np.array(gaps))
    if "better" in fit:
        lines.append(
            f"gap matbp - LB: log-log slope {fit['polynomial']['slope']:.3f} (R^2 {fit['polynomial']['r2']:.3f}); "
            f"exponential rate {fit['exponential']['slope']:.4f}/agent (R^2 {fit['exponential']['r2']:.3f}); "
            f"looks {fit['better']}"
        )
    _plot_fig1(out_dir, grid, table, bounds, gaps)
    return "\n".join(lines)


def _plot_fig1(out_dir, grid, table, bounds, gaps) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for p in FIG1_POLICIES:
        s = [summarise(table[(n, p)]) for n in grid]
        ax.errorbar(
            grid,
            [x.mean for x in s],
            yerr=[x.ci95 for x in s],
            capsize=3,
            marker="o",
            ms=3,
            label=p + (" (C not enforced)" if p == "relaxed" else ""),
        )
    ax.plot(grid, [bounds[n] for n in grid], "k--", label="lower bound")
    ax.set_xlabel("N")
    ax.set_ylabel("average weighted AoI per agent")
    ax.set_title("Fig. 1: C = 0.25 N, p = 0.2")
    ax.legend(fontsize=8)
    g = np.array(gaps)
    ok = g > 0
    ax2.loglog(np.array(grid)[ok], g[ok], "o-", label="matbp - LB")
    ax2.set_xlabel("N")
    ax2.set_ylabel("gap to the lower bound")
    ax2.set_title("MATB-P's gap, log-log")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, os.path.join(out_dir, "fig1.png"))
    plt.close(fig)


def _fig2_task(
    alpha: float, erasure: float, n_agents: int, seeds: list[int], horizon: int, core: str | None = None
) -> list[dict]:
    import warnings

    from matbp_envs.evaluation.harness import simulate_consensus
    from matbp_envs.theory.mfe import AssumptionWarning

    net = make_network(n_agents, capacity_ratio=alpha, erasure_prob=erasure)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)  # known to fail on this preset
        runs = simulate_consensus(net, "matbp", "mfe", seeds, horizon, core=core)
    return [
        dict(
            alpha=alpha,
            erasure=erasure,
            n_agents=n_agents,
            capacity=net.capacity,
            scheduler="matbp",
            controller="mfe",
            seed=int(s),
            mean_cost=float(c),
        )
        for s, c in zip(seeds, runs.mean_cost)
    ]


def _save(fig, path: str) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    atomic_write(path, buf.getvalue())


def _fig2(out_dir: str, cfg: ReproduceConfig, axis: str) -> str:
    if cfg.quick:
        n_agents, horizon, n_seeds = 90, 100, cfg.seeds or 8
        grid = [0.2, 0.45, 0.7] if axis == "alpha" else [0.0, 0.2, 0.4]
    else:
        n_agents, horizon, n_seeds = 900, 500, cfg.seeds or 100
        grid = (
            [round(a, 3) for a in np.linspace(0.1, 0.9, 9)]
            if axis == "alpha"
            else [round(p, 3) for p in np.linspace(0.0, 0.6, 9)]
        )
    seeds = list(range(n_seeds))
    name = "fig2-capacity" if axis == "alpha" else "fig2-erasure"
    points = [(a, 0.2) if axis == "alpha" else (0.45, a) for a in grid]
    tasks = [
        Task(
            _config(
                name, make_network(n_agents, capacity_ratio=float(a), erasure_prob=float(p)), horizon, 0, "matbp", "mfe"
            ),
            seeds,
            _fig2_task,
            dict(alpha=float(a), erasure=float(p), n_agents=n_agents, horizon=horizon, core=cfg.core),
        )
        for a, p in points
    ]
    rows = _export(tasks, out_dir, name, FIG2_FIELDS, cfg)
    by_point = {}
    for r in rows:
        by_point.setdefault((r["alpha"], r["erasure"]), []).append(r["mean_cost"])
    label = "alpha" if axis == "alpha" else "p"
    fixed = "p = 0.2" if axis == "alpha" else "alpha = 0.45"
    lines = [
        f"{name}: N = {n_agents}, {fixed}, T = {horizon}, {n_seeds} runs per point, MATB-P + MFE; "
        "average cost per agent and slot",
        f"{label:>6} {'median':>10} {'q25':>10} {'q75':>10} {'mean':>10} {'95% CI':>8}",
    ]
    data = []
    for (a, p), g in zip(points, grid):
        s = summarise(by_point[(float(a), float(p))])
        data.append(by_point[(float(a), float(p))])
        lines.append(f"{g:>6.3f} {s.median:>10.4f} {s.q25:>10.4f} {s.q75:>10.4f} {s.mean:>10.4f} {s.ci95:>8.4f}")
    _plot_box(os.path.join(out_dir, f"{name}.png"), grid, data, label, f"MATB-P + MFE, N = {n_agents}, {fixed}")
    return "\n".join(lines)


def _plot_box(path, grid, data, label, title) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.boxplot(data, medianprops={"color": "red"}, showfliers=True)
    ax.set_xticks(range(1, len(grid) + 1), [f"{g:g}" for g in grid])
    ax.set_xlabel(label)
    ax.set_ylabel("average cost per agent")
    ax.set_title(title)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def het_links(spread: float) -> tuple[float, float, float]:
    """p of the three paper types' links at spread d: (0.2 - d, 0.2, 0.2 + d), rounded to 1e-12."""
    return tuple(round(HET_CENTRE + k * spread, 12) for k in (-1, 0, 1))


def _het_network(n_agents: int, spread: float):
    return make_network(n_agents, capacity_ratio=0.25, erasure_prob=het_links(spread))


def _het_task(
    n_agents: int, spread: float, policy: str, seeds: list[int], horizon: int, burn_in: int, core: str | None = None
) -> list[dict]:
    from matbp_envs.evaluation.harness import simulate_scheduling
    from matbp_envs.theory.relaxed import relaxed_solution

    net = _het_network(n_agents, spread)
    runs = simulate_scheduling(net, policy, seeds, horizon, burn_in, core=core)
    lb = relaxed_solution(net).lower_bound
    return [
        dict(
            spread=spread,
            erasure="/".join(f"{q:g}" for q in net.erasure_probs),
            n_agents=n_agents,
            capacity=net.capacity,
            policy=policy,
            seed=int(s),
            mean_cost=float(c),
            attempts_per_slot=float(a),
            lower_bound=lb,
            gap_to_lb=100.0 * (float(c) - lb) / lb,
        )
        for s, c, a in zip(runs.seeds, runs.mean_cost, runs.attempts_per_slot)
    ]


def _heterogeneity(out_dir: str, cfg: ReproduceConfig) -> str:
    if cfg.quick:
        sizes, spreads, (horizon, burn_in), n_seeds = (24, 96), [0.0, 0.1, 0.2], (300, 50), cfg.seeds or 3
    else:
        sizes, spreads, (horizon, burn_in), n_seeds = (
            (96, 900),
            [0.0, 0.05, 0.1, 0.15, 0.2],
            (2000, 200),
            cfg.seeds or 20,
        )
    seeds = list(range(n_seeds))
    tasks = [
        Task(
            _config("heterogeneity", _het_network(n, d), horizon, burn_in, p, None),
            seeds,
            _het_task,
            dict(n_agents=n, spread=d, policy=p, horizon=horizon, burn_in=burn_in, core=cfg.core),
        )
        for n in sizes
        for d in spreads
        for p in HET_POLICIES
    ]
    rows = _export(tasks, out_dir, "heterogeneity", HET_FIELDS, cfg)
    gaps, bounds = {}, {}
    for r in rows:
        gaps.setdefault((r["n_agents"], r["spread"], r["policy"]), []).append(r["gap_to_lb"])
        bounds[(r["n_agents"], r["spread"])] = r["lower_bound"]
    lines = [
        f"heterogeneity: paper types, p = (0.2 - d, 0.2, 0.2 + d), C = N/4, T = {horizon} (+{burn_in} "
        f"burn-in), {n_seeds} seeds; gap to LB in % (95% CI)",
        f"{'N':>5} {'d':>5} {'LB':>9} " + " ".join(f"{p:>16}" for p in HET_POLICIES),
    ]
    for n in sizes:
        for d in spreads:
            cells = []
            for p in HET_POLICIES:
                st = summarise(gaps[(n, d, p)])
                cells.append(f"{st.mean:>7.2f} +/- {st.ci95:<5.2f}")
            lines.append(f"{n:>5} {d:>5.2f} {bounds[(n, d)]:>9.3f} " + " ".join(cells))
    _plot_heterogeneity(out_dir, sizes, spreads, gaps)
    return "\n".join(lines)


def _plot_heterogeneity(out_dir, sizes, spreads, gaps) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, axes = plt.subplots(1, len(sizes), figsize=(5.5 * len(sizes), 4), sharey=True)
    for ax, n in zip(np.atleast_1d(axes), sizes):
        for p in HET_POLICIES:
            st = [summarise(gaps[(n, d, p)]) for d in spreads]
            ax.errorbar(spreads, [x.mean for x in st], yerr=[x.ci95 for x in st], capsize=3, marker="o", ms=3, label=p)
        ax.axhline(0.0, color="k", ls="--", lw=0.8)
        ax.set_xlabel("spread d: p = (0.2 - d, 0.2, 0.2 + d)")
        ax.set_title(f"N = {n}, C = N/4")
        ax.legend(fontsize=8)
    np.atleast_1d(axes)[0].set_ylabel("gap to the lower bound (%)")
    fig.tight_layout()
    _save(fig, os.path.join(out_dir, "heterogeneity.png"))
    plt.close(fig)


FIGURES = {
    "fig1": _fig1,
    "fig2-capacity": lambda out, cfg: _fig2(out, cfg, "alpha"),
    "fig2-erasure": lambda out, cfg: _fig2(out, cfg, "erasure"),
    "heterogeneity": _heterogeneity,
}


def store_path(out_dir: str, cfg: ReproduceConfig = ReproduceConfig()) -> str:
    """The results store :func:`reproduce` keeps its runs in."""
    return cfg.store or os.path.join(out_dir, STORE_NAME)


def reproduce(name: str, out_dir: str, cfg: ReproduceConfig = ReproduceConfig()) -> str:
    """Run one figure (or ``all``) into ``out_dir``; returns the printed summary.

    Runs are kept in :func:`store_path`; the CSVs are exports of it, written whole or not at all.
    """
    names = list(FIGURES) if name == "all" else [name]
    for n in names:
        if n not in FIGURES:
            raise ValueError(f"unknown figure {n!r}; choose one of {sorted(FIGURES) + ['all']}")
    os.makedirs(out_dir, exist_ok=True)
    if cfg.core is None and not cfg.quick:  # many small Fig. 1 jobs: one choice for the sweep
        cfg = dataclasses.replace(cfg, core=resolve_backend(None))
    return "\n\n".join(FIGURES[n](out_dir, cfg) for n in names)
