"""Benchmarks of the consensus game: the PettingZoo step and the batched core.

    python benchmarks/bench_consensus.py [--runs 100] [--slots 200] [--all-schedulers]

Prints:
1. the median time of one ``consensus_v0`` ``step`` at N = 900 (dict building included; the
   action dict is built outside the timed call) - target <= 2 ms;
2. the core's throughput (agent-slots/s) at R = 100, N = 900 with MATB-P and a linear controller
   stand-in U = -K_1 Z - c_k (DARE gains), and with the MFE controller - target >= 30 M/s - and
   where the time of one slot goes (scheduler scores, SchedulingModel.step, the rest of the core);
3. the MFE controller's |U| and |Z| on the paper preset (N = 900, alpha = 0.45, p = 0.2, T = 500,
   100 runs), which justify the env's default bounds u_max and z_max.

Timings are the best of a few repeats (the machine may be shared).
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from matbp_envs.core.consensus import ConsensusModel
from matbp_envs.envs import consensus_v0
from matbp_envs.policies.controllers import make_controller
from matbp_envs.theory.mfe import lq_gains
from matbp_envs.model import make_network
from matbp_envs.policies.schedulers import SCHEDULERS, make_scheduler


class LinearStandIn:
    """U = -K_1(phi) Z - c_k with per-agent DARE gains (the MFE controller's cost, roughly)."""

    name = "linear"

    def __init__(self, network, horizon):
        self.k1 = np.repeat([lq_gains(t).K_1[0, 0] for t in network.types], network.counts)
        self.offset = np.linspace(-0.1, 0.1, horizon + 1)
        self._u = None

    def reset(self, n_runs):
        pass

    def control(self, z, age, k):
        u = np.multiply(z[..., 0], -self.k1)
        u -= self.offset[k]
        return u[..., None]


def paper_network(n_agents=900):
    return make_network(n_agents=n_agents, capacity_ratio=0.45, erasure_prob=0.2, preset="paper")


def bench_env_step(n_agents=900, steps=300, repeats=3):
    net = paper_network(n_agents)
    ctl = make_controller("mfe", net, 500)
    env = consensus_v0.parallel_env(network=net, horizon=500)
    best = np.inf
    for rep in range(repeats):
        obs, _ = env.reset(seed=rep)
        times = []
        for _ in range(steps):
            s = env.core_state
            U = ctl.control(s.Z, s.age, s.k)[0].astype(np.float32)
            actions = dict(zip(env.agents, U))
            t0 = time.perf_counter()
            env.step(actions)
            times.append(time.perf_counter() - t0)
        best = min(best, float(np.median(times)))
    return best


def bench_core(scheduler="matbp", controller="linear", runs=100, n_agents=900, slots=200, repeats=2):
    """Best-of-repeats agent-slots/s and the split of one slot (ms): scores, step, rest."""
    net = paper_network(n_agents)
    model = ConsensusModel(net, make_scheduler(scheduler, net))
    ctl = LinearStandIn(net, slots) if controller == "linear" else make_controller(controller, net, slots)
    inner = model.scheduling.step
    spent = [0.0]

    def timed_step(*a, **kw):  # SchedulingModel.step, timed from inside observe
        t0 = time.perf_counter()
        out = inner(*a, **kw)
        spent[0] += time.perf_counter() - t0
        return out

    model.scheduling.step = timed_step
    best = None
    for rep in range(repeats):
        state = model.reset(seeds=range(rep * runs, (rep + 1) * runs))
        ctl.reset(runs)
        t_scores = t_ctl = 0.0
        spent[0] = 0.0
        t_start, c_start = time.perf_counter(), time.process_time()
        for k in range(slots):
            t0 = time.perf_counter()
            scores = model.scores(state)
            t1 = time.perf_counter()
            model.observe(state, scores)
            t2 = time.perf_counter()
            U = ctl.control(state.Z, state.age, k)
            t3 = time.perf_counter()
            model.apply(state, U)
            t_scores += t1 - t0
            t_ctl += t3 - t2
        total = time.perf_counter() - t_start
        cpu = time.process_time() - c_start
        row = {"rate": runs * n_agents * slots / total, "slot_ms": 1e3 * total / slots,
               "rate_cpu": runs * n_agents * slots / cpu,
               "scores_ms": 1e3 * t_scores / slots, "sched_step_ms": 1e3 * spent[0] / slots,
               "control_ms": 1e3 * t_ctl / slots}
        row["core_ms"] = row["slot_ms"] - row["scores_ms"] - row["sched_step_ms"] - row["control_ms"]
        if best is None or row["rate"] > best["rate"]:
            best = row
    return best


def mfe_ranges(runs=100, horizon=500, n_agents=900, alpha=0.45, p=0.2):
    net = make_network(n_agents=n_agents, capacity_ratio=alpha, erasure_prob=p, preset="paper")
    model = ConsensusModel(net, make_scheduler("matbp", net))
    ctl = make_controller("mfe", net, horizon)
    state = model.reset(seeds=range(runs))
    u_abs, z_max, x_max = [], 0.0, 0.0
    for k in range(horizon):
        model.observe(state)
        U = ctl.control(state.Z, state.age, k)
        u_abs.append(np.abs(U).ravel().astype(np.float32))
        z_max = max(z_max, float(np.abs(state.Z).max()))
        x_max = max(x_max, float(np.abs(state.X).max()))
        model.apply(state, U)
    u = np.concatenate(u_abs)
    return {"u_median": float(np.median(u)), "u_p99": float(np.percentile(u, 99)),
            "u_p999": float(np.percentile(u, 99.9)), "u_max": float(u.max()),
            "above_u_max": float((u > consensus_v0.U_MAX).mean()),
            "z_absmax": z_max, "x_absmax": x_max}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--slots", type=int, default=200)
    ap.add_argument("--all-schedulers", action="store_true")
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", message="The contraction condition")  # expected on the paper preset

    step = bench_env_step()
    print(f"consensus_v0 step, N = 900: median {1e3 * step:.3f} ms (target <= 2 ms)")

    print(f"\ncore, R = {args.runs}, N = 900, {args.slots} slots (target >= 30 M agent-slots/s):")
    print("(M/s wall: best of 2 repeats; M/s CPU: per second of this process's CPU time, less "
          "sensitive to a shared machine; the split of a slot is wall ms)")
    print(f"{'scheduler':<12} {'controller':<10} {'M/s wall':>8} {'M/s CPU':>8} {'slot ms':>8} "
          f"{'scores':>7} {'sched.step':>10} {'control':>8} {'core rest':>9}")
    names = sorted(SCHEDULERS) if args.all_schedulers else ["matbp"]
    combos = [(s, "linear") for s in names] + [("matbp", "mfe")]
    for sched, ctl in combos:
        r = bench_core(sched, ctl, runs=args.runs, slots=args.slots)
        print(f"{sched:<12} {ctl:<10} {r['rate'] / 1e6:>8.1f} {r['rate_cpu'] / 1e6:>8.1f} {r['slot_ms']:>8.2f} "
              f"{r['scores_ms']:>7.2f} {r['sched_step_ms']:>10.2f} {r['control_ms']:>8.2f} "
              f"{r['core_ms']:>9.2f}")

    for alpha, p, runs in ((0.45, 0.2, 100), (0.1, 0.6, 50)):
        m = mfe_ranges(runs=runs, alpha=alpha, p=p)
        print(f"\nMFE controller, paper preset, N = 900, alpha = {alpha}, p = {p}, T = 500, {runs} runs:")
        print(f"|U| median {m['u_median']:.3f}, 99th pct {m['u_p99']:.3f}, 99.9th pct "
              f"{m['u_p999']:.3f}, max {m['u_max']:.4g}; fraction above the env's u_max = "
              f"{consensus_v0.U_MAX:g}: {m['above_u_max']:.2g}; max |Z| {m['z_absmax']:.4g}, "
              f"max |X| {m['x_absmax']:.4g} (env z_max = {consensus_v0.Z_MAX:g})")

if __name__ == "__main__":
    main()
