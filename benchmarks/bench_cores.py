"""The two simulation cores side by side: compiled (numba), numpy reference, numpy yardstick.

    python benchmarks/bench_cores.py [--runs 100] [--slots 500] [--skip reproduce,million,...]
                                     [--compile-time]

Every figure is measured in this run, next to the numpy reference core (``core="numpy"``)
and the plain batched numpy loop of ``yardstick.py`` (MATB-P; for the game also the MFE control),
so that a loaded machine depresses all three alike. First it prints the CPU (model name, numpy's
x86-64 level X86_V2/V3/V4, the CPU numba compiles for: the host's, or ``NUMBA_CPU_NAME``) and the
load average; under the rollouts' rows, the compiled core's wall and CPU time and its threads.

- ``fig2``: one Fig. 2 point (N = 900, alpha = 0.45, p = 0.2, MATB-P + MFE) through
  ``simulate_consensus``, M agent-slots/s;
- ``scheduling``: MATB-P and Whittle through ``simulate_scheduling`` (same R, N, T), M agent-slots/s;
- ``reproduce``: ``matbp reproduce all`` at full size, seconds (the yardstick: its loop over the
  same points and seeds, MATB-P for every policy, timed once per N and once for a Fig. 2 point,
  scaled by the number of policies and points);
- ``million``: the harness at N = 10^6 agents x R = 10 runs (scheduling, then the game): ms per
  slot and peak resident memory, each in a fresh process;
- ``env``: ``matbp/Scheduling-v0`` through ``gym.make`` at N = 100, C = 25, a constant action with
  40 requests, steps/s (the yardstick: slots/s of one run in the numpy loop).

``--compile-time`` measures the first call of every kernel with an empty ``NUMBA_CACHE_DIR``,
then a second process that loads them from that cache.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np
import yardstick

from matbp_envs.model import make_network
from matbp_envs.theory.mfe import AssumptionWarning

HERE = os.path.dirname(os.path.abspath(__file__))
SECTIONS = ("fig2", "scheduling", "reproduce", "million", "env")


def header(title: str, unit: str) -> None:
    print(f"\n{title}")
    print(f"  {unit:<36} {'compiled':>10} {'numpy':>10} {'yardstick':>10} | compiled/numpy  compiled/yardstick")


def row(label: str, fast: float, ref: float, stick: float, higher_is_better: bool = True, fmt: str = ",.1f") -> None:
    def ratio(a, b):
        return a / b if higher_is_better else b / a

    print(
        f"  {label:<36} {fast:>10{fmt}} {ref:>10{fmt}} {stick:>10{fmt}} | "
        f"{ratio(fast, ref):>13.2f}x {ratio(fast, stick):>17.2f}x"
    )


def best_seconds(fn, repeats: int) -> float:
    return best_timing(fn, repeats)[0]


def best_timing(fn, repeats: int) -> tuple[float, float]:
    """(wall, CPU) seconds of the fastest of ``repeats`` calls (CPU: every thread of the process)."""
    best = (np.inf, np.inf)
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        if wall < best[0]:
            best = (wall, cpu)
    return best


def compiled_note(wall: float, cpu: float) -> None:
    """The compiled core's wall and CPU time and the threads its last rollout ran on."""
    from matbp_envs.core import kernels

    last = kernels.rollout_threads()
    gain = last.get("gain")
    measured = f", measured gain of threads {gain:.2f}x" if gain is not None else ""
    print(
        f"  {'':<36} compiled: wall {wall:.3f} s, CPU {cpu:.3f} s ({cpu / wall:.2f} cores), "
        f"{last.get('threads', 1)} thread(s){measured}"
    )


def cpu_level() -> str:
    """The CPU: model name, numpy's x86-64 level and the CPU numba compiles for."""
    import llvmlite.binding as ll
    import numba

    model = "unknown CPU"
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_features__ as features
    levels = [lv for lv in ("X86_V4", "X86_V3", "X86_V2") if features.get(lv)]
    level = levels[0] if levels else "below X86_V2"
    target = numba.config.CPU_NAME or ll.get_host_cpu_name()
    source = "NUMBA_CPU_NAME" if numba.config.CPU_NAME else "host"
    return f"{model}, numpy level {level} (AVX-512F: {bool(features.get('AVX512F'))}), numba target CPU {target} ({source})"


def fig2_point(runs: int, slots: int, repeats: int) -> None:
    from matbp_envs.evaluation.harness import simulate_consensus
    from matbp_envs.policies.controllers import make_controller
    from matbp_envs.policies.schedulers import make_scheduler

    net = make_network(900, capacity_ratio=0.45, erasure_prob=0.2)
    sched, ctl = make_scheduler("matbp", net), make_controller("mfe", net, slots)
    work = runs * net.n_agents * slots
    timing = {
        b: best_timing(lambda b=b: simulate_consensus(net, sched, ctl, range(runs), slots, core=b), repeats)
        for b in ("numba", "numpy")
    }
    threads = timing["numba"]
    stick = max(yardstick.simulate(net, runs, slots, game=True, seed=s)[0] for s in range(repeats))
    header(f"Fig. 2 point: R = {runs}, N = 900, T = {slots}, MATB-P + MFE (best of {repeats})", "M agent-slots/s")
    row("simulate_consensus", 1e-6 * work / threads[0], 1e-6 * work / timing["numpy"][0], 1e-6 * stick)
    compiled_note(*threads)


def scheduling(runs: int, slots: int, repeats: int) -> None:
    from matbp_envs.evaluation.harness import simulate_scheduling
    from matbp_envs.policies.schedulers import make_scheduler

    net = make_network(900, capacity_ratio=0.45, erasure_prob=0.2)
    work = runs * net.n_agents * slots
    stick = max(yardstick.simulate(net, runs, slots, seed=s)[0] for s in range(repeats))
    header(
        f"scheduling: R = {runs}, N = 900, T = {slots}, alpha = 0.45, p = 0.2 (best of {repeats}; yardstick: MATB-P)",
        "M agent-slots/s",
    )
    for name in ("matbp", "whittle"):
        sched = make_scheduler(name, net)
        timing = {
            b: best_timing(lambda b=b, s=sched: simulate_scheduling(net, s, range(runs), slots, core=b), repeats)
            for b in ("numba", "numpy")
        }
        compiled = timing["numba"]
        row(name, 1e-6 * work / compiled[0], 1e-6 * work / timing["numpy"][0], 1e-6 * stick)
        compiled_note(*compiled)


def reproduce_all() -> None:
    from matbp_envs.evaluation.reproduce import ReproduceConfig, reproduce

    seconds = {}
    for core in ("numba", "numpy"):
        with tempfile.TemporaryDirectory() as out:
            t = time.perf_counter()
            reproduce("all", out, ReproduceConfig(progress=False, core=core))
            seconds[core] = time.perf_counter() - t
    # the yardstick over the same points: Fig. 1 (10 seeds, 5000 + 500 slots, 5 policies per N),
    # then one Fig. 2 point (100 seeds, 500 slots) for each of the 18
    stick = 0.0
    for n in (5, 10, 15, 20, 30, 40, 50, 60, 70, 80, 90, 100):
        t = time.perf_counter()
        yardstick.simulate(make_network(n, capacity_ratio=0.25, erasure_prob=0.2), 10, 5500)
        stick += 5 * (time.perf_counter() - t)
    t = time.perf_counter()
    yardstick.simulate(make_network(900, capacity_ratio=0.45, erasure_prob=0.2), 100, 500, game=True)
    stick += 18 * (time.perf_counter() - t)
    # heterogeneity: N = 96 and 900, 20 seeds, 2000 + 200 slots, 4 policies x 5 spreads of the
    # links (the yardstick's one p: the same work)
    for n in (96, 900):
        t = time.perf_counter()
        yardstick.simulate(make_network(n, capacity_ratio=0.25, erasure_prob=0.2), 20, 2200)
        stick += 20 * (time.perf_counter() - t)
    header("matbp reproduce all, full size (one worker)", "seconds")
    row("every figure", seconds["numba"], seconds["numpy"], stick, higher_is_better=False)


ONE_MILLION = """
import json, resource, sys, time, warnings
warnings.simplefilter("ignore")
from matbp_envs.evaluation.harness import simulate_consensus, simulate_scheduling
from matbp_envs.model import make_network
from matbp_envs.policies.controllers import make_controller
from matbp_envs.policies.schedulers import make_scheduler
import yardstick
what, core, slots = sys.argv[1], sys.argv[2], int(sys.argv[3])
net = make_network(10**6, capacity_ratio=0.45, erasure_prob=0.2)
sched = make_scheduler("matbp", net)
ctl = make_controller("mfe", net, slots) if what == "game" else None
t = time.perf_counter()
if core == "yardstick":
    yardstick.simulate(net, 10, slots, game=what == "game")
elif what == "game":
    simulate_consensus(net, sched, ctl, range(10), slots, core=core)
else:
    simulate_scheduling(net, sched, range(10), slots, core=core)
seconds = time.perf_counter() - t
print(json.dumps({"ms_per_slot": 1e3 * seconds / slots, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def million(slots: int) -> None:
    import matbp_envs

    # the child imports the package this process runs (a clone's, not an installed copy)
    path = [HERE, os.path.dirname(os.path.dirname(matbp_envs.__file__)), os.environ.get("PYTHONPATH", "")]
    results = {}
    for what in ("scheduling", "game"):
        for core in ("numba", "numpy", "yardstick"):
            done = subprocess.run(
                [sys.executable, "-c", ONE_MILLION, what, core, str(slots)],
                capture_output=True,
                text=True,
                cwd=HERE,
                env={**os.environ, "PYTHONPATH": os.pathsep.join(path)},
            )
            if done.returncode:
                results[what, core] = None
                print(f"  {what} {core}: failed ({done.stderr.strip().splitlines()[-1:]})")
            else:
                results[what, core] = json.loads(done.stdout.strip().splitlines()[-1])
    header(f"harness, N = 10^6 agents x R = 10 runs, {slots} slots, MATB-P (+ MFE), one process each", "")
    for what in ("scheduling", "game"):
        r = [results[what, c] for c in ("numba", "numpy", "yardstick")]
        if all(r):
            row(f"{what}: ms per slot", *(x["ms_per_slot"] for x in r), higher_is_better=False)
            row(f"{what}: peak memory, MB", *(x["peak_mb"] for x in r), higher_is_better=False, fmt=",.0f")


def env_steps(steps: int, repeats: int) -> None:
    import gymnasium as gym

    import matbp_envs  # noqa: F401  (registers matbp/Scheduling-v0)

    rate = {}
    for backend in ("numba", "numpy"):
        env = gym.make("matbp/Scheduling-v0", n_agents=100, capacity_ratio=0.25, horizon=10**9, core=backend)
        action = -np.ones(100, np.float32)
        action[np.linspace(0, 99, 40).astype(int)] = 1.0
        env.reset(seed=0)
        for _ in range(500):  # warm-up
            env.step(action)

        def run(env=env, action=action):
            for _ in range(steps):
                env.step(action)

        rate[backend] = steps / best_seconds(run, repeats)
    net = make_network(100, capacity_ratio=0.25, erasure_prob=0.2)
    stick = max(yardstick.simulate(net, 1, steps, seed=s)[0] for s in range(repeats)) / net.n_agents
    header(f"single env through gym.make, N = 100, C = 25 (best of {repeats} x {steps} steps)", "steps/s")
    row("Scheduling-v0 step", rate["numba"], rate["numpy"], stick, fmt=",.0f")


COMPILE = """
import time, warnings
warnings.simplefilter("ignore")
import numpy as np
import gymnasium as gym
import matbp_envs
from matbp_envs.envs import consensus_v0
from matbp_envs.evaluation.harness import simulate_consensus, simulate_scheduling
from matbp_envs.model import make_network
net = make_network(30, capacity_ratio=0.3, erasure_prob=0.2)
t = time.perf_counter()
simulate_scheduling(net, "matbp", [0, 1], 5, core="numba")
simulate_consensus(net, "matbp", "mfe", [0, 1], 5, core="numba")
env = gym.make("matbp/Scheduling-v0", n_agents=30, core="numba")
env.reset(seed=0)
env.step(env.action_space.sample())
e = consensus_v0.parallel_env(n_agents=30, capacity=7, core="numba")
e.reset(seed=0)
e.step({a: np.zeros(1, np.float32) for a in e.agents})
print(time.perf_counter() - t)
"""


def compile_time() -> None:
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import numba"], check=True, env=env)
        imp = time.perf_counter() - t
        first, again = (
            float(
                subprocess.run(
                    [sys.executable, "-c", COMPILE], check=True, env=env, capture_output=True, text=True
                ).stdout
            )
            for _ in range(2)
        )
    print(
        f"\nkernels, first calls of the rollouts and the env slots: {first:.1f} s compiling into an empty "
        f"cache, {again:.2f} s loading them from it (a process importing numba: {imp:.2f} s)"
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--slots", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=2, help="timings per figure (the best is printed)")
    ap.add_argument("--million-slots", type=int, default=20, help="slots of the N = 10^6 runs")
    ap.add_argument("--skip", default="", help=f"comma-separated sections to leave out: {', '.join(SECTIONS)}")
    ap.add_argument("--compile-time", action="store_true", help="also time the kernels' compilation")
    args = ap.parse_args(argv)
    skip = set(filter(None, args.skip.split(",")))
    if skip - set(SECTIONS):
        ap.error(f"--skip takes {', '.join(SECTIONS)}, got {sorted(skip - set(SECTIONS))}")
    if min(args.runs, args.slots, args.repeats, args.million_slots) < 1:
        ap.error("--runs, --slots, --repeats and --million-slots must be >= 1")
    warnings.simplefilter("ignore", AssumptionWarning)  # the paper preset breaks the contraction condition
    import numba

    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    from matbp_envs.core import kernels

    print(f"CPU: {cpu_level()}")
    print(
        f"numpy {np.__version__}, numba {numba.__version__} ({numba.config.NUMBA_NUM_THREADS} threads in its pool), "
        f"{os.cpu_count()} cores, {kernels.usable_cores()} usable by the rollouts, load average {load}"
    )
    if "fig2" not in skip:
        fig2_point(args.runs, args.slots, args.repeats)
    if "scheduling" not in skip:
        scheduling(args.runs, args.slots, args.repeats)
    if "env" not in skip:
        env_steps(10_000, 3)
    if "million" not in skip:
        million(args.million_slots)
    if "reproduce" not in skip:
        reproduce_all()
    if args.compile_time:
        compile_time()
    print(f"\nload average at the end: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
