"""The ``matbp`` command: bounds, evaluation, reproduction of the paper, epsilon-Nash."""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import re
import sys
import warnings
from collections.abc import Sequence

import numpy as np

from matbp_envs.cli.args import (
    MAX_AGENT_RUNS,
    MAX_AGENTS,
    MAX_SEEDS,
    MAX_SLOTS,
    MAX_WORKERS,
    Parser,
    add_network_flags,
    add_types_flags,
    check_output_dir,
    check_output_paths,
    check_seed_range,
    check_slots,
    erasure_from_args,
    float_arg,
    int_arg,
    int_list_arg,
    network_from_args,
    seed_arg,
)
from matbp_envs.evaluation.text import fixed
from matbp_envs.model import PRESETS

__all__ = ["main"]


def _fmt(x: float | None, spec: str = ".4g") -> str:
    return "n/a" if x is None else format(x, spec)


def _strict(value):
    """``value`` with every NaN or infinity (undefined: a slope through one N, a type with no
    agent) as None, so that the JSON printed is JSON."""
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _print_json(data: dict) -> None:
    print(json.dumps(_strict(data), allow_nan=False))


def _write_csv(path: str, rows: list[dict]) -> None:
    """Write ``rows`` to ``path`` whole or not at all (through a symlink to its target)."""
    from matbp_envs.evaluation.store import write_csv

    write_csv(path, list(rows[0]), rows)


def _cmd_bound(args) -> int:
    from matbp_envs.theory.relaxed import relaxed_solution

    net = network_from_args(args)
    sol = relaxed_solution(net)
    if args.json:
        _print_json(
            {
                "network": net.describe(),
                "lower_bound": sol.lower_bound,
                "multiplier": sol.multiplier,
                "types": [
                    {
                        "type": t.label,
                        "agents": int(c),
                        "erasure_prob": float(q),
                        "threshold": int(k),
                        "boundary_prob": float(e),
                        "attempt_rate": float(r),
                        "relaxed_cost": float(j),
                    }
                    for t, c, q, k, e, r, j in zip(
                        net.types,
                        net.counts,
                        net.erasure_probs,
                        sol.thresholds,
                        sol.boundary_prob,
                        sol.attempt_rates,
                        sol.type_costs,
                    )
                ],
            }
        )
        return 0
    print(net.describe())
    print(f"lower bound LB = {sol.lower_bound:.6g} (cost per agent and slot), lambda* = {sol.multiplier:.6g}")
    print(f"{'type':>10} {'agents':>7} {'p':>6} {'kappa':>6} {'eta':>8} {'rate':>8} {'cost':>10}")
    for t, c, q, k, e, r, j in zip(
        net.types, net.counts, net.erasure_probs, sol.thresholds, sol.boundary_prob, sol.attempt_rates, sol.type_costs
    ):
        print(f"{t.label:>10} {c:>7d} {q:>6.4g} {k:>6d} {e:>8.4f} {r:>8.4f} {j:>10.4f}")
    print("policy: attempt if tau > kappa; at tau == kappa attempt with probability eta")
    print("rate: attempts per slot of one agent of the type (the rates times the agents sum to C)")
    return 0


def _cmd_evaluate_scheduling(args) -> int:
    from matbp_envs.envs.spec import SchedulingSpec
    from matbp_envs.evaluation.harness import evaluate_scheduling

    spec = SchedulingSpec(network_from_args(args), horizon=args.horizon, core=args.core)
    net, names = spec.network, args.policy_names
    seeds = list(range(args.seed, args.seed + args.seeds))
    bound, rows = evaluate_scheduling(
        spec,
        names,
        seeds,
        burn_in=args.burn_in,
        workers=args.workers,
        store=args.run_store,
        progress=show_progress(args),
    )
    paired = _paired_gaps(rows, args.paired_to, bound)
    if args.csv:
        _write_csv(
            args.csv,
            [
                dict(
                    policy=r.policy,
                    seed=int(s),
                    mean_cost=float(c),
                    attempts_per_slot=float(a),
                    lower_bound=bound,
                    horizon=args.horizon,
                    burn_in=args.burn_in,
                )
                for r in (row.runs for row in rows)
                for s, c, a in zip(r.seeds, r.mean_cost, r.attempts_per_slot)
            ],
        )
    if args.json:
        _print_json(
            {
                "network": net.describe(),
                "lower_bound": bound,
                "seeds": args.seeds,
                "horizon": args.horizon,
                "burn_in": args.burn_in,
                "results": [r.as_dict() for r in rows],
                **({"paired_to": args.paired_to, "paired": paired} if paired else {}),
            }
        )
        return 0
    print(f"{net.describe()}; {args.seeds} seeds x {args.horizon} slots after {args.burn_in} burn-in")
    print(f"lower bound LB = {bound:.5g}")
    print(
        f"{'policy':>14} {'mean cost':>11} {'95% CI':>9} {'gap to LB':>10} {'+/-':>7} {'attempts/slot':>14}"
        f" {'at cap':>7}"
    )
    for r in rows:
        note = "" if r.feasible else "  infeasible: C not enforced"
        print(
            f"{r.policy:>14} {r.cost.mean:>11.5g} {_fmt(r.cost.ci95):>9} {fixed(r.gap_to_bound):>9}% "
            f"{fixed(r.gap_ci95):>7} {r.attempts_per_slot:>14.3f} {r.runs.saturated:>7}{note}"
        )
    if paired:
        print(f"paired to {args.paired_to} on the same seeds (mean cost difference in % of LB, 95% half-width):")
        for g in paired:
            print(f"{g['policy']:>14} {fixed(g['gap'], 3, signed=True):>9}% {fixed(g['ci95'], 3):>7}")
    return 0


def _paired_gaps(rows, reference: str | None, bound: float) -> list[dict]:
    """Every other policy's mean per-run cost difference to ``reference``, in percent of the
    bound, with the 95% half-width of the paired interval (None for one run)."""
    from matbp_envs.evaluation.stats import paired_gap

    if reference is None:
        return []
    ref = next(r for r in rows if r.policy == reference).runs.mean_cost
    gaps = [(r.policy, paired_gap(r.runs.mean_cost, ref, bound)) for r in rows if r.policy != reference]
    return [{"policy": name, "gap": gap, "ci95": half} for name, (gap, half) in gaps]


def _float_list(text: str | None, name: str):
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"{name} must be a comma-separated list of numbers, got {text!r}") from None
    if not all(np.isfinite(values)):
        raise ValueError(f"{name} must be finite, got {text!r}")
    return values[0] if len(values) == 1 else values


def _cmd_evaluate_consensus(args) -> int:
    import warnings

    from matbp_envs.envs.spec import ConsensusSpec
    from matbp_envs.evaluation.harness import evaluate_consensus
    from matbp_envs.theory.mfe import AssumptionWarning

    spec = ConsensusSpec.from_kwargs(
        network=network_from_args(args),
        horizon=args.horizon,
        scheduler=args.scheduler,
        x0_mean=_float_list(args.x0_mean, "--x0-mean"),
        x0_std=_float_list(args.x0_std, "--x0-std"),
        core=args.core,
    )
    net = spec.network
    seeds = list(range(args.seed, args.seed + args.seeds))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", AssumptionWarning)
        result = evaluate_consensus(
            spec,
            controller=args.controller,
            seeds=seeds,
            burn_in=args.burn_in,
            workers=args.workers,
            store=args.run_store,
            progress=show_progress(args),
        )
    if args.csv:
        _write_csv(
            args.csv,
            [
                dict(
                    scheduler=result.scheduler,
                    controller=result.controller,
                    seed=s,
                    mean_cost=float(c),
                    horizon=args.horizon,
                    burn_in=args.burn_in,
                )
                for s, c in zip(seeds, result.run_costs)
            ],
        )
    notes = [str(w.message) for w in caught if issubclass(w.category, AssumptionWarning)]
    if args.json:
        _print_json(
            {
                "network": net.describe(),
                "runs": args.seeds,
                "horizon": args.horizon,
                "burn_in": args.burn_in,
                "warnings": notes,
                "results": [result.as_dict()],
            }
        )
        return 0
    c = result.cost
    print(
        f"{net.describe()}; {args.seeds} runs x {args.horizon} slots; scheduler {result.scheduler}, "
        f"controller {result.controller}"
    )
    for n in notes:
        print(f"note: {n}")
    print("average cost per agent and slot over the horizon, across runs:")
    print(
        f"  median {c.median:.6g}  quartiles [{c.q25:.6g}, {c.q75:.6g}]  mean {c.mean:.6g} "
        f"+/- {_fmt(c.ci95)} (95% CI)  attempts/slot {result.attempts_per_slot:.2f}"
    )
    if not result.feasible:
        print(f"  infeasible: C not enforced (up to {result.max_attempts} attempts in a slot, C = {net.capacity})")
    return 0


EVALUATE_BUDGET = {"scheduling": (2000, 200), "consensus": (500, 0)}  # default horizon, burn-in
SCHEDULING_POLICIES = "matbp,matbp-wc,whittle,greedy-age,greedy-cost,round-robin,random,relaxed"
# flags of one env only, with their defaults there (None in the parser, so that given is given)
ENV_FLAGS = {
    "scheduling": {"policies": SCHEDULING_POLICIES, "paired_to": None},
    "consensus": {"scheduler": "matbp", "controller": "mfe", "x0_mean": None, "x0_std": None},
}


def _check_env_flags(args) -> None:
    """Refuse the flags of the other env (given, not defaulted); fill in this env's defaults."""
    for env, flags in ENV_FLAGS.items():
        for dest, default in flags.items():
            value = getattr(args, dest)
            if env != args.env and value is not None:
                raise ValueError(
                    f"--{dest.replace('_', '-')} {value!r} applies to --env {env} only, not to --env {args.env}"
                )
            if env == args.env and value is None:
                setattr(args, dest, default)


def check_core(core: str | None) -> None:
    """ValueError unless the core asked for (``--core`` or ``MATBP_CORE``) can run."""
    from matbp_envs.core.backend import resolve_backend

    if core is not None or os.environ.get("MATBP_CORE"):
        try:
            resolve_backend(core)
        except ValueError as exc:
            flag = f"--core {core}" if core is not None else f"MATBP_CORE={os.environ['MATBP_CORE']}"
            raise ValueError(f"{flag}: {exc}".replace("use core='numpy'", "use --core numpy")) from None


def _check_evaluate(args) -> None:
    _check_env_flags(args)
    horizon, burn_in = EVALUATE_BUDGET[args.env]
    args.horizon = horizon if args.horizon is None else args.horizon
    args.burn_in = burn_in if args.burn_in is None else args.burn_in
    check_slots(args.burn_in, args.horizon)
    check_seed_range(args.seed, args.seeds, "--seed", "--seeds")
    if args.seeds * args.n_agents > MAX_AGENT_RUNS:
        raise ValueError(
            f"--seeds {args.seeds} x --n-agents {args.n_agents} agent-runs exceed the limit of "
            f"{MAX_AGENT_RUNS} simulated at once"
        )
    outputs = [(f, p) for f, p in (("--store", args.store), ("--csv", args.csv)) if p is not None]
    check_output_paths(outputs)
    check_core(args.core)
    flags = ("--policies", "--paired-to") if args.env == "scheduling" else ("--scheduler", "--controller")
    sb3 = [f for f in flags if "sb3:" in (getattr(args, f[2:].replace("-", "_")) or "")]
    if sb3 and importlib.util.find_spec("stable_baselines3") is None:
        raise ValueError(f"{sb3[0]} sb3:PATH needs stable-baselines3: pip install 'matbp-envs[train]'")
    if args.env == "scheduling":
        _resolve_policies(args)
    else:
        _resolve_consensus(args)
    if args.store is not None:
        from matbp_envs.evaluation.store import check_store_writable

        check_store_writable(args.store)


def _resolve_policies(args) -> None:
    """The scheduling policies, resolved (names checked, models loaded) before any work."""
    from matbp_envs.policies.schedulers import as_scheduler

    names = [s.strip() for s in args.policies.split(",") if s.strip()]
    if not names:
        raise ValueError("--policies must name at least one policy")
    if args.paired_to is not None and args.paired_to not in names:
        raise ValueError(f"--paired-to {args.paired_to!r} must be one of the --policies, got {names}")
    net = network_from_args(args)
    for name in names:
        as_scheduler(name, net)
    args.policy_names = names


def _resolve_consensus(args) -> None:
    """The game's scheduler and controller resolved before any work (an MFE takes milliseconds;
    the command reports its warnings itself)."""
    from matbp_envs.policies.controllers import make_controller
    from matbp_envs.policies.schedulers import as_scheduler
    from matbp_envs.theory.mfe import AssumptionWarning

    net = network_from_args(args)
    as_scheduler(args.scheduler, net)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        make_controller(args.controller, net, args.burn_in + args.horizon)


def _cmd_evaluate(args) -> int:
    from matbp_envs.cli.interrupt import run_interruptible
    from matbp_envs.evaluation.store import RunStore

    command = _cmd_evaluate_scheduling if args.env == "scheduling" else _cmd_evaluate_consensus
    if args.store is None:
        args.run_store = None
        return run_interruptible(
            "matbp", lambda: command(args), "no run was kept: add --store PATH to keep the finished ones"
        )
    with RunStore(args.store) as args.run_store:
        return run_interruptible(
            "matbp",
            lambda: command(args),
            f"the finished runs are kept in {args.store}: run the same command again to resume",
        )


def _cmd_nash(args) -> int:
    import warnings

    from matbp_envs.theory.mfe import AssumptionWarning
    from matbp_envs.theory.nash import centralised_exploitability, exploitability

    params = _nash_params(args)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)  # the MFE's residual is what counts
        try:
            if args.information == "centralised":
                res = centralised_exploitability(params, args.n_agents)
            else:
                res = exploitability(params, args.n_agents, horizon=args.horizon, information=args.information)
        except np.linalg.LinAlgError as exc:  # the solvers' own words, which name no type
            raise ValueError(
                f"the mean-field equilibrium of these types cannot be computed (linear algebra: {_one_line(exc)}); "
                "try other --types"
            ) from None
    if args.json:
        _print_json(
            {
                "n_agents": list(res.n_agents),
                "types": list(res.type_labels),
                "epsilon": res.epsilon.tolist(),
                "cost_mfe": res.cost_mfe.tolist(),
                "slopes": res.slopes.tolist(),
                "slope_max": res.slope_max,
                "information": res.information,
                "horizon": res.horizon,
            }
        )
        return 0
    print(res.table())
    if not math.isfinite(res.slope_max):
        print("no decay slope: it needs two or more N's with a positive exploitability")
        return 0
    verdict = "faster than" if res.slope_max < -0.5 else "no faster than"
    print(f"measured decay ~ N^{res.slope_max:.2f}: {verdict} the paper's O(1/sqrt(min N_phi)) bound")
    return 0


def _nash_params(args) -> dict:
    """make_network keywords for the nash command: the preset or the types file's types (a file's
    counts as shares: the command sets N itself) and their links."""
    ts = args.types
    types = PRESETS["paper" if args.preset is None else args.preset]() if ts is None else ts.types
    erasure = erasure_from_args(args, types)  # one p, or one per type of the file
    if ts is not None and ts.counts is not None:  # a type with count 0 leaves the game, and its p
        types = tuple(t.replace(share=c / ts.n_agents) for t, c in zip(ts.types, ts.counts) if c)
        if isinstance(erasure, list):
            erasure = [q for q, c in zip(erasure, ts.counts) if c]
    return dict(capacity_ratio=args.capacity_ratio, erasure_prob=erasure, agent_types=types)


def _check_reproduce(args) -> None:
    check_output_dir(args.out, "--out")
    check_core(args.core)
    if args.parallel_backend == "ray" and importlib.util.find_spec("ray") is None:
        raise ValueError("--parallel-backend ray needs ray: pip install 'matbp-envs[ray]'")


def _cmd_reproduce(args) -> int:
    from matbp_envs.cli.interrupt import run_interruptible
    from matbp_envs.evaluation.reproduce import ReproduceConfig, reproduce, store_path

    cfg = ReproduceConfig(
        quick=args.quick,
        seeds=args.seeds,
        workers=args.workers,
        parallel_backend=args.parallel_backend,
        progress=show_progress(args),
        core=args.core,
    )
    store = store_path(args.out, cfg)

    def work() -> int:
        print(reproduce(args.name, args.out, cfg))
        print(f"CSV and PNG files in {args.out}, every run in {store}")
        return 0

    return run_interruptible(
        "matbp", work, f"the finished runs are kept in {store}: run the same command again to resume"
    )


def _check_benchmark(args) -> None:
    """One mode of three (run, --verify, --leaderboard), its flags only, everything resolved
    before any work."""
    from matbp_envs.evaluation import benchmark as bm

    modes = [
        m
        for m, given in (("SUITE", args.suite), ("--verify", args.verify), ("--leaderboard", args.leaderboard))
        if given
    ]
    if len(modes) != 1:
        raise ValueError(
            "give a SUITE with --policy, --verify RESULTS.json or --leaderboard FOLDER"
            + (f", not {' and '.join(modes)}" if modes else "")
        )
    only = {
        "SUITE": ("policy", "tasks", "quick", "store"),
        "--verify": ("samples", "sample_seed"),
        "--leaderboard": (),
    }
    for mode, flags in only.items():
        for dest in flags:
            value = getattr(args, dest)
            if mode != modes[0] and value not in (None, False):
                raise ValueError(f"--{dest.replace('_', '-')} applies to {mode} only, not to {modes[0]}")
    if modes[0] != "--leaderboard":
        check_core(args.core)
    if args.suite:
        args.bench_suite = bm.load_suite(args.suite)
        if args.policy is None:
            raise ValueError(f"matbp benchmark {args.suite} needs --policy NAME, sb3:PATH or module:function")
        if "sb3:" in args.policy and importlib.util.find_spec("stable_baselines3") is None:
            raise ValueError("--policy sb3:PATH needs stable-baselines3: pip install 'matbp-envs[train]'")
        args.bench_policy = bm.resolve_policy(args.policy)
        names = None if args.tasks is None else [t.strip() for t in args.tasks.split(",") if t.strip()]
        if names is not None and not names:
            raise ValueError("--tasks must name at least one task")
        args.task_names = names
        args.bench_suite.select(names, args.bench_policy.kind, args.quick)  # names checked now
        args.out = args.out or f"{args.suite}-{_slug(args.policy)}{'-quick' if args.quick else ''}.json"
        outputs = [(f, p) for f, p in (("--out", args.out), ("--store", args.store)) if p is not None]
        check_output_paths(outputs)
        if args.store is not None:
            from matbp_envs.evaluation.store import check_store_writable

            check_store_writable(args.store)
    elif args.verify:
        args.bench_results = bm.read_results(args.verify)
        bm.load_suite(args.bench_results["suite"])
        if args.out is not None:
            raise ValueError("--out applies to a SUITE run and to --leaderboard, not to --verify")
    else:
        folder = args.leaderboard
        if not os.path.isdir(folder):
            raise ValueError(f"--leaderboard {folder}: not a folder of results files")
        files = sorted(f for f in os.listdir(folder) if f.endswith(".json"))
        if not files:
            raise ValueError(f"--leaderboard {folder}: no results files (*.json) there")
        args.bench_files = [os.path.join(folder, f) for f in files]
        args.bench_all = [(f, bm.read_results(f)) for f in args.bench_files]
        if args.out is not None:
            check_output_paths([("--out", args.out)])


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", os.path.basename(text.rstrip("/"))).strip("-") or "policy"


def _cmd_benchmark(args) -> int:
    from matbp_envs.evaluation import benchmark as bm
    from matbp_envs.evaluation.store import atomic_write

    if args.verify:
        return _verify(args, bm)
    if args.leaderboard:
        out = args.out
        base = os.path.dirname(os.path.abspath(out)) if out else os.getcwd()
        rel = [(os.path.relpath(os.path.abspath(f), base), d) for f, d in args.bench_all]
        command = "matbp benchmark --leaderboard " + args.leaderboard + (f" --out {out}" if out else "")
        page = bm.leaderboard(rel, command, args.leaderboard.rstrip("/")) + "\n"
        if out is None:
            print(page, end="")
        else:
            atomic_write(out, page)
            print(f"{out}: {len(rel)} results files")
        return 0
    from matbp_envs.cli.interrupt import run_interruptible
    from matbp_envs.evaluation.store import RunStore

    suite, policy = args.bench_suite, args.bench_policy
    print(f"{suite.name}{' (quick)' if args.quick else ''}: policy {policy.spec}")
    _benchmark_header()

    def work(store) -> int:
        data = bm.run_benchmark(
            suite, policy, args.task_names, args.quick, args.workers, args.core, store, progress=_benchmark_row
        )
        atomic_write(args.out, json.dumps(_strict(data), indent=1, allow_nan=False) + "\n")
        _benchmark_footer(data)
        print(f"results in {args.out}; check them with: matbp benchmark --verify {args.out}")
        return 0

    if args.store is None:
        return run_interruptible(
            "matbp", lambda: work(None), "no run was kept: add --store PATH to keep the finished ones"
        )
    with RunStore(args.store) as store:
        return run_interruptible(
            "matbp",
            lambda: work(store),
            f"the finished runs are kept in {args.store}: run the same command again to resume",
        )


def _benchmark_header() -> None:
    print(
        f"{'task':>20} {'runs':>5} {'mean cost':>10} {'yardstick':>10} {'gap':>9} {'+/-':>7} "
        f"{'paired':>9} {'+/-':>7} {'seconds':>8}"
    )


def _benchmark_row(r: dict) -> None:
    y = r["yardstick"]
    label = {"lower_bound": "LB", "optimum": "OPT"}.get(y["name"], y["name"])
    note = "" if r["feasible"] else "  infeasible: C not enforced"
    print(
        f"{r['task']:>20} {len(r['costs']):>5} {r['mean']:>10.5g} {label + ' ' + format(y['value'], '.5g'):>10} "
        f"{fixed(r['gap'], 3, signed=True):>8}% {fixed(r['gap_ci95'], 3):>7} "
        f"{fixed(r['paired_difference'], 3, signed=True):>8}% {fixed(r['paired_ci95'], 3):>7} {r['seconds']:>8.1f}{note}",
        flush=True,
    )


def _benchmark_footer(data: dict) -> None:
    ref = data["tasks"][0]["reference"]
    for metric, label in (("gap", "gap to the yardstick"), ("paired_difference", f"paired difference to {ref}")):
        a = data["aggregate"][metric]
        lo, hi = a["iqm_ci95"]
        iqm = fixed(a["iqm"], 3, signed=True)
        print(
            f"over {data['aggregate']['tasks']} tasks, {label}: IQM {iqm}% [{fixed(lo, 3)}, {fixed(hi, 3)}] (95% bootstrap)"
        )
    print(
        f"{data['seconds']:.1f} s ({data['cpu_seconds']:.1f} CPU-s in this process), core {data['core']}, {data['cpu_level']}"
    )


def _verify(args, bm) -> int:
    import time

    data = args.bench_results
    t0 = time.perf_counter()
    report = bm.verify_results(
        data, 2 if args.samples is None else args.samples, args.sample_seed, args.workers, args.core
    )
    for note in report.notes:
        print(f"note: {note}")
    print(
        f"{args.verify}: {data['suite']}{' (quick)' if data['quick'] else ''}, policy {data['policy']}: "
        f"{report.runs} runs recomputed (seeds per task: {', '.join(report.checked) or 'none'}), every statistic recomputed "
        f"from the recorded costs, in {time.perf_counter() - t0:.1f} s"
    )
    if report.ok:
        print("verified: every recomputed run matches bit for bit and every statistic follows from the costs")
        return 0
    for f in report.failures:
        print(f"mismatch: {f}")
    print(f"NOT verified: {len(report.failures)} mismatches")
    return 1


def show_progress(args) -> bool:
    """A progress bar on stderr: at a terminal, unless --quiet."""
    try:
        return not args.quiet and sys.stderr.isatty()
    except (AttributeError, ValueError):  # stderr replaced or closed
        return False


def add_quiet_flag(p, *aliases: str) -> None:
    p.add_argument(
        "-q",
        "--quiet",
        *aliases,
        dest="quiet",
        action="store_true",
        help="no progress bar (there is none either when stderr is not a terminal)",
    )


def add_core_flag(p) -> None:
    p.add_argument(
        "--core",
        choices=("numba", "numpy"),
        default=None,
        help="the simulation core: numba (compiled, the default when installed: pip install "
        "'matbp-envs[fast]') or numpy (the reference); both give the same results",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="matbp", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)

    p = sub.add_parser("bound", help="lower bound, lambda* and thresholds of the relaxed problem")
    add_network_flags(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_bound)

    p = sub.add_parser("evaluate", help="run policies and report cost, CI and gap to the bound")
    p.add_argument("--env", choices=("scheduling", "consensus"), default="scheduling")
    add_network_flags(p)
    p.add_argument("--scheduler", help="consensus: the BS scheduler (default: matbp)")
    p.add_argument("--controller", help="consensus: mfe, zero, or sb3:PATH (default: mfe)")
    p.add_argument(
        "--x0-mean", help="consensus: initial mean, one value or one per type (comma-separated; default: the types')"
    )
    p.add_argument("--x0-std", help="consensus: initial std, one value or one per type (default: the types')")
    p.add_argument(
        "--policies",
        help=f"scheduling: comma-separated scheduler names, or sb3:PATH (default: {SCHEDULING_POLICIES})",
    )
    p.add_argument("--seeds", "--runs", dest="seeds", type=int_arg(1, MAX_SEEDS), default=10, help="independent runs")
    p.add_argument("--seed", type=seed_arg(), default=0, help="first seed")
    p.add_argument(
        "--horizon", type=int_arg(1, MAX_SLOTS), help="slots averaged per run (default: scheduling 2000, consensus 500)"
    )
    p.add_argument(
        "--burn-in", type=int_arg(0, MAX_SLOTS), help="slots discarded first (default: scheduling 200, consensus 0)"
    )
    p.add_argument(
        "--paired-to",
        metavar="POLICY",
        help="scheduling: also print every policy's paired gap to this one of --policies (same seeds)",
    )
    p.add_argument("--workers", type=int_arg(1, MAX_WORKERS), default=1, help="worker processes (joblib)")
    add_core_flag(p)
    p.add_argument("--csv", help="write one row per run to this CSV file")
    p.add_argument(
        "--store",
        metavar="PATH",
        help="keep every run in this SQLite results store; a rerun computes only the runs it lacks",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_quiet_flag(p)
    p.set_defaults(func=_cmd_evaluate, check=_check_evaluate)

    p = sub.add_parser(
        "benchmark",
        help="the frozen benchmark: run a policy on a suite, verify a results file, make the leaderboard",
        description="Run a policy on a frozen suite (matbp benchmark SUITE --policy P), check a results "
        "file (matbp benchmark --verify FILE) or render the leaderboard (matbp benchmark --leaderboard FOLDER).",
    )
    p.add_argument("suite", nargs="?", help="the suite, e.g. matbp-bench-v1")
    p.add_argument(
        "--policy", help="a scheduler or controller name, sb3:PATH, or module:function (a factory of the task)"
    )
    p.add_argument("--tasks", help="comma-separated task names (default: every task of the policy's kind)")
    p.add_argument("--quick", action="store_true", help="2 seeds x 60 slots per task: a smoke test, not the benchmark")
    p.add_argument("--out", help="the results file (default SUITE-POLICY.json), or the leaderboard page")
    p.add_argument("--store", metavar="PATH", help="keep every run in this results store (a rerun resumes)")
    p.add_argument("--verify", metavar="RESULTS.json", help="recompute a random subset of a results file's runs")
    p.add_argument(
        "--samples",
        type=int_arg(0, MAX_SEEDS),
        help="--verify: seeds recomputed per task (default 2; 0: the statistics only, in seconds)",
    )
    p.add_argument("--sample-seed", type=seed_arg(), help="--verify: seed of the choice of seeds (default: random)")
    p.add_argument("--leaderboard", metavar="FOLDER", help="render the leaderboard of the results files in FOLDER")
    p.add_argument("--workers", type=int_arg(1, MAX_WORKERS), default=1, help="worker processes (joblib)")
    add_core_flag(p)
    p.set_defaults(func=_cmd_benchmark, check=_check_benchmark)

    p = sub.add_parser("nash", help="exploitability (epsilon-Nash) of the MFE policy against N")
    add_types_flags(p)
    p.add_argument(
        "--n-agents",
        "--ns",
        dest="n_agents",
        type=int_list_arg(2, MAX_AGENTS, distinct=True),
        default=[9, 30, 90, 300, 900],
        help="comma-separated different N's (C = round(alpha N) for each)",
    )
    p.add_argument("--capacity-ratio", type=float_arg(0.0, 1.0, open_lo=True, open_hi=True), default=0.45, help="alpha")
    p.add_argument("--horizon", type=int_arg(1, MAX_SLOTS), default=500, help="window T (full, decoder)")
    p.add_argument(
        "--information",
        choices=("decoder", "full", "centralised"),
        default="decoder",
        help="what a deviating agent sees: its decoder estimate and AoI; its own state; "
        "or everybody's states (the paper's I^C; stationary fluctuation part)",
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_nash)

    p = sub.add_parser(
        "reproduce",
        help="reproduce the paper's figures (CSV + PNG, resumable)",
        description="Reproduce the paper's figures. Every run is kept in OUT/results.sqlite "
        "under its full configuration and seed; the CSVs are exports of it, so "
        "an interrupted or changed run computes only the runs it lacks.",
    )
    p.add_argument("name", help="fig1, fig2-capacity, fig2-erasure, heterogeneity or all")
    p.add_argument("--out", default="out", help="output directory: the CSVs, the PNGs and results.sqlite")
    p.add_argument("--quick", action="store_true", help="a small version in seconds")
    p.add_argument("--seeds", type=int_arg(2, MAX_SEEDS), help="runs per point")
    p.add_argument("--workers", type=int_arg(1, MAX_WORKERS), default=1, help="worker processes (joblib)")
    p.add_argument(
        "--parallel-backend",
        "--backend",  # its old name
        dest="parallel_backend",
        default="loky",
        choices=("loky", "ray"),
        help="joblib's backend for --workers > 1; ray needs the ray extra and a running or local cluster "
        "(--backend: the old name of this flag)",
    )
    add_core_flag(p)
    add_quiet_flag(p, "--no-progress")  # its name before --quiet
    p.set_defaults(func=_cmd_reproduce, check=_check_reproduce)
    return parser


# library advice that names no flag, as what a user of the command can do
_CLI_ADVICE = (
    (
        " (use tail='truncate' for a finite horizon)",
        "; the game plays the stationary MFE, so these types have no equilibrium policy: change "
        "the types (--types, --preset), e.g. so that A is stable (rho(A) < 1) for some type",
    ),
)


# SciPy's own words inside the MFE's messages: they name nothing the user gave
_SOLVER_TEXT = re.compile(r"the DARE has no stabilising solution \([^)]*\); check that \(A, Q\^\(1/2\)\) has no")
_SOLVER_ADVICE = (
    "the control problem (DARE) has no stabilising solution: give the type a positive definite Q "
    "in the --types file, or make sure (A, Q^(1/2)) has no"
)


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, MemoryError):
        return "out of memory: try a smaller --n-agents, --seeds or --horizon"
    text = " ".join(str(exc).split()) or type(exc).__name__
    for library, cli in _CLI_ADVICE:
        text = text.replace(library, cli)
    return _SOLVER_TEXT.sub(_SOLVER_ADVICE, text)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``matbp`` with ``argv`` (default: the command line); returns the exit status.

    Failures are one line on stderr and status 2; the flags are checked before any work starts.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a bad flag already reported in one line
        return exc.code if isinstance(exc.code, int) else 2
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        return _run(args)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning as one line on stderr (no source location: the user did not write it)."""
    print(f"matbp: warning: {' '.join(str(message).split())}", file=sys.stderr)


def _run(args) -> int:
    try:
        if hasattr(args, "resolve_network"):  # a types file's counts fix N before the checks
            args.resolve_network(args)
        if hasattr(args, "check"):
            args.check(args)
        code = args.func(args)
        sys.stdout.flush()  # a closed pipe fails here, inside the handler below
        return code
    except (ValueError, TypeError, OSError, OverflowError, MemoryError, ImportError) as exc:
        if isinstance(exc, BrokenPipeError):  # the reader went away (| head): nothing to report
            _silence_stdout()
            return 1
        print(f"matbp: error: {_one_line(exc)}", file=sys.stderr)
        return 2


def _silence_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's final flush does not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass


if __name__ == "__main__":
    sys.exit(main())
