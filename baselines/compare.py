#!/usr/bin/env python
"""RL agents against the reference policies on the fixed grid of issue 5 (CSV + Markdown + PNG).

Grid:

* scheduling (``matbp/Scheduling-v0``) at N in {10, 50}, alpha = 0.25, p = 0.2: PPO
  (``train/scheduling_ppo.py``, loaded with ``load_sb3_scheduler``), ``matbp``, ``matbp-wc``,
  ``whittle``, ``greedy-age``, ``greedy-cost``, ``random`` and the lower bound LB; cost per agent
  and slot with its 95% CI and the gap to LB;
* consensus (``consensus_v0``) at N = 100, alpha = 0.45, p = 0.2, all under MATB-P: the
  parameter-shared PPO controller (``train/consensus_ppo.py``, loaded with
  ``load_sb3_controller``), the MFE controller and the zero controller; cost per agent and slot
  and the gap to the MFE.

Every policy of a problem is evaluated on the same seeds (common random numbers) on the batched
core (``evaluate_scheduling``, ``simulate_consensus``). The RL agents are trained here (each
training script runs in a subprocess, with its own progress bar on stderr) or loaded from an
earlier output directory (``--load DIR``: ``DIR/models/*.zip`` with their sidecars).

    python baselines/compare.py --quick --out out/compare-quick          # end to end in < 2 min
    python baselines/compare.py --out out/compare --scheduling-timesteps 1000000 \\
        --consensus-timesteps 6000000
    python baselines/compare.py --load out/compare --out out/compare-eval --seeds 20
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import shlex
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from matbp_envs.cli.args import Parser, int_arg

ROOT = Path(__file__).resolve().parents[1]
SCHEDULING_NS = (10, 50)
SCHEDULING_ALPHA, SCHEDULING_P = 0.25, 0.2
CONSENSUS_N, CONSENSUS_ALPHA, CONSENSUS_P = 100, 0.45, 0.2
REFERENCE_SCHEDULERS = ("matbp", "matbp-wc", "whittle", "greedy-age", "greedy-cost", "random")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="compare.py", description=__doc__.split("\n\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", default="out/compare", help="output directory (results.csv/.md/.png, models/)")
    p.add_argument("--load", metavar="DIR", help="load the RL agents from DIR/models instead of training")
    p.add_argument("--quick", action="store_true",
                   help="tiny budgets, few seeds, short horizons: end to end in under 2 minutes")
    p.add_argument("--seeds", type=int_arg(2), help="evaluation runs per policy (default 10; quick 3)")
    p.add_argument("--seed", type=int_arg(0), default=0, help="training seed")
    p.add_argument("--eval-seed", type=int_arg(0), default=20_000, help="first evaluation seed")
    p.add_argument("--scheduling-timesteps", type=int_arg(1),
                   help="PPO env steps per scheduling network (default 1000000; quick 2048)")
    p.add_argument("--consensus-timesteps", type=int_arg(1),
                   help="PPO agent-steps on the consensus game (default 6000000; quick 51200)")
    p.add_argument("--scheduling-horizon", type=int_arg(1),
                   help="evaluation slots per run after the burn-in (default 2000; quick 300)")
    p.add_argument("--scheduling-burn-in", type=int_arg(0), help="(default 200; quick 50)")
    p.add_argument("--consensus-horizon", type=int_arg(1), help="evaluation slots per run (default 500; quick 100)")
    p.add_argument("--scheduling-args", default="",
                   help="extra flags for train/scheduling_ppo.py (one string, shell syntax)")
    p.add_argument("--consensus-args", default="",
                   help="extra flags for train/consensus_ppo.py (one string, shell syntax)")
    p.add_argument("--skip-scheduling", action="store_true", help="only the consensus row")
    p.add_argument("--skip-consensus", action="store_true", help="only the scheduling rows")
    p.add_argument("--no-plot", action="store_true", help="no PNG (matplotlib not needed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars in the training scripts")
    return p


def _defaults(args) -> None:
    q = args.quick
    for name, full, quick in (("seeds", 10, 3), ("scheduling_timesteps", 1_000_000, 2048),
                              ("consensus_timesteps", 6_000_000, 51_200),
                              ("scheduling_horizon", 2000, 300), ("scheduling_burn_in", 200, 50),
                              ("consensus_horizon", 500, 100)):
        if getattr(args, name) is None:
            setattr(args, name, quick if q else full)


def _run(cmd: list[str], log: Path) -> float:
    """Run a training script; its stdout goes to ``log`` (and is echoed), stderr (progress) passes."""
    print("$ " + " ".join(shlex.quote(c) for c in cmd), flush=True)
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT)
        for line in proc.stdout:
            fh.write(line)
            print("  " + line, end="", flush=True)
        rc = proc.wait()
    if rc != 0:
        raise SystemExit(f"compare.py: error: {cmd[1]} exited with status {rc} (log: {log})")
    return time.perf_counter() - t0


def _training_info(model: Path) -> dict:
    side = model.with_suffix(".json")
    try:
        return json.loads(side.read_text()).get("training", {})
    except (OSError, json.JSONDecodeError):
        return {}


def scheduling_model(args, n: int, models: Path, logs: Path) -> Path:
    path = models / f"scheduling_N{n}.zip"
    if args.load:
        src = Path(args.load) / "models" / path.name
        if not src.is_file():
            raise SystemExit(f"compare.py: error: --load: no {src}")
        return src
    cmd = [sys.executable, str(ROOT / "train" / "scheduling_ppo.py"), "--n-agents", str(n),
           "--capacity-ratio", str(SCHEDULING_ALPHA), "--erasure", str(SCHEDULING_P),
           "--seed", str(args.seed), "--total-timesteps", str(args.scheduling_timesteps),
           "--out", str(path), "--eval-seeds", "1", "--eval-horizon", "100", "--eval-burn-in", "0",
           "--eval-policies", ""]
    if args.quick:
        cmd += ["--num-envs", "4", "--n-steps", "128", "--batch-size", "256", "--n-epochs", "4"]
    if args.no_progress:
        cmd.append("--no-progress")
    cmd += shlex.split(args.scheduling_args)
    _run(cmd, logs / f"scheduling_N{n}.log")
    return path


def consensus_model(args, models: Path, logs: Path) -> Path:
    path = models / f"consensus_N{CONSENSUS_N}.zip"
    if args.load:
        src = Path(args.load) / "models" / path.name
        if not src.is_file():
            raise SystemExit(f"compare.py: error: --load: no {src}")
        return src
    cmd = [sys.executable, str(ROOT / "train" / "consensus_ppo.py"), "--n-agents", str(CONSENSUS_N),
           "--capacity-ratio", str(CONSENSUS_ALPHA), "--erasure", str(CONSENSUS_P),
           "--seed", str(args.seed), "--total-timesteps", str(args.consensus_timesteps),
           "--out", str(path), "--eval-seeds", "0"]
    if args.quick:
        cmd += ["--num-vec-envs", "2", "--n-steps", "32", "--horizon", "50"]
    if args.no_progress:
        cmd.append("--no-progress")
    cmd += shlex.split(args.consensus_args)
    _run(cmd, logs / f"consensus_N{CONSENSUS_N}.log")
    return path


def evaluate_scheduling_grid(args, models: Path, logs: Path) -> list[dict]:
    from matbp_envs.evaluation.harness import evaluate_scheduling
    from matbp_envs.integrations.sb3_scheduler import load_sb3_scheduler
    from matbp_envs.model import make_network

    rows = []
    seeds = list(range(args.eval_seed, args.eval_seed + args.seeds))
    for n in SCHEDULING_NS:
        net = make_network(n_agents=n, capacity_ratio=SCHEDULING_ALPHA, erasure_prob=SCHEDULING_P)
        model = scheduling_model(args, n, models, logs)
        rl = load_sb3_scheduler(model, net)
        rl.name = "ppo"
        t0 = time.perf_counter()
        bound, results = evaluate_scheduling(net, [rl, *REFERENCE_SCHEDULERS], seeds,
                                             args.scheduling_horizon, args.scheduling_burn_in)
        info = _training_info(model)
        print(f"scheduling N = {n}: evaluated {len(results)} policies on {len(seeds)} seeds in "
              f"{time.perf_counter() - t0:.1f} s; LB = {bound:.5g}", flush=True)
        base = {"problem": "scheduling", "n_agents": n, "capacity": net.capacity,
                "alpha": SCHEDULING_ALPHA, "p": SCHEDULING_P, "n_runs": len(seeds),
                "horizon": args.scheduling_horizon, "burn_in": args.scheduling_burn_in}
        for r in results:
            rows.append({**base, "policy": r.policy, "mean_cost": r.cost.mean, "ci95": r.cost.ci95,
                         "gap_to_lb": r.gap_to_bound, "gap_to_mfe": None,
                         "attempts_per_slot": r.attempts_per_slot, "feasible": r.feasible,
                         "train_timesteps": info.get("num_timesteps") if r.policy == "ppo" else None,
                         "train_seconds": info.get("wall_seconds") if r.policy == "ppo" else None})
        rows.append({**base, "policy": "LB", "mean_cost": bound, "ci95": None, "gap_to_lb": 0.0,
                     "gap_to_mfe": None, "attempts_per_slot": float(net.capacity), "feasible": True,
                     "train_timesteps": None, "train_seconds": None})
    return rows


def evaluate_consensus_grid(args, models: Path, logs: Path) -> list[dict]:
    from matbp_envs.integrations.sb3_controller import load_sb3_controller
    from matbp_envs.model import make_network

    spec = importlib.util.spec_from_file_location("consensus_ppo", ROOT / "train" / "consensus_ppo.py")
    cppo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cppo)
    net = make_network(n_agents=CONSENSUS_N, capacity_ratio=CONSENSUS_ALPHA, erasure_prob=CONSENSUS_P)
    model = consensus_model(args, models, logs)
    controller = load_sb3_controller(model, net, args.consensus_horizon)
    controller.name = "ppo"
    seeds = list(range(args.eval_seed, args.eval_seed + args.seeds))
    t0 = time.perf_counter()
    results = cppo.evaluate(net, controller, "matbp", seeds, args.consensus_horizon)
    print(f"consensus N = {CONSENSUS_N}: evaluated {len(results)} controllers on {len(seeds)} seeds in "
          f"{time.perf_counter() - t0:.1f} s", flush=True)
    info = _training_info(model)
    rows = []
    for r in results:
        rows.append({"problem": "consensus (MATB-P)", "n_agents": CONSENSUS_N, "capacity": net.capacity,
                     "alpha": CONSENSUS_ALPHA, "p": CONSENSUS_P, "n_runs": len(seeds),
                     "horizon": args.consensus_horizon, "burn_in": 0, "policy": r["controller"],
                     "mean_cost": r["mean_cost"], "ci95": r["ci95"], "gap_to_lb": None,
                     "gap_to_mfe": r["gap_to_mfe"], "attempts_per_slot": r["attempts_per_slot"],
                     "feasible": True,
                     "train_timesteps": info.get("num_timesteps") if r["controller"] == "ppo" else None,
                     "train_seconds": info.get("wall_seconds") if r["controller"] == "ppo" else None})
    return rows


COLUMNS = ("problem", "n_agents", "capacity", "alpha", "p", "policy", "mean_cost", "ci95", "gap_to_lb",
           "gap_to_mfe", "attempts_per_slot", "feasible", "n_runs", "horizon", "burn_in",
           "train_timesteps", "train_seconds")


def _num(x, spec=".5g"):
    if x is None:
        return ""
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(x)
    return format(float(x), spec)


def _pct(x):
    if x is None:
        return ""
    return f"{x:.1f}%" if abs(x) < 1e5 else f"{x:.2e}%"


def write_csv(rows, path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS})


def _trained(rows, unit: str, args) -> str:
    """'trained for T unit (S s)' per network, from the models' sidecars."""
    parts = []
    for r in rows:
        if r["policy"] == "ppo":
            t = "?" if r["train_timesteps"] is None else f"{r['train_timesteps']:,}"
            sec = "" if r["train_seconds"] is None else f", {r['train_seconds']:.0f} s"
            parts.append(f"{t} {unit}{sec}" + (f" at N = {r['n_agents']}" if r["problem"] == "scheduling" else ""))
    src = f"loaded from {args.load}, " if args.load else ""
    return f"{src}trained for " + "; ".join(parts) if parts else "not evaluated"


def markdown(rows, args) -> str:
    lines = [f"# RL agents vs reference policies ({'quick' if args.quick else 'full'} run)", "",
             "Cost per agent and slot, mean over runs with the 95% CI half-width; every policy of a "
             "table on the same seeds (common random numbers).", ""]
    sched = [r for r in rows if r["problem"] == "scheduling"]
    if sched:
        r0 = sched[0]
        lines += [f"## Scheduling (`matbp/Scheduling-v0`), alpha = {SCHEDULING_ALPHA}, p = {SCHEDULING_P}",
                  "", f"{r0['n_runs']} runs x {r0['horizon']} slots after {r0['burn_in']} burn-in; PPO "
                  f"{_trained(sched, 'env steps', args)}.", ""]
        lines += ["| N | C | policy | mean cost | 95% CI | gap to LB | attempts/slot |",
                  "|---|---|---|---|---|---|---|"]
        for r in sched:
            note = "" if r["feasible"] else " (C not enforced)"
            lines.append(f"| {r['n_agents']} | {r['capacity']} | {r['policy']}{note} | {_num(r['mean_cost'])} | "
                         f"{_num(r['ci95'], '.3g')} | {_pct(r['gap_to_lb'])} | {_num(r['attempts_per_slot'], '.3f')} |")
        lines.append("")
    cons = [r for r in rows if r["problem"].startswith("consensus")]
    if cons:
        r0 = cons[0]
        lines += [f"## Consensus (`consensus_v0`) under MATB-P, N = {CONSENSUS_N}, alpha = {CONSENSUS_ALPHA}, "
                  f"p = {CONSENSUS_P}", "", f"{r0['n_runs']} runs x {r0['horizon']} slots; PPO (parameter "
                  f"sharing) {_trained(cons, 'agent-steps', args)}.", "",
                  "| controller | mean cost | 95% CI | gap to MFE |", "|---|---|---|---|"]
        for r in cons:
            lines.append(f"| {r['policy']} | {_num(r['mean_cost'])} | {_num(r['ci95'], '.3g')} | "
                         f"{_pct(r['gap_to_mfe'])} |")
        lines.append("")
    lines.append(f"Command: `python baselines/compare.py {' '.join(shlex.quote(a) for a in sys.argv[1:])}`")
    return "\n".join(lines) + "\n"


def plot(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sched = [r for r in rows if r["problem"] == "scheduling"]
    cons = [r for r in rows if r["problem"].startswith("consensus")]
    panels = [p for p in (sched, cons) if p]
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4.2), squeeze=False)
    ax_iter = iter(axes[0])
    if sched:
        ax = next(ax_iter)
        policies = list(dict.fromkeys(r["policy"] for r in sched))
        width = 0.8 / len(SCHEDULING_NS)
        for j, n in enumerate(SCHEDULING_NS):
            by = {r["policy"]: r for r in sched if r["n_agents"] == n}
            x = np.arange(len(policies)) + (j - (len(SCHEDULING_NS) - 1) / 2) * width
            vals = [by[p]["mean_cost"] / by["LB"]["mean_cost"] if p in by else np.nan for p in policies]
            err = [(by[p]["ci95"] or 0.0) / by["LB"]["mean_cost"] if p in by else 0.0 for p in policies]
            ax.bar(x, vals, width, yerr=err, capsize=2, label=f"N = {n}")
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.set_xticks(np.arange(len(policies)), policies, rotation=30, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.set_ylabel("cost / LB")
        ax.set_title(f"scheduling, alpha = {SCHEDULING_ALPHA}, p = {SCHEDULING_P}", fontsize=10)
        ax.legend(fontsize=8)
    if cons:
        ax = next(ax_iter)
        names = [r["policy"] for r in cons]
        vals = [r["mean_cost"] for r in cons]
        ax.bar(names, vals, yerr=[r["ci95"] or 0.0 for r in cons], capsize=3,
               color=["C2" if n == "ppo" else "C0" if n == "mfe" else "C7" for n in names])
        ax.set_yscale("log")
        ax.set_ylabel("cost per agent and slot")
        ax.set_title(f"consensus under MATB-P, N = {CONSENSUS_N}, alpha = {CONSENSUS_ALPHA}, "
                     f"p = {CONSENSUS_P}", fontsize=10)
        for i, r in enumerate(cons):
            if r["gap_to_mfe"] is not None and r["policy"] != "mfe":
                ax.annotate(_pct(r["gap_to_mfe"]), (i, r["mean_cost"]), ha="center", va="bottom", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _defaults(args)
    if args.skip_scheduling and args.skip_consensus:
        parser.error("--skip-scheduling and --skip-consensus leave nothing to do")
    if args.load and not (Path(args.load) / "models").is_dir():
        parser.error(f"--load {args.load}: no models/ directory there")
    if not args.no_plot and importlib.util.find_spec("matplotlib") is None:
        parser.error("the PNG needs matplotlib (pip install 'matbp-envs[plot]') or pass --no-plot")
    for mod in ("stable_baselines3", "torch", "supersuit"):
        if importlib.util.find_spec(mod) is None:
            parser.error(f"{mod} is not installed: pip install torch==2.13.0 && pip install 'matbp-envs[train]'")
    out = Path(args.out)
    models, logs = out / "models", out / "logs"
    models.mkdir(parents=True, exist_ok=True)
    logs.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows: list[dict] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # AssumptionWarning of the MFE (documented)
        if not args.skip_scheduling:
            rows += evaluate_scheduling_grid(args, models, logs)
        if not args.skip_consensus:
            rows += evaluate_consensus_grid(args, models, logs)
    write_csv(rows, out / "results.csv")
    md = markdown(rows, args)
    (out / "results.md").write_text(md)
    if not args.no_plot:
        plot(rows, out / "results.png")
    print()
    print(md)
    print(f"wrote {out / 'results.csv'}, {out / 'results.md'}" + ("" if args.no_plot else f", {out / 'results.png'}")
          + f" in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
