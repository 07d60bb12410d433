"""Throughput of the batched core (issue 4): agent-slots per second, one process.

    python benchmarks/bench_harness.py [--runs 100 --n-agents 900 --slots 200]

Prints agent-slots/s for every scheduler on the scheduling problem and for MATB-P + MFE (and the
other schedulers with the MFE controller) on the consensus game, then the speed-up of the batched
scheduling step over a straightforward per-agent Python loop of the same slot on a small case.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import numpy as np

from matbp_envs.evaluation.harness import simulate_consensus, simulate_scheduling
from matbp_envs.theory.mfe import AssumptionWarning
from matbp_envs.model import make_network
from matbp_envs.theory.aoi import cost
from matbp_envs.theory.relaxed import relaxed_solution
from matbp_envs.policies.schedulers import SCHEDULERS


def rate(fn, agent_slots: int, repeat: int = 3) -> float:
    best = min(_timed(fn) for _ in range(repeat))
    return agent_slots / best


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def python_loop_matbp(network, slots: int, seed: int = 0) -> float:
    """MATB-P on one run, one agent at a time in Python (the baseline the core is compared with)."""
    sol = relaxed_solution(network)
    rng = np.random.default_rng(seed)
    types = network.type_index.tolist()
    kappa = [int(sol.thresholds[t]) for t in types]
    eta = [float(sol.boundary_prob[t]) for t in types]
    cost_table = [cost(t, np.arange(801)).tolist() for t in network.types]
    age = [0] * network.n_agents
    total = 0.0
    for _ in range(slots):
        requests = []
        for i in range(network.n_agents):
            total += cost_table[types[i]][age[i]]
            if age[i] > kappa[i] or (age[i] == kappa[i] and rng.random() < eta[i]):
                requests.append(i)
        if len(requests) > network.capacity:
            requests.sort(key=lambda i: (age[i], rng.random()), reverse=True)
            requests = requests[: network.capacity]
        sent = set(requests)
        for i in range(network.n_agents):
            if i in sent and rng.random() >= network.erasure_prob:
                age[i] = 0
            else:
                age[i] = min(age[i] + 1, 800)
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--n-agents", type=int, default=900)
    parser.add_argument("--slots", type=int, default=200)
    args = parser.parse_args()
    if min(args.runs, args.n_agents, args.slots) < 1:
        parser.error("--runs, --n-agents and --slots must be >= 1")
    warnings.simplefilter("ignore", AssumptionWarning)
    net = make_network(args.n_agents, capacity_ratio=0.45, erasure_prob=0.2)
    seeds = list(range(args.runs))
    work = args.runs * args.n_agents * args.slots
    print(f"numpy {np.__version__}, {os.cpu_count()} cores (one used); R = {args.runs} runs x "
          f"N = {args.n_agents} agents x {args.slots} slots, alpha = 0.45, p = 0.2")
    print("scheduling problem (agent-slots/s):")
    for name in SCHEDULERS:
        r = rate(lambda: simulate_scheduling(net, name, seeds, args.slots), work)
        print(f"  {name:>12}  {r / 1e6:7.1f} M")
    print("consensus game, MFE controller (agent-slots/s; target >= 30 M for matbp):")
    for name in ("matbp", "whittle", "greedy-age", "relaxed"):
        r = rate(lambda: simulate_consensus(net, name, "mfe", seeds, args.slots), work)
        print(f"  {name:>12}  {r / 1e6:7.1f} M")
    r = rate(lambda: simulate_consensus(net, "matbp", "zero", seeds, args.slots), work)
    print(f"  {'matbp+zero':>12}  {r / 1e6:7.1f} M")
    small = make_network(100, capacity=25, erasure_prob=0.2)
    slots = 2000
    loop = rate(lambda: python_loop_matbp(small, slots), small.n_agents * slots, repeat=1)
    core = rate(lambda: simulate_scheduling(small, "matbp", [0], slots), small.n_agents * slots)
    core_batched = rate(lambda: simulate_scheduling(small, "matbp", list(range(100)), slots // 10),
                        100 * small.n_agents * (slots // 10))
    print(f"per-agent Python loop, MATB-P, N = 100, one run: {loop / 1e6:.2f} M agent-slots/s; "
          f"core, one run: {core / 1e6:.2f} M ({core / loop:.0f}x); core, 100 runs batched: "
          f"{core_batched / 1e6:.1f} M ({core_batched / loop:.0f}x)")


if __name__ == "__main__":
    main()
