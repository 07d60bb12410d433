"""Throughput of the batched core: agent-slots per second in one process, beside a numpy yardstick.

    python benchmarks/bench_harness.py [--runs 100] [--n-agents 900] [--slots 100] [--all-schedulers]
                                       [--python-loop] [--core numba|numpy]

For the scheduling problem and the consensus game (MFE controller), at alpha = 0.45, p = 0.2, prints
the core's agent-slots/s (``simulate_scheduling`` and ``simulate_consensus`` of
``matbp_envs.evaluation.harness``) beside the yardstick's, measured in the same run
(``yardstick.py``: the same point as a plain batched numpy loop, MATB-P), and the ratio figure /
yardstick; then the mean cost per agent and slot of both under MATB-P, equal up to Monte Carlo
noise since they simulate the same point. ``--all-schedulers`` times every scheduler, not only
``matbp`` and ``whittle``; ``--python-loop`` adds MATB-P at N = 100 beside a per-agent Python loop
of one run. Rates are the best of ``--repeats`` timings; ``--core`` picks the simulation core (default:
the package's default; ``bench_cores.py`` sets both cores side by side).
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import numpy as np
import yardstick

from matbp_envs.evaluation.harness import simulate_consensus, simulate_scheduling
from matbp_envs.model import make_network
from matbp_envs.policies.schedulers import SCHEDULERS
from matbp_envs.theory.aoi import cost
from matbp_envs.theory.mfe import AssumptionWarning
from matbp_envs.theory.relaxed import relaxed_solution


def best_rate(fn, agent_slots: int, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return agent_slots / best


def python_loop_matbp(network, slots: int, seed: int = 0) -> float:
    """MATB-P on one run, one agent at a time in Python; returns the total AoI cost."""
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


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--n-agents", type=int, default=900)
    parser.add_argument("--slots", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=2, help="timings per figure (the best is printed)")
    parser.add_argument("--all-schedulers", action="store_true", help="every scheduler, not only matbp and whittle")
    parser.add_argument("--python-loop", action="store_true", help="also a per-agent Python loop (N = 100, one run)")
    parser.add_argument("--core", choices=("numba", "numpy"), default=None, help="the simulation core")
    args = parser.parse_args(argv)
    if min(args.runs, args.n_agents, args.slots, args.repeats) < 1:
        parser.error("--runs, --n-agents, --slots and --repeats must be >= 1")
    warnings.simplefilter("ignore", AssumptionWarning)  # the paper preset breaks the contraction condition
    net = make_network(args.n_agents, capacity_ratio=0.45, erasure_prob=0.2)
    seeds = list(range(args.runs))
    work = args.runs * args.n_agents * args.slots
    names = [n for n in SCHEDULERS if n != "optimal"] if args.all_schedulers else ["matbp", "whittle"]
    print(
        f"numpy {np.__version__}, {os.cpu_count()} cores, core {args.core or 'default'}; R = {args.runs} runs x "
        f"N = {args.n_agents} agents x {args.slots} slots, alpha = 0.45, p = 0.2; best of {args.repeats}"
    )

    M = 1e-6
    titles = {
        False: "scheduling problem, M agent-slots/s; yardstick: MATB-P in the numpy loop",
        True: "consensus game, MFE controller, M agent-slots/s; yardstick: MATB-P + MFE in the numpy loop",
    }
    for game, title in titles.items():

        def core(name, game=game):
            if game:
                return simulate_consensus(net, name, "mfe", seeds, args.slots, core=args.core)
            return simulate_scheduling(net, name, seeds, args.slots, core=args.core)

        sticks = [yardstick.simulate(net, args.runs, args.slots, game=game, seed=s) for s in range(args.repeats)]
        stick = max(r for r, _ in sticks)
        yardstick.header(title, "scheduler")
        for name in names:
            yardstick.row(name, M * best_rate(lambda name=name: core(name), work, args.repeats), M * stick)
        yardstick.row("mean cost under MATB-P", float(core("matbp").mean_cost.mean()), sticks[0][1], ".3f")

    if args.python_loop:
        small, slots = make_network(100, capacity=25, erasure_prob=0.2), 2000
        loop = M * best_rate(lambda: python_loop_matbp(small, slots), small.n_agents * slots, 1)
        yardstick.header("MATB-P, N = 100, M agent-slots/s; yardstick: a per-agent Python loop, one run")
        one = best_rate(lambda: simulate_scheduling(small, "matbp", [0], slots), small.n_agents * slots, args.repeats)
        yardstick.row("core, one run", M * one, loop, ".2f")
        batched = best_rate(
            lambda: simulate_scheduling(small, "matbp", list(range(100)), slots // 10),
            100 * small.n_agents * (slots // 10),
            args.repeats,
        )
        yardstick.row("core, 100 runs batched", M * batched, loop, ".2f")


if __name__ == "__main__":
    main()
