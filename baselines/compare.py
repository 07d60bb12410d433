#!/usr/bin/env python
"""RL agents against the reference policies on a fixed grid (CSV + Markdown + PNG).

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
core (``matbp_envs.evaluation.comparison``). The RL agents are trained here (each training script
runs in a subprocess, with its own progress bar on stderr) or loaded from an earlier output
directory (``--load DIR``: ``DIR/models/*.zip`` with their sidecars). Every evaluation run is
kept in ``OUT/results.sqlite`` under its full configuration (a trained model by the SHA-256 of
its files) and seed, so a run stopped by Ctrl-C, or repeated with more seeds, computes only the
runs the store lacks; ``results.csv`` is written from them. ``--plot-only`` redraws
``OUT/results.png`` from ``OUT/results.csv``.

    python baselines/compare.py --quick --out out/compare-quick
    python baselines/compare.py --out out/compare --scheduling-timesteps 1000000 \\
        --consensus-timesteps 6000000
    python baselines/compare.py --load out/compare --out out/compare-eval --seeds 20
    python baselines/compare.py --plot-only --out docs/baselines
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shlex
import subprocess
import sys
import time
import warnings
from pathlib import Path

from matbp_envs.cli.args import (
    MAX_SEEDS,
    MAX_SLOTS,
    TRAIN_SEED_MAX,
    Parser,
    check_output_dir,
    check_seed_range,
    check_slots,
    int_arg,
    require_modules,
    seed_arg,
)

ROOT = Path(__file__).resolve().parents[1]
SCHEDULING_NS = (10, 50)
SCHEDULING_ALPHA, SCHEDULING_P = 0.25, 0.2
CONSENSUS_N, CONSENSUS_ALPHA, CONSENSUS_P = 100, 0.45, 0.2
REFERENCE_SCHEDULERS = ("matbp", "matbp-wc", "whittle", "greedy-age", "greedy-cost", "random")
# (full, quick) defaults of the budget flags
DEFAULTS = {
    "seeds": (10, 3),
    "scheduling_timesteps": (1_000_000, 2048),
    "consensus_timesteps": (6_000_000, 51_200),
    "scheduling_horizon": (2000, 300),
    "scheduling_burn_in": (200, 50),
    "consensus_horizon": (500, 100),
}


def parse_args(argv=None) -> argparse.Namespace:
    p = Parser(
        prog="compare.py", description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--out", default="out/compare", help="output directory (results.csv/.md/.png, models/)")
    p.add_argument("--load", metavar="DIR", help="load the RL agents from DIR/models instead of training")
    p.add_argument("--plot-only", action="store_true", help="redraw OUT/results.png from OUT/results.csv")
    p.add_argument("--quick", action="store_true", help="tiny budgets, few seeds, short horizons")
    p.add_argument("--seeds", type=int_arg(2, MAX_SEEDS), help="evaluation runs per policy (default 10; quick 3)")
    p.add_argument("--seed", type=seed_arg(TRAIN_SEED_MAX), default=0, help="training seed")
    p.add_argument("--eval-seed", type=seed_arg(), default=20_000, help="first evaluation seed")
    p.add_argument(
        "--scheduling-timesteps",
        type=int_arg(1),
        help="PPO env steps per scheduling network (default 1000000; quick 2048)",
    )
    p.add_argument(
        "--consensus-timesteps",
        type=int_arg(1),
        help="PPO agent-steps on the consensus game (default 6000000; quick 51200)",
    )
    p.add_argument(
        "--scheduling-horizon",
        type=int_arg(1, MAX_SLOTS),
        help="evaluation slots per run after the burn-in (default 2000; quick 300)",
    )
    p.add_argument("--scheduling-burn-in", type=int_arg(0, MAX_SLOTS), help="(default 200; quick 50)")
    p.add_argument(
        "--consensus-horizon", type=int_arg(1, MAX_SLOTS), help="evaluation slots per run (default 500; quick 100)"
    )
    p.add_argument(
        "--scheduling-args", default="", help="extra flags for train/scheduling_ppo.py (one string, shell syntax)"
    )
    p.add_argument(
        "--consensus-args", default="", help="extra flags for train/consensus_ppo.py (one string, shell syntax)"
    )
    p.add_argument("--skip-scheduling", action="store_true", help="only the consensus row")
    p.add_argument("--skip-consensus", action="store_true", help="only the scheduling rows")
    p.add_argument("--no-plot", action="store_true", help="no PNG (matplotlib not needed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars in the training scripts")
    args = p.parse_args(argv)

    for name, (full, quick) in DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, quick if args.quick else full)
    if args.skip_scheduling and args.skip_consensus:
        p.error("--skip-scheduling and --skip-consensus leave nothing to do")
    if args.plot_only and args.no_plot:
        p.error("--plot-only and --no-plot leave nothing to do")
    if args.plot_only and not (Path(args.out) / "results.csv").is_file():
        p.error(f"--plot-only: no {Path(args.out) / 'results.csv'}")
    if args.load and not (Path(args.load) / "models").is_dir():
        p.error(f"--load {args.load}: no models/ directory there")
    if not args.no_plot and importlib.util.find_spec("matplotlib") is None:
        p.error("the PNG needs matplotlib (pip install 'matbp-envs[plot]') or pass --no-plot")
    try:
        check_seed_range(args.eval_seed, args.seeds, "--eval-seed", "--seeds")
        check_slots(args.scheduling_burn_in, args.scheduling_horizon, "--scheduling-burn-in", "--scheduling-horizon")
        check_output_dir(args.out, "--out")
    except ValueError as exc:
        p.error(str(exc))
    if not args.plot_only:
        require_modules(p, ("stable_baselines3", "torch", "supersuit"))
    return args


def run_script(cmd: list[str], log: Path) -> None:
    """Run a training script; its stdout goes to ``log`` (and is echoed), stderr (progress) passes."""
    import matbp_envs

    print("$ " + " ".join(shlex.quote(c) for c in cmd), flush=True)
    # the scripts import the package this script imported, not whichever is installed
    package = str(Path(matbp_envs.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [package, os.environ.get("PYTHONPATH")]))}
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env)
        try:
            for line in proc.stdout:
                fh.write(line)
                print("  " + line, end="", flush=True)
        except BaseException:  # Ctrl-C, SIGTERM: the training ends with this script
            proc.terminate()
            proc.wait()
            raise
        rc = proc.wait()
    if rc != 0:
        raise SystemExit(f"compare.py: error: {cmd[1]} exited with status {rc} (log: {log})")


def trained_model(args, name: str, script: str, flags: list[str], out: Path) -> Path:
    """``OUT/models/NAME.zip``: trained by ``train/SCRIPT`` with ``flags``, or taken from ``--load``."""
    if args.load:
        src = Path(args.load) / "models" / f"{name}.zip"
        if not src.is_file():
            raise SystemExit(f"compare.py: error: --load: no {src}")
        return src
    path = out / "models" / f"{name}.zip"
    cmd = [sys.executable, str(ROOT / "train" / script), *flags, "--seed", str(args.seed), "--out", str(path)]
    run_script(cmd + (["--no-progress"] if args.no_progress else []), out / "logs" / f"{name}.log")
    return path


def main(argv=None) -> int:
    args = parse_args(argv)
    from matbp_envs.cli.interrupt import run_interruptible
    from matbp_envs.evaluation.comparison import plot, read_csv
    from matbp_envs.evaluation.store import RunStore

    out = Path(args.out)
    if args.plot_only:
        plot(read_csv(out / "results.csv"), out / "results.png")
        print(f"wrote {out / 'results.png'}")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    store_path = out / "results.sqlite"
    try:
        store = RunStore(store_path)
    except ValueError as exc:
        raise SystemExit(f"compare.py: error: {exc}") from None
    resume = f"the finished evaluation runs are kept in {store_path}: run the same command again to resume"
    with store:
        return run_interruptible("compare.py", lambda: compare(args, argv, store), resume)


def compare(args, argv, store) -> int:
    """Train or load the agents, evaluate them with the references into ``store``, write the table."""
    from matbp_envs.evaluation.comparison import consensus_rows, markdown, plot, scheduling_rows, write_csv
    from matbp_envs.evaluation.harness import policy_key
    from matbp_envs.evaluation.store import atomic_write
    from matbp_envs.integrations.artifacts import read_artifact
    from matbp_envs.integrations.sb3_controller import load_sb3_controller
    from matbp_envs.integrations.sb3_scheduler import load_sb3_scheduler
    from matbp_envs.model import make_network

    out = Path(args.out)
    (out / "models").mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.eval_seed, args.eval_seed + args.seeds))
    t0 = time.perf_counter()
    rows: list[dict] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # AssumptionWarning of the MFE (documented)
        for n in () if args.skip_scheduling else SCHEDULING_NS:
            flags = [
                "--n-agents",
                str(n),
                "--capacity-ratio",
                str(SCHEDULING_ALPHA),
                "--erasure",
                str(SCHEDULING_P),
                "--total-timesteps",
                str(args.scheduling_timesteps),
                "--eval-seeds",
                "1",
                "--eval-horizon",
                "100",
                "--eval-burn-in",
                "0",
                "--eval-policies",
                "",
            ]
            if args.quick:
                flags += ["--num-envs", "4", "--n-steps", "128", "--batch-size", "256", "--n-epochs", "4"]
            model = trained_model(
                args, f"scheduling_N{n}", "scheduling_ppo.py", flags + shlex.split(args.scheduling_args), out
            )
            net = make_network(n_agents=n, capacity_ratio=SCHEDULING_ALPHA, erasure_prob=SCHEDULING_P)
            ppo = load_sb3_scheduler(model, net)
            ppo.name = "ppo"
            ppo.store_key = policy_key(f"sb3:{model}")
            t1 = time.perf_counter()
            rows += scheduling_rows(
                net,
                SCHEDULING_ALPHA,
                [ppo, *REFERENCE_SCHEDULERS],
                seeds,
                args.scheduling_horizon,
                args.scheduling_burn_in,
                training={"ppo": read_artifact(model, "scheduling").get("training", {})},
                store=store,
            )
            print(
                f"scheduling N = {n}: evaluated {len(REFERENCE_SCHEDULERS) + 1} policies on {len(seeds)} "
                f"seeds in {time.perf_counter() - t1:.1f} s; LB = {rows[-1]['mean_cost']:.5g}",
                flush=True,
            )
        if not args.skip_consensus:
            flags = [
                "--n-agents",
                str(CONSENSUS_N),
                "--capacity-ratio",
                str(CONSENSUS_ALPHA),
                "--erasure",
                str(CONSENSUS_P),
                "--total-timesteps",
                str(args.consensus_timesteps),
                "--eval-seeds",
                "0",
            ]
            if args.quick:
                flags += ["--num-envs", "2", "--n-steps", "32", "--horizon", "50"]
            model = trained_model(
                args, f"consensus_N{CONSENSUS_N}", "consensus_ppo.py", flags + shlex.split(args.consensus_args), out
            )
            net = make_network(n_agents=CONSENSUS_N, capacity_ratio=CONSENSUS_ALPHA, erasure_prob=CONSENSUS_P)
            ppo = load_sb3_controller(model, net, args.consensus_horizon)
            ppo.name = "ppo"
            ppo.store_key = policy_key(f"sb3:{model}")
            t1 = time.perf_counter()
            rows += consensus_rows(
                net,
                CONSENSUS_ALPHA,
                ppo,
                "matbp",
                seeds,
                args.consensus_horizon,
                training={"ppo": read_artifact(model, "consensus").get("training", {})},
                store=store,
            )
            print(
                f"consensus N = {CONSENSUS_N}: evaluated 3 controllers on {len(seeds)} seeds in "
                f"{time.perf_counter() - t1:.1f} s",
                flush=True,
            )

    write_csv(rows, out / "results.csv")
    command = "python baselines/compare.py " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    md = markdown(rows, "quick" if args.quick else "full", command.strip(), loaded_from=args.load)
    atomic_write(out / "results.md", md)
    if not args.no_plot:
        plot(rows, out / "results.png")
    print()
    print(md)
    print(
        f"wrote {out / 'results.csv'}, {out / 'results.md'}"
        + ("" if args.no_plot else f", {out / 'results.png'}")
        + f" in {time.perf_counter() - t0:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
