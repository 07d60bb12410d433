"""Benchmark of ``matbp/Scheduling-v0`` and of the relaxed solution (issue 2, section 6).

Prints:
- single-env steps/s through ``gym.make`` at N = 100 and N = 1000 with a constant action (a fixed
  MATB-P-like score vector: +1 for the requesting agents, -1 for the others), so the policy's cost
  is excluded; once with more requests than C (the selection runs every slot) and once with fewer;
- steps/s of the same env driven by the ``matbp`` scheduler's ``act`` (policy included);
- the relaxed-solution time for N = 10^6 agents of the paper's 3 types, with fresh type objects
  every repetition so that the solver's caches cannot hide the work (best of 5).

Targets (issue 2): >= 20,000 steps/s at N = 100; relaxed solution < 0.2 s.

    python benchmarks/bench_scheduling.py [--steps 20000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import platform
import time

import gymnasium as gym
import numpy as np

import matbp_envs  # noqa: F401  (registers matbp/Scheduling-v0)
from matbp_envs import make_network, make_scheduler, relaxed_solution
from matbp_envs.model import paper_types

TARGET_STEPS = 20_000
TARGET_SOLVE = 0.2


def constant_action(n: int, capacity: int, over: bool) -> np.ndarray:
    """+1 for a fixed set of agents spread over the types, -1 for the rest.

    ``over``: 1.6 C requesters (more than C: the env picks C by score, AoI and RNG every slot);
    otherwise 0.8 C (every request is sent).
    """
    k = int(round((1.6 if over else 0.8) * capacity))
    a = -np.ones(n, np.float32)
    a[np.linspace(0, n - 1, k).astype(int)] = 1.0
    return a


def time_env(n: int, steps: int, repeats: int, over: bool) -> float:
    env = gym.make("matbp/Scheduling-v0", n_agents=n, capacity_ratio=0.25, horizon=10 ** 9)
    action = constant_action(n, env.unwrapped.network.capacity, over)
    env.reset(seed=0)
    for _ in range(500):  # warm-up
        env.step(action)
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(action)
        best = max(best, steps / (time.perf_counter() - t0))
    return best


def time_env_with_matbp(n: int, steps: int, repeats: int) -> float:
    env = gym.make("matbp/Scheduling-v0", n_agents=n, capacity_ratio=0.25, horizon=10 ** 9)
    sched = make_scheduler("matbp", env.unwrapped.network, env.unwrapped.max_age)
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=0)
    for _ in range(500):
        obs = env.step(sched.act(obs, rng))[0]
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            obs = env.step(sched.act(obs, rng))[0]
        best = max(best, steps / (time.perf_counter() - t0))
    return best


def time_relaxed(n: int, repeats: int) -> tuple[float, float]:
    times, lb = [], float("nan")
    for _ in range(repeats):
        types = paper_types()  # fresh objects: the lru_caches are keyed by identity
        net = make_network(n, capacity_ratio=0.25, agent_types=types)
        t0 = time.perf_counter()
        sol = relaxed_solution(net)
        times.append(time.perf_counter() - t0)
        lb = sol.lower_bound
    return min(times), lb


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="steps per timed repetition")
    parser.add_argument("--repeats", type=int, default=5, help="repetitions (best is reported)")
    args = parser.parse_args()

    print(f"python {platform.python_version()}, numpy {np.__version__}, gymnasium {gym.__version__}, "
          f"{platform.machine()}")
    print(f"single env through gym.make, C = N/4, best of {args.repeats} x {args.steps} steps")
    print(f"{'N':>6}  {'action':<34} {'steps/s':>10}  target")
    for n in (100, 1000):
        for over in (True, False):
            label = f"constant, {'1.6' if over else '0.8'} C requests"
            sps = time_env(n, args.steps, args.repeats, over)
            target = f">= {TARGET_STEPS:,}: {'met' if sps >= TARGET_STEPS else 'MISSED'}" if n == 100 else ""
            print(f"{n:>6}  {label:<34} {sps:>10,.0f}  {target}")
        sps = time_env_with_matbp(n, max(args.steps // 4, 1000), args.repeats)
        print(f"{n:>6}  {'matbp scheduler act + step':<34} {sps:>10,.0f}")
    t, lb = time_relaxed(10 ** 6, 5)
    print(f"relaxed solution, N = 10^6 agents of the 3 paper types (C = N/4, p = 0.2): "
          f"best of 5 = {t * 1e3:.1f} ms (target < {TARGET_SOLVE * 1e3:.0f} ms: "
          f"{'met' if t < TARGET_SOLVE else 'MISSED'}), LB = {lb:.6f}")


if __name__ == "__main__":
    main()
