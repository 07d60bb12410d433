"""Speed of the consensus game: the PettingZoo step and the batched core, beside a numpy yardstick.

    python benchmarks/bench_consensus.py [--runs 100] [--slots 200] [--all-schedulers] [--split]

Paper preset, N = 900, alpha = 0.45, p = 0.2, MFE controller. Prints ``figure | yardstick | ratio``
(ratio = figure / yardstick) for:

1. the median time of one ``consensus_v0`` ``step`` (the env's dicts included; the action dict is
   built outside the timed call), beside one slot of a single run of the same game in the plain
   numpy loop of ``yardstick.py``;
2. the core's agent-slots/s over R runs driven slot by slot (``ConsensusModel.observe``, the
   controller, ``ConsensusModel.apply``), beside the yardstick's at the same R. ``--split`` adds
   where the time of one slot goes: the scheduler's scores, ``SchedulingModel.step``, the
   controller and the rest of the core.

Timings are the best of a few repeats.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import yardstick

from matbp_envs.core.consensus import ConsensusModel
from matbp_envs.envs import consensus_v0
from matbp_envs.model import make_network
from matbp_envs.policies.controllers import make_controller
from matbp_envs.policies.schedulers import SCHEDULERS, make_scheduler


def paper_network(n_agents=900):
    return make_network(n_agents=n_agents, capacity_ratio=0.45, erasure_prob=0.2, preset="paper")


def bench_env_step(n_agents=900, steps=300, repeats=3):
    """Best-of-repeats median seconds of one ``step``."""
    net = paper_network(n_agents)
    ctl = make_controller("mfe", net, 500)
    env = consensus_v0.parallel_env(network=net, horizon=500)
    best = np.inf
    for rep in range(repeats):
        env.reset(seed=rep)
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


def bench_core(scheduler="matbp", runs=100, n_agents=900, slots=200, repeats=2):
    """Best-of-repeats agent-slots/s and the split of one slot (ms): scores, step, control, rest."""
    net = paper_network(n_agents)
    model = ConsensusModel(net, make_scheduler(scheduler, net))
    ctl = make_controller("mfe", net, slots)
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
        t_start = time.perf_counter()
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
        row = {
            "rate": runs * n_agents * slots / total,
            "slot_ms": 1e3 * total / slots,
            "scores_ms": 1e3 * t_scores / slots,
            "sched_step_ms": 1e3 * spent[0] / slots,
            "control_ms": 1e3 * t_ctl / slots,
        }
        row["core_ms"] = row["slot_ms"] - row["scores_ms"] - row["sched_step_ms"] - row["control_ms"]
        if best is None or row["rate"] > best["rate"]:
            best = row
    return best


def best_yardstick(runs, slots, repeats, n_agents=900):
    """Best-of-repeats agent-slots/s of the yardstick game."""
    net = paper_network(n_agents)
    return max(yardstick.simulate(net, runs, slots, game=True, seed=s)[0] for s in range(repeats))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--slots", type=int, default=200)
    ap.add_argument("--all-schedulers", action="store_true", help="every scheduler, not only matbp")
    ap.add_argument("--split", action="store_true", help="where the time of one slot goes")
    args = ap.parse_args(argv)
    if min(args.runs, args.slots) < 1:
        ap.error("--runs and --slots must be >= 1")
    warnings.filterwarnings("ignore", message="The contraction condition")  # expected on the paper preset

    print(f"numpy {np.__version__}; paper preset, N = 900, alpha = 0.45, p = 0.2, MFE controller")
    step = bench_env_step()
    one_run = 900 / best_yardstick(1, 300, 3)  # seconds per slot of one run
    yardstick.header("consensus_v0 step, N = 900, ms; yardstick: one slot of one run in the numpy loop")
    yardstick.row("median step (dicts included)", 1e3 * step, 1e3 * one_run, ".3f")

    stick = best_yardstick(args.runs, args.slots, 2)
    yardstick.header(
        f"core, R = {args.runs}, N = 900, {args.slots} slots, MFE controller, M agent-slots/s "
        "(best of 2); yardstick: MATB-P + MFE in the numpy loop",
        "scheduler",
    )
    names = sorted(set(SCHEDULERS) - {"optimal"}) if args.all_schedulers else ["matbp"]
    rows = {}
    for sched in names:
        rows[sched] = r = bench_core(sched, runs=args.runs, slots=args.slots)
        yardstick.row(sched, 1e-6 * r["rate"], 1e-6 * stick)
    if args.split:
        print(
            f"\none slot, ms\n  {'scheduler':<12} {'slot':>6} {'scores':>7} {'sched.step':>10} {'control':>8} "
            f"{'core rest':>9}"
        )
        for sched, r in rows.items():
            print(
                f"  {sched:<12} {r['slot_ms']:>6.2f} {r['scores_ms']:>7.2f} {r['sched_step_ms']:>10.2f} "
                f"{r['control_ms']:>8.2f} {r['core_ms']:>9.2f}"
            )


if __name__ == "__main__":
    main()
