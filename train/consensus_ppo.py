#!/usr/bin/env python
"""Parameter-shared PPO (Stable-Baselines3) on ``consensus_v0``, evaluated against the MFE controller.

Every agent of the PettingZoo env is one row of one shared policy: the env is wrapped in
``NormalizeConsensus`` (Z / z_scale, log AoI, decaying time feature, actions in [-1, 1] times
``--action-scale``, reward -cost / cost_scale with a soft knee: see
``matbp_envs/envs/consensus_wrappers.py``) and turned into an SB3 ``VecEnv`` with SuperSuit
(``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1``), so one SB3 step moves
``num_envs`` copies of the game and ``num_envs * N`` agents. ``--total-timesteps`` counts
agent-steps. At the end the deterministic policy is evaluated as a controller of the batched core
(``simulate_consensus``) beside the MFE and zero controllers: same scheduler, same seeds (common
random numbers), and the gap to the MFE controller is printed with its paired 95% interval. The
model is saved as ``OUT.zip`` with a sidecar ``OUT.json``; ``matbp evaluate --env consensus
--controller sb3:OUT.zip`` (or ``load_sb3_controller``) reloads it.

    python train/consensus_ppo.py --n-agents 100 --capacity-ratio 0.45 --erasure 0.2 \
        --total-timesteps 8000000 --seed 1 --eval-seeds 32 --eval-horizon 500

The defaults (50-slot training episodes, ReLU 128x128, gamma 0.98, lr 1e-3 decaying linearly,
10 epochs, action scale 100) are the settings that learned: long episodes let the early run-aways
of the unstable type swamp the reward, and tanh policies saturate at large |Z|.
"""

from __future__ import annotations

import sys
import time

from matbp_envs.cli.args import (
    MAX_SLOTS,
    TRAIN_SEED_MAX,
    DefaultsHelpFormatter,
    Parser,
    add_consensus_normalization_flags,
    add_network_flags,
    add_training_output_flags,
    check_network_flags,
    check_seed_range,
    check_slots,
    check_training_output_flags,
    consensus_normalization_from_args,
    float_arg,
    int_arg,
    int_list_arg,
    network_from_args,
    recorded_flags,
    require_modules,
    seed_arg,
)

CAPACITY_RATIO = 0.45  # alpha when neither --capacity nor --capacity-ratio is given


def parse_args(argv=None):
    """The flags, checked (one-line errors, exit status 2), and the network they give."""

    p = Parser(
        prog="consensus_ppo.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=DefaultsHelpFormatter,
    )
    add_network_flags(p, n_agents=100, capacity_ratio=CAPACITY_RATIO)
    g = p.add_argument_group("game")
    g.add_argument("--scheduler", default="matbp", help="the BS's reference scheduler")

    g = p.add_argument_group("training")
    g.add_argument(
        "--horizon",
        type=int_arg(1, MAX_SLOTS),
        default=50,
        help="slots per training episode (short episodes bound the early run-aways of the "
        "unstable type; the value is bootstrapped at the time limit)",
    )
    g.add_argument("--seed", type=seed_arg(TRAIN_SEED_MAX), default=0, help="seed of the policy and the training envs")
    g.add_argument(
        "--total-timesteps", type=int_arg(1), default=6_000_000, help="agent-steps (all agents of all env copies)"
    )
    g.add_argument("--num-envs", type=int_arg(1), default=4, help="copies of the game stepped together")
    g.add_argument(
        "--num-cpus", type=int_arg(0), default=0, help="worker processes for the copies (0: in this process)"
    )
    g.add_argument(
        "--n-steps",
        type=int_arg(1),
        default=64,
        help="rollout length per agent: at least --horizon, so that every update sees whole episodes",
    )
    g.add_argument(
        "--batch-size", type=int_arg(1), help="minibatch size in agent-steps (default: an eighth of the rollout)"
    )
    g.add_argument("--n-epochs", type=int_arg(1), default=10, help="passes over each rollout")
    g.add_argument(
        "--learning-rate",
        type=float_arg(0.0, open_lo=True),
        default=1e-3,
        help="Adam step size, at the start under --lr-schedule linear",
    )
    g.add_argument(
        "--lr-schedule", choices=("constant", "linear"), default="linear", help="linear: decays to 0 over the run"
    )
    g.add_argument(
        "--gamma",
        type=float_arg(0.0, 1.0),
        default=0.98,
        help="discount (the discounted LQ gain of the A = 1.15 type is 5%% below the undiscounted one at 0.98)",
    )
    g.add_argument("--gae-lambda", type=float_arg(0.0, 1.0), default=0.95, help="lambda of the GAE advantages")
    g.add_argument("--clip-range", type=float_arg(0.0, open_lo=True), default=0.2, help="PPO's ratio clip")
    g.add_argument("--ent-coef", type=float_arg(0.0), default=0.0, help="entropy bonus coefficient")
    g.add_argument("--vf-coef", type=float_arg(0.0), default=0.5, help="value loss coefficient")
    g.add_argument("--max-grad-norm", type=float_arg(0.0, open_lo=True), default=0.5, help="gradient norm clip")
    g.add_argument(
        "--log-std-init",
        type=float_arg(),
        default=-2.5,
        help="initial log std of the normalised action (exp(-2.5) x 100 ~ 8 in U)",
    )
    g.add_argument("--net-arch", type=int_list_arg(1), default=[128, 128], help="hidden layer sizes")
    g.add_argument(
        "--activation",
        choices=("tanh", "relu"),
        default="relu",
        help="relu extrapolates linearly to large |Z| (tanh policies saturated there and let "
        "the unstable type run away in long evaluations)",
    )
    g.add_argument("--threads", type=int_arg(1), default=1, help="torch CPU threads")
    g.add_argument(
        "--init",
        metavar="MODEL",
        help="start from the weights of this consensus model (same network sizes and normalisation; "
        "any N: the policy reads one agent's row; default: random initial weights)",
    )

    add_consensus_normalization_flags(p)

    add_training_output_flags(p, "runs/consensus_ppo/model", 200_000, "agent-steps")

    g = p.add_argument_group("final evaluation (batched core, common random numbers)")
    g.add_argument("--eval-seeds", type=int_arg(0), default=16, help="independent runs (0: no evaluation)")
    g.add_argument("--eval-seed", type=seed_arg(), default=10_000, help="first evaluation seed")
    g.add_argument("--eval-horizon", type=int_arg(1, MAX_SLOTS), help="slots per run (default: --horizon)")
    g.add_argument("--eval-burn-in", type=int_arg(0, MAX_SLOTS), default=0, help="slots discarded first")
    args = p.parse_args(argv)

    check_network_flags(p, args, default_ratio=CAPACITY_RATIO)
    if args.num_cpus > args.num_envs:
        p.error(f"--num-cpus {args.num_cpus} exceeds --num-envs {args.num_envs}")
    if args.eval_horizon is None:
        args.eval_horizon = args.horizon
    try:
        network = network_from_args(args)
        check_seed_range(args.eval_seed, max(args.eval_seeds, 1), "--eval-seed", "--eval-seeds")
        check_slots(args.eval_burn_in, args.eval_horizon, "--eval-burn-in", "--eval-horizon")
    except (ValueError, TypeError) as exc:
        p.error(str(exc))
    if len(args.action_scale) not in (1, network.n_types):
        p.error(f"--action-scale needs one value or one per type ({network.n_types}), got {len(args.action_scale)}")
    rollout = args.n_steps * args.num_envs * network.n_agents
    if args.batch_size is None:
        args.batch_size = max(1, rollout // 8)
    if args.batch_size > rollout:
        p.error(f"--batch-size {args.batch_size} exceeds the rollout size n_steps x num_envs x N = {rollout}")
    check_training_output_flags(p, args)  # before training, not after it
    require_modules(p, ("stable_baselines3", "torch", "supersuit"))
    return args, network


def init_from(model, path, normalization) -> None:
    """Copy the weights of the consensus model at ``path`` into ``model`` (a ``SystemExit`` with
    one line if its normalisation or network sizes differ)."""
    from stable_baselines3 import PPO

    from matbp_envs.integrations.artifacts import model_path, read_artifact

    try:
        meta = read_artifact(model_path(path), "consensus")
    except ValueError as exc:
        raise SystemExit(f"consensus_ppo.py: error: --init: {exc}") from None
    if meta.get("normalization") != normalization.as_dict():
        raise SystemExit(f"consensus_ppo.py: error: --init {path}: its normalisation differs from this run's")
    source = PPO.load(model_path(path), device="cpu").policy.state_dict()
    own = model.policy.state_dict()
    if {k: tuple(v.shape) for k, v in source.items()} != {k: tuple(v.shape) for k, v in own.items()}:
        raise SystemExit(f"consensus_ppo.py: error: --init {path}: its network sizes differ (--net-arch)")
    model.policy.load_state_dict(source)


def make_env(args, network):
    """Copies of the game, normalised, every agent a row of one SB3 VecEnv; with the settings the
    sidecar records. Raises ValueError for bad normalisation options (checked by the wrapper)."""
    from matbp_envs.envs.spec import ConsensusSpec
    from matbp_envs.integrations.artifacts import sidecar_env
    from matbp_envs.integrations.sb3 import make_consensus_vec_env

    env_kwargs = dict(network=network, horizon=args.horizon, scheduler=args.scheduler)
    normalization = consensus_normalization_from_args(args)
    venv, normalization = make_consensus_vec_env(
        args.num_envs, num_cpus=args.num_cpus, seed=args.seed, normalization=normalization, **env_kwargs
    )
    return venv, normalization, sidecar_env(ConsensusSpec.from_kwargs(**env_kwargs))


def make_model(args, venv):
    import torch
    from stable_baselines3 import PPO

    lr = args.learning_rate
    model = PPO(
        "MlpPolicy",
        venv,
        learning_rate=(lambda f: f * lr) if args.lr_schedule == "linear" else lr,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        gamma=args.gamma,
        gae_lambda=args.gae_lambda,
        clip_range=args.clip_range,
        ent_coef=args.ent_coef,
        vf_coef=args.vf_coef,
        max_grad_norm=args.max_grad_norm,
        policy_kwargs={
            "net_arch": list(args.net_arch),
            "log_std_init": args.log_std_init,
            "activation_fn": {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[args.activation],
        },
        tensorboard_log=args.tensorboard,
        device="cpu",
        verbose=1 if args.verbose else 0,
    )
    model.action_space.seed(args.seed)
    return model


def train(args, model, save_checkpoint) -> dict:
    """PPO with checkpoints (``save_checkpoint(path, steps)`` writes each one's sidecar); returns
    the training record of the sidecar."""
    from matbp_envs.integrations.callbacks import training_callbacks

    progress, callbacks = training_callbacks(
        args.total_timesteps,
        "agent-step",
        not args.no_progress,
        args.checkpoint_dir,
        args.checkpoint_freq,
        "ppo_consensus",
        save_checkpoint,
    )
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=args.total_timesteps, callback=callbacks, tb_log_name="ppo_consensus")
    train_time, train_cpu = time.perf_counter() - t0, time.process_time() - c0
    print(
        f"trained {model.num_timesteps} agent-steps in {train_time:.1f} s "
        f"({model.num_timesteps / train_time:.0f} agent-steps/s, {train_cpu:.0f} CPU s of this "
        f"process); last rollout cost per agent-slot {progress.rollout_cost:.5g}"
    )
    return {
        "num_timesteps": int(model.num_timesteps),
        "wall_seconds": round(train_time, 2),
        "cpu_seconds": round(train_cpu, 2),
        "last_rollout_cost": progress.rollout_cost,
        "curve": {
            "steps": [h[0] for h in progress.history],
            "rollout_cost": [round(h[1], 6) for h in progress.history],
        },
    }


def evaluate(args, model, network, meta) -> dict:
    """The deterministic policy as a controller of the batched core, beside the references."""
    from matbp_envs.evaluation.comparison import evaluate_controllers
    from matbp_envs.evaluation.tables import format_controller_table, gap_line
    from matbp_envs.integrations.sb3_controller import SB3Controller

    t1 = time.perf_counter()
    controller = SB3Controller(model, network, meta, args.eval_horizon, name="ppo")
    seeds = list(range(args.eval_seed, args.eval_seed + args.eval_seeds))
    rows = evaluate_controllers(network, controller, args.scheduler, seeds, args.eval_horizon, args.eval_burn_in)
    print(
        f"evaluation ({time.perf_counter() - t1:.1f} s): {len(seeds)} runs x {args.eval_horizon} "
        f"slots after {args.eval_burn_in} burn-in, scheduler {args.scheduler}; cost per agent and slot"
    )
    print(format_controller_table(rows))
    references = {r["controller"]: r["gap_to_mfe"] for r in rows[1:] if r["controller"] != "mfe"}
    print(gap_line("MFE", "ppo", rows[0]["gap_to_mfe"], rows[0]["gap_ci95"], references))
    return {
        "seeds": seeds,
        "horizon": args.eval_horizon,
        "burn_in": args.eval_burn_in,
        "scheduler": args.scheduler,
        "results": rows,
    }


def main(argv=None) -> int:
    args, network = parse_args(argv)

    import torch
    from stable_baselines3.common.utils import set_random_seed

    from matbp_envs.integrations.artifacts import model_path, read_artifact, write_artifact

    torch.set_num_threads(args.threads)
    set_random_seed(args.seed)
    try:
        venv, normalization, env_config = make_env(args, network)
    except (ValueError, TypeError) as exc:  # the normalisation's options, checked by the wrapper
        print(f"consensus_ppo.py: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"{network.describe()}; scheduler {args.scheduler}; {args.num_envs} env copies x "
        f"{network.n_agents} agents, horizon {args.horizon}; action scale {list(args.action_scale)}, "
        f"z scale {args.z_scale}, cost scale {args.cost_scale} (knee {args.reward_knee})",
        flush=True,
    )
    if args.n_steps < args.horizon:  # measured at N = 900: 32 of 50 slots ended at +4.2%, 50 at +0.8% to +2.7%
        print(f"note: --n-steps {args.n_steps} < --horizon {args.horizon}: each update sees part of an episode")
    model = make_model(args, venv)
    if args.init:
        init_from(model, args.init, normalization)

    def save(path, training, **extra):  # checkpoints and the model, with their sidecars
        training = {**training, "args": recorded_flags(args)}
        return write_artifact(path, "consensus", network, env_config, normalization, training=training, **extra)

    training = train(args, model, lambda path, steps: save(path, {"num_timesteps": steps}))
    venv.close()

    out = model_path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    save(out, training)
    if args.eval_seeds:
        save(out, training, evaluation=evaluate(args, model, network, read_artifact(out, "consensus")))
    print(f"saved {out} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
