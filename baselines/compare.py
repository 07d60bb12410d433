#!/usr/bin/env python
"""The trained RL agents of ``docs/models`` against the reference policies (CSV + Markdown + PNG).

Grid:

* scheduling (``matbp/Scheduling-v0``) at N in {10, 100, 900, 10,000}, C = round(0.25 N),
  p = 0.2: the agent-wise PPO policies (each one set of weights at every N: ``agentwise-ppo``
  trained at N = 100, ``agentwise-ppo-N10`` at N = 10) beside the prior they started from, the
  flat PPO policy at its training N, ``whittle``, ``greedy-cost``, ``matbp-wc``, ``matbp``,
  ``greedy-age`` and the lower bound LB; the gap to LB with its 95% CI, the agent-slots at the
  AoI cap, and each policy's paired gap to its prior (same seeds);
* consensus (``consensus_v0``) at N in {100, 900}, alpha = 0.45, p = 0.2, under MATB-P: the
  parameter-shared PPO controllers (each trained at one N, evaluated at both; ``from-N100``:
  trained at N = 900 starting from the N = 100 controller), the MFE
  controller and the zero controller;
* the training throughput of every model (env steps/s and agent-steps/s, from its sidecar).

Every policy of one network runs on the same seeds (common random numbers) on the batched core
(``matbp_envs.evaluation.comparison``). The models are read from ``--models`` (``NAME.zip`` with
its sidecar ``NAME.json``, as the training scripts save them); a model that is absent is left
out with a note. Every evaluation run is kept in ``OUT/results.sqlite`` under its configuration
(a model by the SHA-256 of its files) and seed, so a run stopped by Ctrl-C, or repeated with more
seeds, computes only the runs the store lacks. ``--plot-only`` redraws ``OUT/results.png`` from
``OUT/results.csv``.

    python baselines/compare.py                      # docs/baselines, a few minutes
    python baselines/compare.py --quick --out out/compare-quick
    python baselines/compare.py --plot-only --out docs/baselines
"""

from __future__ import annotations

import argparse
import importlib.util
import shlex
import sys
import time
import warnings
from pathlib import Path

from matbp_envs.cli.args import (
    MAX_SEEDS,
    MAX_SLOTS,
    Parser,
    check_output_dir,
    check_seed_range,
    check_slots,
    int_arg,
    int_list_arg,
    require_modules,
    seed_arg,
)

SCHEDULING_ALPHA, SCHEDULING_P = 0.25, 0.2
CONSENSUS_ALPHA, CONSENSUS_P = 0.45, 0.2
REFERENCE_SCHEDULERS = ("whittle", "greedy-cost", "matbp-wc", "matbp", "greedy-age")
# (table name, model file in --models, the name of its prior in this table or None)
SCHEDULING_MODELS = (
    ("agentwise-ppo", "agentwise_credit_N100", "agentwise-prior"),
    ("agentwise-prior", "agentwise_credit_N100-prior", None),
    ("agentwise-ppo-N10", "agentwise_credit_N10", "agentwise-prior-N10"),
    ("agentwise-prior-N10", "agentwise_credit_N10-prior", None),
    ("flat-ppo", "flat_N10", None),
)
CONSENSUS_MODELS = (
    ("ppo-N100", "consensus_N100"),
    ("ppo-N900", "consensus_N900"),
    ("ppo-N900-from-N100", "consensus_N900_from_N100"),
)
# (full, quick) defaults of the budget flags
DEFAULTS = {
    "n_agents": ([10, 100, 900, 10_000], [10, 100]),
    "seeds": (16, 2),
    "horizon": (2000, 200),
    "burn_in": (200, 50),
    "large_seeds": (8, 2),
    "large_horizon": (500, 100),
    "consensus_n_agents": ([100, 900], [100]),
    "consensus_seeds": (16, 2),
    "consensus_horizon": (500, 50),
}
LARGE_N = 5000  # networks from this size are evaluated with --large-seeds x --large-horizon


def parse_args(argv=None) -> argparse.Namespace:
    p = Parser(
        prog="compare.py", description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--out", default="docs/baselines", help="output directory (results.csv/.md/.png, training.csv)")
    p.add_argument("--models", default="docs/models", help="directory of the trained models")
    p.add_argument("--plot-only", action="store_true", help="redraw OUT/results.png from OUT/results.csv")
    p.add_argument("--quick", action="store_true", help="N = 10 and 100, few seeds, short horizons")
    p.add_argument("--n-agents", type=int_list_arg(2), help="scheduling N (default 10,100,900,10000; quick 10,100)")
    p.add_argument("--seeds", type=int_arg(2, MAX_SEEDS), help="scheduling runs per policy (default 16; quick 2)")
    p.add_argument("--eval-seed", type=seed_arg(), default=10_000, help="first evaluation seed")
    p.add_argument("--horizon", type=int_arg(1, MAX_SLOTS), help="scheduling slots per run after the burn-in")
    p.add_argument("--burn-in", type=int_arg(0, MAX_SLOTS), help="scheduling slots discarded first")
    p.add_argument("--large-seeds", type=int_arg(2, MAX_SEEDS), help=f"runs per policy from N = {LARGE_N}")
    p.add_argument("--large-horizon", type=int_arg(1, MAX_SLOTS), help=f"slots per run from N = {LARGE_N}")
    p.add_argument("--consensus-n-agents", type=int_list_arg(2), help="consensus N (default 100,900; quick 100)")
    p.add_argument("--consensus-seeds", type=int_arg(2, MAX_SEEDS), help="consensus runs (default 16; quick 2)")
    p.add_argument("--consensus-horizon", type=int_arg(1, MAX_SLOTS), help="consensus slots per run")
    p.add_argument("--skip-scheduling", action="store_true", help="only the consensus rows")
    p.add_argument("--skip-consensus", action="store_true", help="only the scheduling rows")
    p.add_argument("--no-plot", action="store_true", help="no PNG (matplotlib not needed)")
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
    if not args.plot_only and not Path(args.models).is_dir():
        p.error(f"--models {args.models}: not a directory")
    if not args.no_plot and importlib.util.find_spec("matplotlib") is None:
        p.error("the PNG needs matplotlib (pip install 'matbp-envs[plot]') or pass --no-plot")
    try:
        for seeds in (args.seeds, args.large_seeds, args.consensus_seeds):
            check_seed_range(args.eval_seed, seeds, "--eval-seed", "--seeds")
        check_slots(args.burn_in, args.horizon, "--burn-in", "--horizon")
        check_output_dir(args.out, "--out")
    except ValueError as exc:
        p.error(str(exc))
    if not args.plot_only:
        require_modules(p, ("stable_baselines3", "torch"))
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from matbp_envs.cli.interrupt import run_interruptible
    from matbp_envs.evaluation.figures import plot
    from matbp_envs.evaluation.records import read_csv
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


def _model(args, file: str) -> Path | None:
    path = Path(args.models) / f"{file}.zip"
    return path if path.is_file() and path.with_suffix(".json").is_file() else None


def compare(args, argv, store) -> int:
    """Load the agents, evaluate them with the references into ``store``, write the tables."""
    import torch

    from matbp_envs.evaluation.comparison import consensus_rows, scheduling_rows
    from matbp_envs.evaluation.figures import plot
    from matbp_envs.evaluation.harness import policy_key
    from matbp_envs.evaluation.records import TRAINING_COLUMNS, training_row, write_csv
    from matbp_envs.evaluation.store import atomic_write
    from matbp_envs.evaluation.store import write_csv as export_csv
    from matbp_envs.evaluation.tables import markdown
    from matbp_envs.integrations.artifacts import read_artifact
    from matbp_envs.integrations.sb3_controller import load_sb3_controller
    from matbp_envs.integrations.sb3_scheduler import load_sb3_scheduler
    from matbp_envs.model import make_network

    torch.set_num_threads(1)  # the policies' forward passes: one thread on a shared machine
    out = Path(args.out)
    t0 = time.perf_counter()
    rows: list[dict] = []
    notes: list[str] = []
    training: list[dict] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # other-network and MFE assumption warnings (documented)
        models = [] if args.skip_scheduling else [(n, _model(args, f), prior) for n, f, prior in SCHEDULING_MODELS]
        for name, path, _ in models:
            if path is None:
                notes.append(f"scheduling model {name} not found in {args.models}: left out")
            else:
                training.append(training_row(name, path.name, read_artifact(path, "scheduling")))
        for n in () if args.skip_scheduling else args.n_agents:
            net = make_network(n_agents=n, capacity_ratio=SCHEDULING_ALPHA, erasure_prob=SCHEDULING_P)
            large = n >= LARGE_N
            seeds = list(range(args.eval_seed, args.eval_seed + (args.large_seeds if large else args.seeds)))
            horizon = args.large_horizon if large else args.horizon
            policies, trained, paired = [], {}, {}
            for name, path, prior in models:
                if path is None:
                    continue
                try:
                    policy = load_sb3_scheduler(path, net)
                except ValueError:  # a flat MLP reads its training N only
                    continue
                policy.name, policy.store_key = name, policy_key(f"sb3:{path}")
                policies.append(policy)
                trained[name] = read_artifact(path, "scheduling").get("training", {})
                if prior is not None:
                    paired[name] = prior
            t1 = time.perf_counter()
            rows += scheduling_rows(
                net,
                SCHEDULING_ALPHA,
                [*policies, *REFERENCE_SCHEDULERS],
                seeds,
                horizon,
                args.burn_in,
                training=trained,
                store=store,
                paired_to={
                    k: v for k, v in paired.items() if v in {p.name for p in policies} | set(REFERENCE_SCHEDULERS)
                },
            )
            print(
                f"scheduling N = {n}: {len(policies) + len(REFERENCE_SCHEDULERS)} policies, {len(seeds)} seeds x "
                f"{horizon} slots in {time.perf_counter() - t1:.1f} s",
                flush=True,
            )
        controllers = [] if args.skip_consensus else [(n, _model(args, f)) for n, f in CONSENSUS_MODELS]
        for name, path in controllers:
            if path is None:
                notes.append(f"consensus model {name} not found in {args.models}: left out")
            else:
                training.append(training_row(name, path.name, read_artifact(path, "consensus")))
        for n in () if args.skip_consensus else args.consensus_n_agents:
            net = make_network(n_agents=n, capacity_ratio=CONSENSUS_ALPHA, erasure_prob=CONSENSUS_P)
            seeds = list(range(args.eval_seed, args.eval_seed + args.consensus_seeds))
            t1 = time.perf_counter()
            first = True
            for name, path in controllers:
                if path is None:
                    continue
                ctrl = load_sb3_controller(path, net, args.consensus_horizon)
                ctrl.name, ctrl.store_key = name, policy_key(f"sb3:{path}")
                got = consensus_rows(
                    net,
                    CONSENSUS_ALPHA,
                    ctrl,
                    "matbp",
                    seeds,
                    args.consensus_horizon,
                    training={name: read_artifact(path, "consensus").get("training", {})},
                    store=store,
                )
                rows += got if first else got[:1]  # the references once per N
                first = False
            print(f"consensus N = {n}: {len(seeds)} seeds in {time.perf_counter() - t1:.1f} s", flush=True)

    write_csv(out / "results.csv", rows)
    export_csv(out / "training.csv", TRAINING_COLUMNS, training)
    command = "python baselines/compare.py " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    md = markdown(rows, "quick" if args.quick else "full", command.strip(), training=training, notes=notes)
    atomic_write(out / "results.md", md)
    if not args.no_plot:
        plot(rows, out / "results.png")
    print()
    print(md)
    print(
        f"wrote {out / 'results.csv'}, {out / 'training.csv'}, {out / 'results.md'}"
        + ("" if args.no_plot else f", {out / 'results.png'}")
        + f" in {time.perf_counter() - t0:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
