#!/usr/bin/env python
"""Evaluate reference schedulers on many seeds with the batched harness: mean cost per agent and
slot, its 95% confidence interval and the gap to the lower bound (LB).

    python examples/evaluate_schedulers.py
    python examples/evaluate_schedulers.py --n-agents 100 --capacity 25 --seeds 20 --horizon 5000

The harness runs every seed of a reference scheduler in one batched call and gives each run its
own random streams, so every policy sees the same channel draws (common random numbers).
``matbp evaluate`` is the same harness on the command line.
"""

from __future__ import annotations

import argparse

from matbp_envs import make_network
from matbp_envs.evaluation.harness import evaluate_scheduling


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-agents", type=int, default=20, help="N (default: %(default)s)")
    p.add_argument("--capacity", type=int, default=5, help="C, packets per slot (default: %(default)s)")
    p.add_argument("--erasure", default="0.2", help="p, or one p per type, comma-separated (default: %(default)s)")
    p.add_argument("--seeds", type=int, default=8, help="independent runs (default: %(default)s)")
    p.add_argument("--horizon", type=int, default=2000, help="slots averaged per run (default: %(default)s)")
    p.add_argument("--burn-in", type=int, default=200, help="slots discarded first (default: %(default)s)")
    p.add_argument(
        "--policies", default="whittle,greedy-cost,matbp,greedy-age", help="schedulers (default: %(default)s)"
    )
    args = p.parse_args(argv)

    erasure = [float(x) for x in args.erasure.split(",")]
    network = make_network(
        n_agents=args.n_agents, capacity=args.capacity, erasure_prob=erasure[0] if len(erasure) == 1 else erasure
    )
    lb, rows = evaluate_scheduling(
        network, args.policies.split(","), seeds=range(args.seeds), horizon=args.horizon, burn_in=args.burn_in
    )
    print(f"{network.describe()}; lower bound LB = {lb:.3f}")
    print(f"{'policy':<12} {'mean cost':>10} {'95% CI':>8} {'gap to LB':>10}")
    for row in rows:
        ci = f"{row.cost.ci95:.3f}" if row.cost.ci95 is not None else ""
        print(f"{row.policy:<12} {row.cost.mean:>10.3f} {ci:>8} {row.gap_to_bound:>+9.2f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
