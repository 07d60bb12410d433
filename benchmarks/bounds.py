"""What the MFE controller asks of the consensus game's bounds: |U|, |Z| and slot costs, and U clipped.

    python benchmarks/bounds.py [--n-agents 900] [--capacity-ratio 0.45] [--erasure 0.2]
                                [--horizon 500] [--runs 100] [--clip 40 60]

Runs MATB-P and the MFE controller on the paper preset through the batched core and prints, over
every agent-slot, overall and per type: the median, 99th and 99.9th percentiles and the maximum of
|U| (with the share above the env's default ``u_max``), of |Z| (the decoder's estimate, with the
maximum of |X|) and of the slot cost. For each ``--clip`` c it then runs the same seeds with U
clipped to +-c and prints the mean cost per agent and slot beside the unclipped one.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

from matbp_envs.core.consensus import ConsensusModel
from matbp_envs.envs.consensus_v0 import U_MAX
from matbp_envs.model import make_network
from matbp_envs.policies.controllers import make_controller
from matbp_envs.policies.schedulers import make_scheduler

QUANTILES = (50, 99, 99.9)


class Clipped:
    """The controller's U clipped to +-bound (what an action scale of ``bound`` allows)."""

    def __init__(self, controller, bound: float):
        self.controller, self.bound = controller, bound

    def reset(self, n_runs: int) -> None:
        self.controller.reset(n_runs)

    def control(self, z, age, k):
        return np.clip(self.controller.control(z, age, k), -self.bound, self.bound)


def record(model, controller, seeds, horizon):
    """|U|, |Z| and slot costs of every slot, float32 (T, R, N), and the largest |X|."""
    state = model.reset(seeds=seeds)
    controller.reset(state.n_runs)
    shape = (horizon, state.n_runs, model.n_agents)
    u, z, cost = (np.empty(shape, np.float32) for _ in range(3))
    x_max = 0.0
    for k in range(horizon):
        model.observe(state)
        U = controller.control(state.Z, state.age, k)
        u[k], z[k] = np.abs(U[..., 0]), np.abs(state.Z[..., 0])
        x_max = max(x_max, float(np.abs(state.X).max()))
        cost[k] = model.apply(state, U)
    return u, z, cost, x_max


def summary(label: str, values: np.ndarray) -> str:
    q = np.percentile(values, QUANTILES)
    return f"  {label:<9} " + " ".join(f"{v:>10.4g}" for v in q) + f" {values.max():>10.4g}"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n-agents", type=int, default=900)
    ap.add_argument("--capacity-ratio", type=float, default=0.45)
    ap.add_argument("--erasure", type=float, default=0.2)
    ap.add_argument("--horizon", type=int, default=500)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--clip", type=float, nargs="*", default=[], help="bounds c to clip U to +-c")
    args = ap.parse_args(argv)
    if min(args.horizon, args.runs) < 1:
        ap.error("--horizon and --runs must be >= 1")
    if any(not c > 0 for c in args.clip):
        ap.error(f"--clip bounds must be > 0, got {args.clip}")
    warnings.filterwarnings("ignore", message="The contraction condition")  # expected on the paper preset

    net = make_network(args.n_agents, capacity_ratio=args.capacity_ratio, erasure_prob=args.erasure, preset="paper")
    model = ConsensusModel(net, make_scheduler("matbp", net))
    ctl = make_controller("mfe", net, args.horizon)
    seeds = list(range(args.runs))
    u, z, cost, x_max = record(model, ctl, seeds, args.horizon)
    print(
        f"MATB-P + MFE, paper preset, N = {net.n_agents}, C = {net.capacity}, p = {net.erasure_prob}, "
        f"T = {args.horizon}, {args.runs} runs ({u.size:,} agent-slots)"
    )
    for name, values in (("|U|", u), ("|Z|", z), ("slot cost", cost)):
        print(f"\n{name}\n  {'type':<9} " + " ".join(f"{f'p{q:g}':>10}" for q in QUANTILES) + f" {'max':>10}")
        print(summary("all", values))
        for t, sl in zip(net.types, model.type_slices):
            print(summary(t.label, values[..., sl]))
    print(f"\nshare of |U| above the env's u_max = {U_MAX:g}: {np.mean(u > U_MAX):.3g}; largest |X|: {x_max:.4g}")

    if args.clip:
        base = model.rollout(ctl, args.horizon, seeds).mean_cost.mean()
        print(f"\nmean cost per agent and slot, same seeds: U unclipped {base:.6g}")
        for c in args.clip:
            clipped = model.rollout(Clipped(ctl, c), args.horizon, seeds).mean_cost.mean()
            print(f"  U clipped to +-{c:g}: {clipped:.6g} ({100 * (clipped / base - 1):+.3g}%)")


if __name__ == "__main__":
    main()
