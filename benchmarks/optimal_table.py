"""Where the reference and trained schedulers stand against the exact optimum at small N.

    python benchmarks/optimal_table.py [--seeds 16] [--horizon 2000] [--burn-in 200] [--no-rl]

For each small network (paper types, p = 0.2 unless a per-type p is given) it solves the optimum
OPT of the hard-capacity problem (:func:`matbp_envs.theory.optimal.optimal_solution`: RVI over the
ages reduced by the symmetry within a type) and prints its RVI bracket and the truncation bound
of its age cap (the optimum at the envs' cap is in [lower, upper + bound]). Then every policy's
simulated cost (the evaluation harness, the envs' cap, seeds 0..S-1) as a gap to OPT in percent
with its 95% half-width; the relaxed lower bound LB as a gap too (negative: LB <= OPT). The
'optimal' row is the shipped policy simulated: a gap near 0 checks the solver. The paired gap is
each policy's cost minus that of the optimal policy on the same seeds (the same channel draws),
in percent of OPT, with its paired 95% half-width: the optimal policy's cost is OPT up to the
truncation bound, so this estimates the gap to OPT with far less noise.

The trained rows are the committed agent-wise PPO models (docs/models, docs/rl.md), which run at
any N through ``sb3:PATH``; ``--no-rl`` leaves them out (no torch needed).
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

from matbp_envs.evaluation.harness import evaluate_scheduling
from matbp_envs.evaluation.stats import paired_gap
from matbp_envs.model import make_network
from matbp_envs.policies.schedulers import OptimalScheduler
from matbp_envs.theory.optimal import optimal_solution

HERE = os.path.dirname(os.path.abspath(__file__))
MODELS = os.path.join(HERE, os.pardir, "docs", "models")

# (label, make_network kwargs, solved cap M: None for the default)
NETWORKS = [
    ("N=3, C=1, p=0.2", dict(n_agents=3, capacity=1, erasure_prob=0.2), None),
    ("N=4, C=1, p=0.2", dict(n_agents=4, capacity=1, erasure_prob=0.2), None),
    ("N=4, C=1, p=(0.1,0.2,0.4)", dict(n_agents=4, capacity=1, erasure_prob=(0.1, 0.2, 0.4)), None),
    ("N=6, C=2, p=0.2", dict(n_agents=6, capacity=2, erasure_prob=0.2), 10),
]
REFERENCE = ["optimal", "whittle", "matbp", "matbp-wc", "greedy-age", "greedy-cost"]
# the agent-wise PPO schedulers (the -prior files are their imitation starts, not PPO)
RL = ["agentwise_N100", "agentwise_credit_N10", "agentwise_credit_N100"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--horizon", type=int, default=2000)
    ap.add_argument("--burn-in", type=int, default=200)
    ap.add_argument("--no-rl", action="store_true", help="leave out the trained models")
    args = ap.parse_args()
    start = time.perf_counter()
    policies = list(REFERENCE)
    if not args.no_rl:
        policies += [f"sb3:{os.path.normpath(os.path.join(MODELS, m))}.zip" for m in RL]
    for label, kwargs, cap in NETWORKS:
        net = make_network(**kwargs)
        t0 = time.perf_counter()
        sol = optimal_solution(net, max_age=cap)
        solve_s = time.perf_counter() - t0
        print(
            f"\n{label}: OPT = {sol.average_cost:.6f} per agent and slot, RVI bracket "
            f"[{sol.bounds[0]:.8f}, {sol.bounds[1]:.8f}], cap M = {sol.max_age} "
            f"(truncation bound {sol.truncation_bound:.2e} up to the envs' cap {sol.env_max_age}), "
            f"{sol.n_states} states, {sol.iterations} iterations, {solve_s:.1f} s"
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the models warn that they were trained at another N
            # the solved cap, not the name's default one (at N = 6 the default cap's chain is too large)
            schedulers = [OptimalScheduler(net, solution=sol), *policies[1:]]
            bound, rows = evaluate_scheduling(net, schedulers, range(args.seeds), args.horizon, args.burn_in)
        opt = sol.average_cost
        print(f"  {'policy':<24} {'cost':>10} {'OPT':>10} {'gap to OPT %':>16} {'paired gap %':>16}")
        print(f"  {'LB (relaxed)':<24} {bound:>10.4f} {opt:>10.4f} {100 * (bound - opt) / opt:>+9.2f}")
        own = rows[0].runs.mean_cost  # the optimal policy on the same seeds (the same channel draws)
        for policy, r in zip(policies, rows):
            name = os.path.basename(policy)[:-4] if policy.startswith("sb3:") else policy
            gap, half = r.cost.gap(opt)
            pgap, phalf = paired_gap(r.runs.mean_cost, own, scale=opt)
            print(
                f"  {name:<24} {r.cost.mean:>10.4f} {opt:>10.4f} {gap:>+9.2f} +- {half:<5.2f}"
                f" {pgap:>+9.2f} +- {phalf:.2f}"
            )
    print(
        f"\n{args.seeds} seeds x {args.horizon} slots after a burn-in of {args.burn_in}; "
        f"total {time.perf_counter() - start:.0f} s"
    )


if __name__ == "__main__":
    main()
