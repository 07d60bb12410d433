#!/usr/bin/env python
"""Parameter-shared PPO on ``consensus_v0`` with Ray RLlib (new API stack), locally or on a cluster.

For users who outgrow one machine: the same env as ``train/consensus_ppo.py`` (behind
``NormalizeConsensus``) runs through RLlib's ``ParallelPettingZooEnv``; every agent maps to one
shared policy ``p0``. Env runners (``--num-env-runners``) sample in parallel Ray actors, on this
machine or on a cluster.

Install (the ``rllib`` extra: ray[rllib] and torch, in an environment of its own: ray[rllib] pins
gymnasium 1.2.2)::

    python -m venv rllib-venv && rllib-venv/bin/pip install torch==2.13.0
    rllib-venv/bin/pip install -e ".[rllib]"

Local run (Ray starts in-process)::

    rllib-venv/bin/python train/consensus_rllib.py --iterations 5 --num-env-runners 1

On a cluster: start the head node with ``ray start --head --port=6379`` (and each worker node with
``ray start --address=HEAD_IP:6379``), then run the script on the head with ``--address auto`` (or
from anywhere with ``--address HEAD_IP:6379``; a Ray Client URL ``ray://HEAD_IP:10001`` works too).
The script calls ``ray.init(address=...)``; ``matbp_envs`` must be installed on every node (the env
creator ``matbp_envs.integrations.rllib.make_rllib_env`` is imported there by name). Scale out
with ``--num-env-runners`` (one CPU each) and ``--num-envs-per-env-runner``.

Each iteration prints the mean episode return (summed over the N agents, normalised rewards) and the
mean per agent and slot.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from matbp_envs.cli.args import (
    MAX_SLOTS,
    TRAIN_SEED_MAX,
    DefaultsHelpFormatter,
    Parser,
    add_consensus_normalization_flags,
    add_network_flags,
    check_network_flags,
    check_output_dir,
    consensus_normalization_from_args,
    erasure_from_args,
    float_arg,
    int_arg,
    require_modules,
    seed_arg,
)
from matbp_envs.model import PRESETS

CAPACITY_RATIO = 0.45  # alpha when neither --capacity nor --capacity-ratio is given


def parse_args(argv=None) -> argparse.Namespace:
    """The flags, checked (one-line errors, exit status 2) before Ray starts."""

    p = Parser(
        prog="consensus_rllib.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=DefaultsHelpFormatter,
    )
    add_network_flags(p, n_agents=100, capacity_ratio=CAPACITY_RATIO)
    g = p.add_argument_group("game")
    g.add_argument("--scheduler", default="matbp", help="the BS's reference scheduler")
    g.add_argument("--horizon", type=int_arg(1, MAX_SLOTS), default=100, help="slots per episode")

    add_consensus_normalization_flags(p)

    g = p.add_argument_group("RLlib")
    g.add_argument("--iterations", type=int_arg(1), default=1, help="training iterations (algo.train() calls)")
    g.add_argument("--num-env-runners", type=int_arg(0), default=0, help="sampling actors (0: sample in the driver)")
    g.add_argument("--num-envs-per-env-runner", type=int_arg(1), default=1, help="copies of the game per actor")
    g.add_argument("--rollout-fragment-length", type=int_arg(1), default=50, help="env steps per fragment")
    g.add_argument(
        "--train-batch-size", type=int_arg(1), default=20_000, help="agent-steps per iteration (per learner)"
    )
    g.add_argument("--minibatch-size", type=int_arg(1), default=4_000, help="agent-steps per SGD minibatch")
    g.add_argument("--num-epochs", type=int_arg(1), default=5, help="passes over each train batch")
    g.add_argument("--lr", type=float_arg(0.0, open_lo=True), default=3e-4, help="learning rate")
    g.add_argument("--gamma", type=float_arg(0.0, 1.0), default=0.99, help="discount")
    g.add_argument("--seed", type=seed_arg(TRAIN_SEED_MAX), default=0, help="seed of the algorithm and the envs")
    g.add_argument(
        "--address", help="Ray cluster address (auto, HOST:PORT or ray://HOST:10001); default: start Ray locally"
    )
    g.add_argument("--num-cpus", type=int_arg(1), help="CPUs of a local Ray (default: all)")
    g.add_argument("--checkpoint-dir", help="save the algorithm here after the last iteration (default: not saved)")
    g.add_argument("--json", action="store_true", help="print one JSON line per iteration")
    args = p.parse_args(argv)

    check_network_flags(p, args, default_ratio=CAPACITY_RATIO)
    if args.minibatch_size > args.train_batch_size:
        p.error(f"--minibatch-size {args.minibatch_size} exceeds --train-batch-size {args.train_batch_size}")
    require_modules(
        p, ("ray", "ray.rllib"), "pip install 'matbp-envs[rllib]' (in its own environment: it pins gymnasium 1.2.2)"
    )
    try:
        from matbp_envs.integrations.rllib import make_parallel_env

        make_parallel_env(env_config(args))
        if args.checkpoint_dir:
            check_output_dir(args.checkpoint_dir, "--checkpoint-dir")
    except (ValueError, TypeError) as exc:
        p.error(str(exc))
    return args


def env_config(args) -> dict:
    ts = args.types
    preset = "paper" if args.preset is None else args.preset
    types = PRESETS[preset]() if ts is None else ts.types
    net = {
        "n_agents": args.n_agents,
        "erasure_prob": erasure_from_args(args, types),
        "horizon": args.horizon,
        "scheduler": args.scheduler,
    }
    if ts is None:
        net["preset"] = preset
    else:
        net["agent_types"] = ts.types
        if ts.counts is not None:
            net["counts"] = ts.counts
    if args.capacity is not None:
        net["capacity"] = args.capacity
    else:
        net["capacity_ratio"] = args.capacity_ratio
    net["normalization"] = consensus_normalization_from_args(args)
    return net


def build_config(args):
    """The PPOConfig (new API stack, one shared policy ``p0``)."""
    from ray.rllib.algorithms.ppo import PPOConfig

    from matbp_envs.integrations.rllib import register

    name = register()
    return (
        PPOConfig()
        .environment(name, env_config=env_config(args))
        .multi_agent(policies={"p0"}, policy_mapping_fn=lambda aid, *a, **k: "p0", count_steps_by="agent_steps")
        .env_runners(
            num_env_runners=args.num_env_runners,
            num_envs_per_env_runner=args.num_envs_per_env_runner,
            rollout_fragment_length=args.rollout_fragment_length,
        )
        .training(
            train_batch_size_per_learner=args.train_batch_size,
            minibatch_size=args.minibatch_size,
            num_epochs=args.num_epochs,
            lr=args.lr,
            gamma=args.gamma,
        )
        .debugging(seed=args.seed)
    )


def _metric(result: dict, *keys):
    for k in keys:
        d = result
        for part in k.split("/"):
            d = d.get(part) if isinstance(d, dict) else None
        if isinstance(d, (int, float, np.integer, np.floating)):
            return float(d)
    return float("nan")


def train(args) -> list[dict]:
    """Train ``args.iterations`` iterations; returns one summary dict per iteration."""
    import ray

    if not ray.is_initialized():
        if args.address:
            ray.init(address=args.address)
        else:
            ray.init(num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False)
    algo = build_config(args).build_algo()
    n = args.n_agents
    summaries = []
    try:
        for i in range(args.iterations):
            t0 = time.perf_counter()
            result = algo.train()
            ret = _metric(result, "env_runners/episode_return_mean")
            s = {
                "iteration": i + 1,
                "episode_return_mean": ret,
                "return_per_agent_slot": ret / (n * args.horizon) if np.isfinite(ret) else ret,
                "episodes": _metric(result, "env_runners/num_episodes_lifetime", "env_runners/num_episodes"),
                "env_steps": _metric(
                    result, "env_runners/num_env_steps_sampled_lifetime", "num_env_steps_sampled_lifetime"
                ),
                "seconds": round(time.perf_counter() - t0, 2),
            }
            summaries.append(s)
            if args.json:
                print(json.dumps(s), flush=True)
            else:
                print(
                    f"iteration {s['iteration']}: episode return mean {ret:.5g} "
                    f"(per agent and slot {s['return_per_agent_slot']:.4g}), episodes {s['episodes']:.0f}, "
                    f"env steps {s['env_steps']:.0f} (x {n} agents), {s['seconds']:.1f} s",
                    flush=True,
                )
        if args.checkpoint_dir:
            path = algo.save(args.checkpoint_dir)
            print(f"saved {getattr(path, 'checkpoint', path)}")
    finally:
        algo.stop()
    return summaries


def main(argv=None) -> int:
    args = parse_args(argv)
    import ray

    try:
        train(args)
    finally:
        if not args.address:
            ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
