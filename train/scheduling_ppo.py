#!/usr/bin/env python
"""PPO (Stable-Baselines3) on ``matbp/Scheduling-v0``, evaluated against the lower bound.

The env is the native vector env (``SchedulingVectorEnv``, K sub-envs in one numpy batch) behind
``NormalizeSchedulingVector`` (log-scaled AoI, reward -cost/LB with a soft knee: see
``matbp_envs/envs/scheduling_wrappers.py``) and the SB3 adapter.

``--policy agentwise`` (the default) trains
:class:`~matbp_envs.integrations.agentwise.AgentwisePolicy`: one network shared by the agents and
a mean-pooled population summary, whose weights act at any N, C and p. Its recipe: the score
network is first fitted to the greedy-cost index (``--imitate greedy-cost``; ``--imitate whittle``
copies the Whittle index instead, which PPO then leaves as it is); that prior is saved as
``OUT-prior.zip`` and evaluated beside the trained policy. PPO then credits every agent with its
own priced cost (``--credit agent``, :class:`~matbp_envs.integrations.agentwise_ppo.AgentwisePPO`;
``--credit population`` is SB3's one return per slot) and starts with the actor frozen for
``--critic-warmup`` steps (the value function is fitted first, so that the first policy updates
do not follow the advantages of an untrained critic), with a small score noise and a learning
rate that decays to 0. ``--policy mlp`` is SB3's flat ``MlpPolicy``
(its input and output sizes are N: it acts only at the training N). Flags left unset take the
defaults of the chosen policy (``--help`` lists both).

At the end the deterministic policy is evaluated on the batched core beside the reference
schedulers (same seeds, common random numbers), and ``--eval-n-agents`` evaluates an agent-wise
policy again at other N (C = round(alpha N)). The model is saved as ``OUT.zip`` with a sidecar
``OUT.json``; ``matbp evaluate --policies sb3:OUT.zip`` (or ``load_sb3_scheduler``) reloads it.

    python train/scheduling_ppo.py --n-agents 10 --capacity-ratio 0.25 --total-timesteps 2048
"""

from __future__ import annotations

import sys
import time

from matbp_envs.cli.args import (
    MAX_SLOTS,
    TRAIN_SEED_MAX,
    DefaultsHelpFormatter,
    Parser,
    add_network_flags,
    add_training_output_flags,
    check_network_flags,
    check_seed_range,
    check_slots,
    check_training_output_flags,
    float_arg,
    int_arg,
    int_list_arg,
    network_from_args,
    optional_arg,
    recorded_flags,
    require_modules,
    seed_arg,
)

# Defaults of the flags that differ between the two policies (the agent-wise recipe was found by
# measurement at N = 100: see docs/rl.md).
POLICY_DEFAULTS = {
    "agentwise": {
        "total_timesteps": 300_000,  # at N = 10, 1M steps fit N = 10 and lost at N = 100
        "horizon": 256,
        "n_steps": 128,
        "batch_size": 512,
        "n_epochs": 4,
        "learning_rate": 2e-4,
        "lr_schedule": "linear",
        "gamma": 0.98,
        "clip_range": 0.1,
        "log_std_init": -3.5,
        "net_arch": [64, 64],
        "imitate": "greedy-cost",
        "credit": "agent",
        "critic_warmup": 20_480,
    },
    "mlp": {
        "total_timesteps": 1_000_000,
        "horizon": 512,
        "n_steps": 256,
        "batch_size": 512,
        "n_epochs": 10,
        "learning_rate": 3e-4,
        "lr_schedule": "linear",
        "gamma": 0.99,
        "clip_range": 0.2,
        "log_std_init": -0.5,
        "net_arch": [128, 128],
        "imitate": "none",
        "credit": "population",
        "critic_warmup": 0,
    },
}


def _default(name: str) -> str:
    a, m = POLICY_DEFAULTS["agentwise"][name], POLICY_DEFAULTS["mlp"][name]
    show = (lambda v: ",".join(map(str, v))) if isinstance(a, list) else str
    return f"default: agentwise {show(a)}, mlp {show(m)}"


def parse_args(argv=None):
    """The flags, checked (one-line errors, exit status 2), and the network they give."""
    from matbp_envs.envs.scheduling_wrappers import AGE_MODES, REWARD_MODES

    p = Parser(
        prog="scheduling_ppo.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=DefaultsHelpFormatter,
    )
    add_network_flags(p, n_agents=10)

    g = p.add_argument_group("policy")
    g.add_argument(
        "--policy",
        choices=tuple(POLICY_DEFAULTS),
        default="agentwise",
        help="agentwise: shared per-agent network, any N; mlp: SB3's MlpPolicy, the training N only",
    )
    g.add_argument(
        "--net-arch",
        type=int_list_arg(1),
        help="hidden sizes: agentwise the per-agent embedding (its heads get one layer of the "
        f"last size), mlp the MLP ({_default('net_arch')})",
    )
    g.add_argument(
        "--imitate",
        choices=("whittle", "greedy-cost", "none"),
        help=f"agentwise: fit the scores to this index before PPO ({_default('imitate')})",
    )
    g.add_argument("--imitate-epochs", type=int_arg(1), default=2000, help="minibatches of the imitation fit")
    g.add_argument(
        "--credit",
        choices=("agent", "population"),
        help="agentwise: each agent's own priced cost as its advantage (AgentwisePPO) or the "
        f"population's one return (SB3's PPO) ({_default('credit')})",
    )
    g.add_argument(
        "--critic-warmup", type=int_arg(0), help=f"env steps of PPO with the actor frozen ({_default('critic_warmup')})"
    )

    g = p.add_argument_group("training")
    g.add_argument("--seed", type=seed_arg(TRAIN_SEED_MAX), default=0, help="seed of the policy and the training envs")
    g.add_argument(
        "--total-timesteps", type=int_arg(1), help=f"env steps (all sub-envs) ({_default('total_timesteps')})"
    )
    g.add_argument("--num-envs", type=int_arg(1), default=16, help="sub-envs of the vector env")
    g.add_argument("--horizon", type=int_arg(1, MAX_SLOTS), help=f"slots per training episode ({_default('horizon')})")
    g.add_argument("--n-steps", type=int_arg(1), help=f"rollout length per sub-env ({_default('n_steps')})")
    g.add_argument("--batch-size", type=int_arg(1), help=f"minibatch size ({_default('batch_size')})")
    g.add_argument("--n-epochs", type=int_arg(1), help=f"passes over each rollout ({_default('n_epochs')})")
    g.add_argument(
        "--learning-rate",
        type=float_arg(0.0, open_lo=True),
        help=f"Adam step size, at the start under --lr-schedule linear ({_default('learning_rate')})",
    )
    g.add_argument(
        "--lr-schedule",
        choices=("constant", "linear"),
        help=f"linear: decays to 0 over the run ({_default('lr_schedule')})",
    )
    g.add_argument("--gamma", type=float_arg(0.0, 1.0), help=f"discount ({_default('gamma')})")
    g.add_argument("--gae-lambda", type=float_arg(0.0, 1.0), default=0.95, help="lambda of the GAE advantages")
    g.add_argument(
        "--clip-range", type=float_arg(0.0, open_lo=True), help=f"PPO's ratio clip ({_default('clip_range')})"
    )
    g.add_argument("--ent-coef", type=float_arg(0.0), default=0.0, help="entropy bonus coefficient")
    g.add_argument("--vf-coef", type=float_arg(0.0), default=0.5, help="value loss coefficient")
    g.add_argument("--max-grad-norm", type=float_arg(0.0, open_lo=True), default=0.5, help="gradient norm clip")
    g.add_argument(
        "--log-std-init", type=float_arg(), help=f"initial log std of the scores ({_default('log_std_init')})"
    )
    g.add_argument("--threads", type=int_arg(1), default=1, help="torch CPU threads")

    g = p.add_argument_group("normalisation (matbp_envs.envs.scheduling_wrappers)")
    g.add_argument("--age-norm", choices=AGE_MODES, default="log", help="AoI transform")
    g.add_argument("--reward-norm", choices=REWARD_MODES, default="linear", help="reward transform")
    g.add_argument(
        "--reward-knee",
        type=optional_arg(float_arg(0.0, open_lo=True)),
        default=10.0,
        help="knee of the 'linear' reward (or none)",
    )

    add_training_output_flags(p, "runs/scheduling_ppo/model", 100_000, "env steps")

    g = p.add_argument_group("final evaluation (batched core, common random numbers)")
    g.add_argument("--eval-seeds", type=int_arg(1), default=8, help="independent runs")
    g.add_argument("--eval-seed", type=seed_arg(), default=10_000, help="first evaluation seed")
    g.add_argument("--eval-horizon", type=int_arg(1, MAX_SLOTS), default=2000, help="slots averaged per run")
    g.add_argument("--eval-burn-in", type=int_arg(0, MAX_SLOTS), default=200, help="slots discarded first")
    g.add_argument(
        "--eval-policies",
        default="greedy-age,greedy-cost,matbp,whittle",
        help="reference schedulers evaluated beside the policy ('' for none)",
    )
    g.add_argument(
        "--eval-n-agents",
        type=int_list_arg(2),
        default=[],
        help="agentwise: also evaluate at these N, C = round(alpha N), e.g. 900,10000 (default: none)",
    )
    args = p.parse_args(argv)

    for name, value in POLICY_DEFAULTS[args.policy].items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    if args.policy == "mlp" and (args.imitate != "none" or args.eval_n_agents or args.credit != "population"):
        p.error(
            "--imitate, --credit agent and --eval-n-agents need --policy agentwise (an MLP acts at its training N only)"
        )

    check_network_flags(p, args)
    if args.batch_size > args.n_steps * args.num_envs:
        p.error(
            f"--batch-size {args.batch_size} exceeds the rollout size n_steps x num_envs = "
            f"{args.n_steps * args.num_envs}"
        )
    try:
        network = network_from_args(args)
        network.check_relaxed_finite()
        check_seed_range(args.eval_seed, args.eval_seeds, "--eval-seed", "--eval-seeds")
        check_slots(args.eval_burn_in, args.eval_horizon, "--eval-burn-in", "--eval-horizon")
    except (ValueError, TypeError) as exc:
        p.error(str(exc))
    args.eval_policies = [s.strip() for s in args.eval_policies.split(",") if s.strip()]
    try:  # reference names checked before training, not after it
        from matbp_envs.policies.schedulers import as_scheduler

        for name in args.eval_policies:
            as_scheduler(name, network)
    except (ValueError, TypeError) as exc:
        p.error(f"--eval-policies: {exc}")
    check_training_output_flags(p, args)  # before training, not after it
    require_modules(p, ("stable_baselines3", "torch"))
    return args, network


def resized(network, n_agents: int, alpha: float):
    """The trained network's population at another N (C = round(alpha N)): split by the types'
    shares, or by the counts where those shares are no split (a types file's type with count 0
    keeps the default share 1)."""
    import math

    from matbp_envs.model import counts_from_shares, make_network

    shares = [t.share for t in network.types]
    counts = None
    if not math.isclose(sum(shares), 1.0, rel_tol=0, abs_tol=1e-9):
        counts = counts_from_shares(n_agents, [c / network.n_agents for c in network.counts])
    return make_network(
        n_agents=n_agents,
        capacity_ratio=alpha,
        erasure_prob=network.erasure_prob,
        agent_types=network.types,
        counts=counts,
    )


def make_env(args, network):
    """K sub-envs in one batch, normalised, behind the SB3 adapter."""
    from gymnasium.vector import AutoresetMode

    from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
    from matbp_envs.envs.scheduling_wrappers import NormalizeSchedulingVector, SchedulingNormalization
    from matbp_envs.integrations.sb3 import SB3VecEnvAdapter

    venv = SchedulingVectorEnv(
        num_envs=args.num_envs, network=network, horizon=args.horizon, autoreset_mode=AutoresetMode.SAME_STEP
    )
    normalization = SchedulingNormalization.for_env(
        venv, age_mode=args.age_norm, reward_mode=args.reward_norm, knee=args.reward_knee
    )
    return venv, normalization, SB3VecEnvAdapter(NormalizeSchedulingVector(venv, normalization))


def make_model(args, env):
    """The agent-wise policy or the flat MLP, under PPO or its per-agent credit variant."""
    from stable_baselines3 import PPO

    lr = args.learning_rate
    if args.policy == "agentwise":
        from matbp_envs.integrations.agentwise import AgentwisePolicy

        arch = list(args.net_arch)
        policy_class, policy_kwargs = (
            AgentwisePolicy,
            {"embed_arch": arch, "score_arch": arch[-1:], "value_arch": arch[-1:], "log_std_init": args.log_std_init},
        )
    else:
        policy_class, policy_kwargs = "MlpPolicy", {"net_arch": list(args.net_arch), "log_std_init": args.log_std_init}
    algorithm = PPO
    if args.credit == "agent":
        from matbp_envs.integrations.agentwise_ppo import AgentwisePPO as algorithm
    return algorithm(
        policy_class,
        env,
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
        policy_kwargs=policy_kwargs,
        tensorboard_log=args.tensorboard,
        seed=args.seed,
        device="cpu",
        verbose=1 if args.verbose else 0,
    )


def fit_prior(args, model, network, normalization, env_config, out, max_age):
    """The score network fitted to the --imitate index, saved beside OUT as OUT-prior.zip."""
    from matbp_envs.integrations.agentwise import imitate
    from matbp_envs.integrations.artifacts import write_artifact

    c0 = time.process_time()
    fit = imitate(
        model.policy,
        network,
        normalization,
        max_age,
        epochs=args.imitate_epochs,
        seed=args.seed,
        reference=args.imitate,
    )
    prior = out.with_name(out.stem + "-prior.zip")
    model.save(prior)
    training = {"imitation": args.imitate, **fit, "cpu_seconds": round(time.process_time() - c0, 2)}
    write_artifact(prior, "scheduling", network, env_config, normalization, training=training)
    print(
        f"prior: scores fitted to the {args.imitate} index ({fit['states']} states; pairs of agents "
        f"ordered alike: {100 * fit['pair_agreement']:.2f}%); saved {prior}",
        flush=True,
    )
    return prior


def train(args, model, network, env_config, normalization):
    """PPO with checkpoints (zip and sidecar); SB3 always finishes the rollout it started.
    Returns the progress callback."""
    from matbp_envs.integrations.artifacts import write_artifact
    from matbp_envs.integrations.callbacks import training_callbacks

    def save(path, steps):
        training = {"num_timesteps": steps, "args": recorded_flags(args)}
        write_artifact(path, "scheduling", network, env_config, normalization, training=training)

    rollout = args.n_steps * args.num_envs
    progress, callbacks = training_callbacks(
        -(-args.total_timesteps // rollout) * rollout,
        "step",
        not args.no_progress,
        args.checkpoint_dir,
        args.checkpoint_freq,
        "ppo_scheduling",
        save,
    )
    if args.critic_warmup and args.policy == "agentwise":
        from matbp_envs.integrations.agentwise import critic_warmup_callback

        callbacks.append(critic_warmup_callback(args.critic_warmup))
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=args.total_timesteps, callback=callbacks, tb_log_name="ppo_scheduling")
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(
        f"trained {model.num_timesteps} steps in {seconds:.1f} s, {cpu:.1f} CPU s "
        f"({model.num_timesteps / seconds:.0f} steps/s, "
        f"{model.num_timesteps * network.n_agents / seconds:.0f} agent-steps/s); "
        f"last rollout cost {progress.rollout_cost:.4g}"
    )
    return progress


def evaluate(args, model, prior, network, meta, max_age) -> list[dict]:
    """The deterministic policy, its prior and the references on the same seeds, at the
    training N and at every --eval-n-agents."""
    from stable_baselines3 import PPO

    from matbp_envs.evaluation.harness import evaluate_scheduling
    from matbp_envs.evaluation.tables import format_scheduler_table, gap_line
    from matbp_envs.integrations.sb3_scheduler import SB3Scheduler

    seeds = list(range(args.eval_seed, args.eval_seed + args.eval_seeds))
    alpha = (
        args.capacity_ratio
        if args.capacity_ratio is not None
        else (0.25 if args.capacity is None else network.capacity / network.n_agents)
    )
    evaluations = []
    for net in [network] + [resized(network, n, alpha) for n in args.eval_n_agents]:
        t1 = time.perf_counter()
        policies = [SB3Scheduler(model, net, meta, max_age, name="ppo")]
        if prior is not None:
            policies.append(SB3Scheduler(PPO.load(prior, device="cpu"), net, meta, max_age, name="prior"))
        bound, rows = evaluate_scheduling(
            net, [*policies, *args.eval_policies], seeds, args.eval_horizon, args.eval_burn_in, max_age
        )
        print(
            f"evaluation at {net.describe()}: {len(seeds)} seeds x {args.eval_horizon} slots after "
            f"{args.eval_burn_in} burn-in ({time.perf_counter() - t1:.1f} s); lower bound LB = {bound:.5g}"
        )
        print(format_scheduler_table(bound, rows))
        print("agent-slots at the AoI cap: " + ", ".join(f"{r.policy} {r.runs.saturated}" for r in rows))
        print(
            gap_line("LB", "ppo", rows[0].gap_to_bound, rows[0].gap_ci95, {r.policy: r.gap_to_bound for r in rows[1:]})
        )
        evaluations.append(
            {
                "n_agents": net.n_agents,
                "capacity": net.capacity,
                "lower_bound": bound,
                "seeds": seeds,
                "horizon": args.eval_horizon,
                "burn_in": args.eval_burn_in,
                "results": [r.as_dict() for r in rows],
            }
        )
    return evaluations


def main(argv=None) -> int:
    args, network = parse_args(argv)

    import torch

    from matbp_envs.integrations.artifacts import model_path, read_artifact, sidecar_env, write_artifact
    from matbp_envs.theory.relaxed import relaxed_solution

    torch.set_num_threads(args.threads)
    venv, normalization, env = make_env(args, network)
    env_config = sidecar_env(venv.problem_spec)
    print(
        f"{network.describe()}; LB = {relaxed_solution(network).lower_bound:.5g}; {args.num_envs} envs x "
        f"horizon {args.horizon}; age {args.age_norm}, reward {args.reward_norm} (knee {args.reward_knee})",
        flush=True,
    )
    model = make_model(args, env)
    out = model_path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    t0, c0 = time.perf_counter(), time.process_time()  # the record's times include the prior's fit
    prior = None
    if args.imitate != "none":
        prior = fit_prior(args, model, network, normalization, env_config, out, venv.max_age)
    progress = train(args, model, network, env_config, normalization)

    model.save(out)
    training = {
        "num_timesteps": int(model.num_timesteps),
        "wall_seconds": round(time.perf_counter() - t0, 2),
        "cpu_seconds": round(time.process_time() - c0, 2),
        "args": recorded_flags(args),
        "curve": {
            "steps": [h[0] for h in progress.history],
            "rollout_cost": [round(h[1], 6) for h in progress.history],
        },
    }
    write_artifact(out, "scheduling", network, env_config, normalization, training=training)
    evaluations = evaluate(args, model, prior, network, read_artifact(out, "scheduling"), venv.max_age)
    evaluation = {**evaluations[0], "other_sizes": evaluations[1:]}
    write_artifact(out, "scheduling", network, env_config, normalization, training=training, evaluation=evaluation)
    print(f"saved {out} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
