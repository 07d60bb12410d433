"""Speed of ``matbp/Scheduling-v0`` and of the relaxed solution, beside yardsticks of the same run.

    python benchmarks/bench_scheduling.py [--steps 10000] [--repeats 3] [--solve-agents 1000000]

Prints ``figure | yardstick | ratio`` (ratio = figure / yardstick) for:

- single-env steps/s through ``gym.make`` at N = 100 and N = 1000, C = N/4, with a constant action
  (a fixed MATB-P-like score vector: +1 for the requesting agents, -1 for the others), so the
  policy's cost is excluded; once with more requests than C (the selection runs every slot) and
  once with fewer; then driven by the ``matbp`` scheduler's ``act`` (policy included). Yardstick:
  Gymnasium's ``CartPole-v1`` through ``gym.make`` (random actions, resets included), the common
  reference for the per-step overhead of a Gymnasium env;
- the time of the relaxed solution for N agents of the paper's 3 types, with fresh type objects
  every repetition so that the solver's caches cannot hide the work. Yardstick: one slot of the
  same N agents under MATB-P in the plain numpy loop of ``yardstick.py`` (the solution does not
  grow with N, a slot does).

Every figure is the best of ``--repeats`` timings.
"""

from __future__ import annotations

import argparse
import platform
import time

import gymnasium as gym
import numpy as np
import yardstick

import matbp_envs  # noqa: F401  (registers matbp/Scheduling-v0)
from matbp_envs import make_network, make_scheduler, relaxed_solution
from matbp_envs.model import paper_types


def constant_action(n: int, capacity: int, over: bool) -> np.ndarray:
    """+1 for a fixed set of agents spread over the types, -1 for the rest.

    ``over``: 1.6 C requesters (more than C: the env picks C by score, AoI and RNG every slot);
    otherwise 0.8 C (every request is sent).
    """
    k = int(round((1.6 if over else 0.8) * capacity))
    a = -np.ones(n, np.float32)
    a[np.linspace(0, n - 1, k).astype(int)] = 1.0
    return a


def best_rate(run, steps: int, repeats: int) -> float:
    """Best steps/s of ``repeats`` calls of ``run(steps)``."""
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        run(steps)
        best = max(best, steps / (time.perf_counter() - t0))
    return best


def time_cartpole(steps: int, repeats: int) -> float:
    env = gym.make("CartPole-v1")
    actions = np.random.default_rng(0).integers(0, 2, steps).tolist()
    env.reset(seed=0)

    def run(n):
        for a in actions[:n]:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()

    run(min(steps, 500))  # warm-up
    return best_rate(run, steps, repeats)


def time_env(n: int, steps: int, repeats: int, over: bool) -> float:
    env = gym.make("matbp/Scheduling-v0", n_agents=n, capacity_ratio=0.25, horizon=10**9)
    action = constant_action(n, env.unwrapped.network.capacity, over)
    env.reset(seed=0)

    def run(k):
        for _ in range(k):
            env.step(action)

    run(500)  # warm-up
    return best_rate(run, steps, repeats)


def time_env_with_matbp(n: int, steps: int, repeats: int) -> float:
    env = gym.make("matbp/Scheduling-v0", n_agents=n, capacity_ratio=0.25, horizon=10**9)
    sched = make_scheduler("matbp", env.unwrapped.network, env.unwrapped.max_age)
    rng = np.random.default_rng(1)
    obs = [env.reset(seed=0)[0]]

    def run(k):
        for _ in range(k):
            obs[0] = env.step(sched.act(obs[0], rng))[0]

    run(500)  # warm-up
    return best_rate(run, steps, repeats)


def time_relaxed(n: int, repeats: int) -> tuple[float, float]:
    """(best seconds, LB) of the relaxed solution for n agents of the paper's types."""
    times, lb = [], float("nan")
    for _ in range(repeats):
        types = paper_types()  # fresh objects: the lru_caches are keyed by identity
        net = make_network(n, capacity_ratio=0.25, agent_types=types)
        t0 = time.perf_counter()
        sol = relaxed_solution(net)
        times.append(time.perf_counter() - t0)
        lb = sol.lower_bound
    return min(times), lb


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=10_000, help="steps per timed repetition")
    parser.add_argument("--repeats", type=int, default=3, help="repetitions (the best is printed)")
    parser.add_argument("--solve-agents", type=int, default=10**6, help="N of the relaxed solution")
    args = parser.parse_args(argv)
    if min(args.steps, args.repeats) < 1 or args.solve_agents < 4:
        parser.error("--steps and --repeats must be >= 1, --solve-agents >= 4")

    print(
        f"python {platform.python_version()}, numpy {np.__version__}, gymnasium {gym.__version__}, "
        f"{platform.machine()}; best of {args.repeats} x {args.steps} steps"
    )
    cartpole = time_cartpole(args.steps, args.repeats)
    yardstick.header("single env through gym.make, C = N/4, steps/s; yardstick: CartPole-v1 through gym.make")
    for n in (100, 1000):
        for over in (True, False):
            sps = time_env(n, args.steps, args.repeats, over)
            yardstick.row(f"N = {n}, constant, {'1.6' if over else '0.8'} C requests", sps, cartpole, ",.0f")
        sps = time_env_with_matbp(n, max(args.steps // 4, 1), args.repeats)
        yardstick.row(f"N = {n}, matbp act + step", sps, cartpole, ",.0f")

    n = args.solve_agents
    t, lb = time_relaxed(n, args.repeats)
    net = make_network(n, capacity_ratio=0.25)
    slot = min(n / yardstick.simulate(net, 1, 3, seed=s)[0] for s in range(args.repeats))
    yardstick.header(
        "relaxed solution, 3 paper types, C = N/4, p = 0.2, ms; yardstick: one MATB-P slot of "
        "the same N agents in the numpy loop"
    )
    yardstick.row(f"N = {n:,} (LB = {lb:.6f})", 1e3 * t, 1e3 * slot, ".2f")


if __name__ == "__main__":
    main()
