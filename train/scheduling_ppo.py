#!/usr/bin/env python
"""PPO (Stable-Baselines3) on ``matbp/Scheduling-v0``, evaluated against the lower bound.

The env is the native vector env (``SchedulingVectorEnv``, K sub-envs in one numpy batch) behind
``NormalizeSchedulingVector`` (log-scaled AoI, reward -cost/LB with a soft knee: see
``matbp_envs/envs/scheduling_wrappers.py``) and the SB3 adapter. At the end the deterministic policy is
evaluated on the batched core beside the reference schedulers (same seeds, common random numbers)
and its gap to LB is printed beside theirs. The model is saved as ``OUT.zip`` with a sidecar
``OUT.json``; ``matbp evaluate --policies sb3:OUT.zip`` (or ``load_sb3_scheduler``) reloads it.

    python train/scheduling_ppo.py --n-agents 10 --capacity-ratio 0.25 --total-timesteps 2048
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time

from matbp_envs.cli.args import (Parser, add_network_flags, check_network_flags, float_arg, int_arg, int_list_arg,
                                  network_from_args, optional_arg, require_modules)


def parse_args(argv=None):
    """The flags, checked (one-line errors, exit status 2), and the network they give."""
    from matbp_envs.envs.scheduling_wrappers import AGE_MODES, REWARD_MODES

    p = Parser(prog="scheduling_ppo.py", description=__doc__.split("\n\n")[0],
                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_network_flags(p, n_agents=10)

    g = p.add_argument_group("training")
    g.add_argument("--seed", type=int_arg(0), default=0, help="seed of the policy and the training envs")
    g.add_argument("--total-timesteps", type=int_arg(1), default=1_000_000, help="env steps (all sub-envs)")
    g.add_argument("--num-envs", type=int_arg(1), default=16, help="sub-envs of the vector env")
    g.add_argument("--horizon", type=int_arg(1), default=512, help="slots per training episode")
    g.add_argument("--n-steps", type=int_arg(1), default=256, help="rollout length per sub-env")
    g.add_argument("--batch-size", type=int_arg(1), default=512, help="minibatch size")
    g.add_argument("--n-epochs", type=int_arg(1), default=10)
    g.add_argument("--learning-rate", type=float_arg(0.0, open_lo=True), default=3e-4)
    g.add_argument("--lr-schedule", choices=("constant", "linear"), default="linear",
                   help="linear: decays to 0 over the run")
    g.add_argument("--gamma", type=float_arg(0.0, 1.0), default=0.99)
    g.add_argument("--gae-lambda", type=float_arg(0.0, 1.0), default=0.95)
    g.add_argument("--clip-range", type=float_arg(0.0, open_lo=True), default=0.2)
    g.add_argument("--ent-coef", type=float_arg(0.0), default=0.0)
    g.add_argument("--vf-coef", type=float_arg(0.0), default=0.5)
    g.add_argument("--max-grad-norm", type=float_arg(0.0, open_lo=True), default=0.5)
    g.add_argument("--log-std-init", type=float_arg(), default=-0.5, help="initial log std of the scores")
    g.add_argument("--net-arch", type=int_list_arg(1), default=[128, 128], help="hidden layer sizes, e.g. 64,64")
    g.add_argument("--threads", type=int_arg(1), default=1, help="torch CPU threads")

    g = p.add_argument_group("normalisation (matbp_envs.envs.scheduling_wrappers)")
    g.add_argument("--age-norm", choices=AGE_MODES, default="log", help="AoI transform")
    g.add_argument("--reward-norm", choices=REWARD_MODES, default="linear", help="reward transform")
    g.add_argument("--reward-knee", type=optional_arg(float_arg(0.0, open_lo=True)), default=10.0, help="knee of the 'linear' reward (or none)")

    g = p.add_argument_group("output")
    g.add_argument("--out", default="runs/scheduling_ppo/model", help="model path (OUT.zip + OUT.json)")
    g.add_argument("--checkpoint-dir", help="save checkpoints (zip + json) here")
    g.add_argument("--checkpoint-freq", type=int_arg(1), default=100_000, help="env steps between checkpoints")
    g.add_argument("--tensorboard", metavar="DIR", help="TensorBoard log directory (needs tensorboard)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.add_argument("--verbose", action="store_true", help="print SB3's training tables")

    g = p.add_argument_group("final evaluation (batched core, common random numbers)")
    g.add_argument("--eval-seeds", type=int_arg(1), default=8, help="independent runs")
    g.add_argument("--eval-seed", type=int_arg(0), default=10_000, help="first evaluation seed")
    g.add_argument("--eval-horizon", type=int_arg(1), default=2000, help="slots averaged per run")
    g.add_argument("--eval-burn-in", type=int_arg(0), default=200, help="slots discarded first")
    g.add_argument("--eval-policies", default="greedy-age,greedy-cost,matbp,whittle",
                   help="reference schedulers evaluated beside the policy ('' for none)")
    args = p.parse_args(argv)

    check_network_flags(p, args)
    if args.tensorboard and importlib.util.find_spec("tensorboard") is None:
        p.error("--tensorboard needs the tensorboard package (pip install tensorboard)")
    require_modules(p, ("stable_baselines3", "torch"))
    if args.batch_size > args.n_steps * args.num_envs:
        p.error(f"--batch-size {args.batch_size} exceeds the rollout size n_steps x num_envs = "
                f"{args.n_steps * args.num_envs}")
    try:
        network = network_from_args(args)
        network.check_relaxed_finite()
    except (ValueError, TypeError) as exc:
        p.error(str(exc))
    args.eval_policies = [s.strip() for s in args.eval_policies.split(",") if s.strip()]
    try:  # reference names checked before training, not after it
        from matbp_envs.policies.schedulers import as_scheduler

        for name in args.eval_policies:
            as_scheduler(name, network)
    except (ValueError, TypeError) as exc:
        p.error(f"--eval-policies: {exc}")
    return args, network


def jsonable(args) -> dict:
    return json.loads(json.dumps(vars(args), default=str))


def main(argv=None) -> int:
    args, network = parse_args(argv)

    import torch
    from stable_baselines3 import PPO

    from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
    from matbp_envs.envs.scheduling_wrappers import NormalizeSchedulingVector, SchedulingNormalization
    from matbp_envs.evaluation.comparison import format_scheduler_table, gap_line
    from matbp_envs.evaluation.harness import evaluate_scheduling
    from matbp_envs.integrations.artifacts import model_path, read_artifact, write_artifact
    from matbp_envs.integrations.callbacks import training_callbacks
    from matbp_envs.integrations.sb3 import SB3VecEnvAdapter
    from matbp_envs.integrations.sb3_scheduler import SB3Scheduler
    from matbp_envs.theory.relaxed import relaxed_solution

    # env: K sub-envs in one batch, normalised, behind the SB3 adapter
    torch.set_num_threads(args.threads)
    venv = SchedulingVectorEnv(num_envs=args.num_envs, network=network, horizon=args.horizon)
    normalization = SchedulingNormalization.for_env(
        venv, age_mode=args.age_norm, reward_mode=args.reward_norm, knee=args.reward_knee)
    env = SB3VecEnvAdapter(NormalizeSchedulingVector(venv, normalization))
    env_config = {"horizon": args.horizon, "max_age": venv.max_age}
    print(f"{network.describe()}; LB = {relaxed_solution(network).lower_bound:.5g}; {args.num_envs} envs x "
          f"horizon {args.horizon}; age {args.age_norm}, reward {args.reward_norm} (knee {args.reward_knee})",
          flush=True)

    # model
    lr = args.learning_rate
    model = PPO("MlpPolicy", env, learning_rate=(lambda f: f * lr) if args.lr_schedule == "linear" else lr,
                n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.n_epochs, gamma=args.gamma,
                gae_lambda=args.gae_lambda, clip_range=args.clip_range, ent_coef=args.ent_coef,
                vf_coef=args.vf_coef, max_grad_norm=args.max_grad_norm,
                policy_kwargs={"net_arch": list(args.net_arch), "log_std_init": args.log_std_init},
                tensorboard_log=args.tensorboard, seed=args.seed, device="cpu",
                verbose=1 if args.verbose else 0)

    # train (checkpoints with their sidecars; SB3 always finishes the rollout it started)
    def save(path, steps):
        write_artifact(path, "scheduling", network, env_config, normalization,
                       training={"num_timesteps": steps, "args": jsonable(args)})

    rollout = args.n_steps * args.num_envs
    progress, callbacks = training_callbacks(-(-args.total_timesteps // rollout) * rollout, "step",
                                             not args.no_progress, args.checkpoint_dir, args.checkpoint_freq,
                                             "ppo_scheduling", save)
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.total_timesteps, callback=callbacks, tb_log_name="ppo_scheduling")
    train_time = time.perf_counter() - t0
    print(f"trained {model.num_timesteps} steps in {train_time:.1f} s "
          f"({model.num_timesteps / train_time:.0f} steps/s); last rollout cost {progress.rollout_cost:.4g}")

    # save
    out = model_path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    training = {"num_timesteps": int(model.num_timesteps), "wall_seconds": round(train_time, 2),
                "cpu_seconds": round(time.process_time(), 2), "args": jsonable(args)}
    write_artifact(out, "scheduling", network, env_config, normalization, training=training)

    # evaluate: the deterministic policy and the references on the same seeds
    t1 = time.perf_counter()
    policy = SB3Scheduler(model, network, read_artifact(out, "scheduling"), venv.max_age, name="ppo")
    seeds = list(range(args.eval_seed, args.eval_seed + args.eval_seeds))
    bound, rows = evaluate_scheduling(network, [policy, *args.eval_policies], seeds, args.eval_horizon,
                                      args.eval_burn_in, venv.max_age)
    print(f"evaluation: {len(seeds)} seeds x {args.eval_horizon} slots after {args.eval_burn_in} burn-in "
          f"({time.perf_counter() - t1:.1f} s); lower bound LB = {bound:.5g}")
    print(format_scheduler_table(bound, rows))
    print(gap_line("LB", "ppo", rows[0].gap_to_bound, rows[0].gap_ci95,
                   {r.policy: r.gap_to_bound for r in rows[1:]}))
    evaluation = {"lower_bound": bound, "seeds": seeds, "horizon": args.eval_horizon,
                  "burn_in": args.eval_burn_in, "results": [r.as_dict() for r in rows]}
    write_artifact(out, "scheduling", network, env_config, normalization, training=training,
                   evaluation=evaluation)
    print(f"saved {out} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
