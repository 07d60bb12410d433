#!/usr/bin/env python
"""One episode of ``matbp/Scheduling-v0`` per policy: random scores, a hand-written rule and two
reference schedulers, each set against the lower bound (LB) of the relaxed problem.

    python examples/scheduling_first_episode.py
    python examples/scheduling_first_episode.py --n-agents 100 --capacity 25 --horizon 2000

The action is one priority score per agent in [-1, 1]; agents with a positive score request a
slot, and the env sends the C highest. Every reference scheduler (``make_scheduler``) is such a
score, computed from the observation (each agent's AoI and type).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import matbp_envs  # noqa: F401 (registers matbp/Scheduling-v0)
from matbp_envs import make_scheduler, relaxed_solution


def oldest_first(obs: np.ndarray) -> np.ndarray:
    """A hand-written rule: score each agent by its AoI (column 0), so the C oldest are sent."""
    age = obs[:, 0]
    return (age + 1.0) / (age.max() + 1.0)  # in (0, 1]: every agent requests


def run_episode(env, policy, seed: int) -> float:
    """The mean slot cost (``info["cost"]``) of one episode."""
    obs, info = env.reset(seed=seed)
    costs, done = [], False
    while not done:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        costs.append(info["cost"])
        done = terminated or truncated
    return float(np.mean(costs))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-agents", type=int, default=20, help="N (default: %(default)s)")
    p.add_argument("--capacity", type=int, default=5, help="C, packets per slot (default: %(default)s)")
    p.add_argument("--erasure", type=float, default=0.2, help="erasure probability p (default: %(default)s)")
    p.add_argument("--horizon", type=int, default=1000, help="slots per episode (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="episode seed (default: %(default)s)")
    args = p.parse_args(argv)

    env = gym.make(
        "matbp/Scheduling-v0",
        n_agents=args.n_agents,
        capacity=args.capacity,
        erasure_prob=args.erasure,
        horizon=args.horizon,
    )
    network = env.unwrapped.network
    lb = relaxed_solution(network).lower_bound
    rng = np.random.default_rng(args.seed)
    policies = {
        "random scores": lambda obs: rng.uniform(-1, 1, size=len(obs)).astype(np.float32),
        "oldest first": oldest_first,
        "matbp": make_scheduler("matbp", network).act,
        "whittle": make_scheduler("whittle", network).act,
    }
    print(f"{network.describe()}; lower bound LB = {lb:.3f}")
    print(f"{'policy':<14} {'mean cost':>10} {'gap to LB':>10}")
    for name, policy in policies.items():
        cost = run_episode(env, policy, args.seed)
        print(f"{name:<14} {cost:>10.3f} {100 * (cost / lb - 1):>+9.2f}%")
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
