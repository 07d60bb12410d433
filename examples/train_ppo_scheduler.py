#!/usr/bin/env python
"""Train a small PPO scheduler (Stable-Baselines3) on ``matbp/Scheduling-v0``, save it, and evaluate
it beside the reference schedulers against the lower bound (needs the train extra:
``pip install torch==2.13.0 && pip install -e ".[train]"``).

    python examples/train_ppo_scheduler.py                          # about 2 CPU-minutes
    python examples/train_ppo_scheduler.py --total-timesteps 2048   # a smoke test

The policy is the agent-wise network (one small network applied to every agent's row), so the
saved model also acts at another N: ``matbp evaluate --n-agents 100 --policies sb3:OUT.zip``. The
full recipe, with an imitation prior and per-agent credit, is ``train/scheduling_ppo.py`` (see
docs/rl.md).
"""

from __future__ import annotations

import argparse

import torch
from stable_baselines3 import PPO

from matbp_envs import make_network
from matbp_envs.evaluation.harness import evaluate_scheduling
from matbp_envs.integrations.agentwise import AgentwisePolicy
from matbp_envs.integrations.artifacts import save_policy
from matbp_envs.integrations.sb3 import make_scheduling_vec_env


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-agents", type=int, default=10, help="N (default: %(default)s)")
    p.add_argument("--capacity-ratio", type=float, default=0.25, help="alpha = C / N (default: %(default)s)")
    p.add_argument("--total-timesteps", type=int, default=50_000, help="env steps of PPO (default: %(default)s)")
    p.add_argument("--eval-seeds", type=int, default=8, help="evaluation runs (default: %(default)s)")
    p.add_argument("--eval-horizon", type=int, default=2000, help="slots per evaluation run (default: %(default)s)")
    p.add_argument("--out", default="runs/example_ppo", help="model path, OUT.zip + OUT.json (default: %(default)s)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    network = make_network(n_agents=args.n_agents, capacity_ratio=args.capacity_ratio, erasure_prob=0.2)
    venv, _ = make_scheduling_vec_env(num_envs=4, seed=0, network=network, horizon=256)
    model = PPO(AgentwisePolicy, venv, n_steps=256, batch_size=256, learning_rate=3e-4, seed=0)
    model.learn(total_timesteps=args.total_timesteps)
    sidecar = save_policy(model, venv, args.out)  # OUT.zip and OUT.json: what the evaluator reads
    print(f"saved {args.out}.zip and {sidecar}")

    # the trained policy and the references on the same seeds (common random numbers)
    lb, rows = evaluate_scheduling(
        network,
        ["whittle", "greedy-cost", f"sb3:{args.out}.zip"],
        seeds=range(10_000, 10_000 + args.eval_seeds),
        horizon=args.eval_horizon,
        burn_in=200,
    )
    print(f"{network.describe()}; lower bound LB = {lb:.3f}")
    for row in rows:
        print(f"{row.policy:<28} {row.cost.mean:>9.3f} {row.gap_to_bound:>+8.2f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
