"""A frozen benchmark: versioned suites of tasks, results files, their verification, a leaderboard.

A suite (``suites/NAME.toml`` in this package, e.g. ``matbp-bench-v1``) names its tasks, each
with its network, horizon, burn-in, runs and test seeds. :func:`run_benchmark` evaluates one
policy on the tasks of its kind through the evaluation harness, beside the task's reference
(``whittle`` for scheduling, ``mfe`` for the game) on the same seeds, and returns a results
record (JSON); :func:`verify_results` recomputes a random subset of a record's runs and every
statistic in it; :func:`leaderboard` renders records as a Markdown page. See
``docs/benchmark-protocol.md``.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import re
import subprocess
import sys
import time
import warnings
from dataclasses import asdict, dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np

from matbp_envs.evaluation.harness import evaluate_consensus, evaluate_scheduling, policy_key
from matbp_envs.evaluation.stats import (
    interquartile_mean,
    paired_gap,
    performance_profile,
    stratified_bootstrap,
    summarise,
)
from matbp_envs.evaluation.text import fixed
from matbp_envs.model import Network, make_network
from matbp_envs.model.network_json import network_digest
from matbp_envs.policies.controllers import CONTROLLERS
from matbp_envs.policies.entry_points import load_entry_point, sb3_path
from matbp_envs.policies.schedulers import SCHEDULERS

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib

__all__ = [
    "RESULTS_FORMAT",
    "REFERENCES",
    "KINDS",
    "BenchmarkTask",
    "Suite",
    "BenchmarkPolicy",
    "suite_names",
    "load_suite",
    "parse_suite",
    "task_yardstick",
    "resolve_policy",
    "exact_optimum",
    "shipped_optima",
    "network_digest",
    "run_benchmark",
    "task_statistics",
    "aggregate",
    "read_results",
    "verify_results",
    "VerifyReport",
    "leaderboard",
    "cpu_level",
]

RESULTS_FORMAT = "matbp-benchmark/1"
KINDS = ("scheduling", "game")
REFERENCES = {"scheduling": "whittle", "game": "mfe"}  # each kind's reference, run on the same seeds
BOOTSTRAP = {"samples": 2000, "seed": 0}  # the aggregate's stratified bootstrap
PROFILE_THRESHOLDS = (0.0, 0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 100.0)  # percent

_TASK_KEYS = {
    "name": str,
    "kind": str,
    "n_agents": int,
    "capacity": int,
    "erasure_prob": (float, list),
    "horizon": int,
    "burn_in": int,
    "runs": int,
    "first_seed": int,
    "optimum": bool,
    "scheduler": str,
}
_REQUIRED = ("name", "kind", "n_agents", "capacity", "erasure_prob", "horizon", "burn_in", "runs", "first_seed")


# The exact optima of the suites' small tasks are computed once (benchmarks/suite_optima.py, by
# relative value iteration: matbp_envs.theory.optimal) and shipped beside the suites, keyed by the
# network: a benchmark run reads them instead of solving again (a minute and 2 GB for N = 6).
OPTIMA_FILE = "optima.json"
OPTIMUM_STATES = 2_000_000  # the largest reduced chain solved for a task's optimum


def shipped_optima() -> dict[str, dict]:
    """The shipped optima by :func:`network_digest` (each: the optimum, its bracket and how it was solved)."""
    path = resources.files("matbp_envs.evaluation").joinpath("suites", OPTIMA_FILE)
    if not path.is_file():
        return {}
    return {entry["network_sha256"]: entry for entry in json.loads(path.read_text(encoding="utf-8"))["optima"]}


def exact_optimum(network: Network) -> float | None:
    """The optimal cost per agent and slot of a small task's network under the hard capacity (the
    midpoint of the RVI bracket on the capped chain; ``shipped_optima`` holds its bounds and the
    truncation bound), or None when none is shipped: then LB is the task's yardstick."""
    entry = shipped_optima().get(network_digest(network))
    return None if entry is None else float(entry["optimum"])


@dataclass(frozen=True)
class BenchmarkTask:
    """One task of a suite: the network (paper types), the run budget and the test seeds.

    A policy factory (``module:function``) is called with one of these and returns a scheduler
    (``kind == "scheduling"``), a controller (``kind == "game"``: the BS runs ``scheduler``) or
    None to skip the task.
    """

    name: str
    kind: str
    n_agents: int
    capacity: int
    erasure_prob: float | tuple[float, ...]
    horizon: int
    burn_in: int
    runs: int
    first_seed: int
    optimum: bool = False  # small enough for the exact optimum (exact_optimum)
    scheduler: str | None = None  # the game's scheduler

    @property
    def seeds(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.runs))

    @property
    def reference(self) -> str:
        return REFERENCES[self.kind]

    def network(self) -> Network:
        return make_network(
            n_agents=self.n_agents, capacity=self.capacity, erasure_prob=self.erasure_prob, preset="paper"
        )

    def settings(self) -> dict:
        """The task as JSON (what a results file records of it)."""
        d = asdict(self)
        d["erasure_prob"] = list(self.erasure_prob) if isinstance(self.erasure_prob, tuple) else self.erasure_prob
        return d


@dataclass(frozen=True)
class Suite:
    name: str
    description: str
    tasks: tuple[BenchmarkTask, ...]
    quick: dict
    sha256: str  # of the suite file

    def select(self, names=None, kind: str | None = None, quick: bool = False) -> list[BenchmarkTask]:
        """The tasks named (all by default) of ``kind`` (all kinds by default), cut to the quick
        budget with ``quick``; ValueError for an unknown name or one of another kind."""
        by_name = {t.name: t for t in self.tasks}
        if names is None:
            chosen = [t for t in self.tasks if kind is None or t.kind == kind]
        else:
            unknown = [n for n in names if n not in by_name]
            if unknown:
                raise ValueError(f"{self.name} has no task {unknown[0]!r}; its tasks are {', '.join(by_name)}")
            chosen = [by_name[n] for n in dict.fromkeys(names)]
            other = [t for t in chosen if kind is not None and t.kind != kind]
            if other:
                raise ValueError(f"task {other[0].name!r} is a {other[0].kind} task, not a {kind} task")
        if quick:
            q = self.quick
            chosen = [
                replace(t, runs=min(t.runs, q["runs"]), horizon=q["horizon"], burn_in=q["burn_in"]) for t in chosen
            ]
        return chosen


def _suite_files() -> dict[str, Path]:
    folder = resources.files("matbp_envs.evaluation").joinpath("suites")
    return {Path(str(f)).stem: Path(str(f)) for f in folder.iterdir() if str(f).endswith(".toml")}


def suite_names() -> list[str]:
    """The suites shipped with the package."""
    return sorted(_suite_files())


def _bad(where: str, what: str):
    return ValueError(f"{where}: {what}")


def _check_task(raw, where: str) -> BenchmarkTask:
    if not isinstance(raw, dict):
        raise _bad(where, f"a task must be a table, got {raw!r}")
    unknown = sorted(set(raw) - set(_TASK_KEYS))
    if unknown:
        raise _bad(where, f"unknown field {unknown[0]!r}; the fields are {', '.join(_TASK_KEYS)}")
    missing = [k for k in _REQUIRED if k not in raw]
    if missing:
        raise _bad(where, f"missing field {missing[0]!r}")
    for key, kind in _TASK_KEYS.items():
        if key in raw and (not isinstance(raw[key], kind) or (kind is int and isinstance(raw[key], bool))):
            raise _bad(where, f"field {key!r} has the wrong type: {raw[key]!r}")
    if raw["kind"] not in KINDS:
        raise _bad(where, f"kind must be one of {KINDS}, got {raw['kind']!r}")
    for key, low in (("horizon", 1), ("burn_in", 0), ("runs", 2), ("first_seed", 0)):
        if raw[key] < low:
            raise _bad(where, f"{key} must be >= {low}, got {raw[key]}")
    if raw["kind"] == "game" and "scheduler" not in raw:
        raise _bad(where, "a game task names its scheduler")
    if raw["kind"] == "scheduling" and "scheduler" in raw:
        raise _bad(where, "a scheduling task has no scheduler field (the policy is the scheduler)")
    p = raw["erasure_prob"]
    task = BenchmarkTask(**{**raw, "erasure_prob": tuple(p) if isinstance(p, list) else p})
    task.network()  # the network's own checks (C in [1, N), p in [0, 1), one p per type)
    return task


def load_suite(name: str) -> Suite:
    """A shipped suite by name, checked; ValueError for an unknown name or a malformed file."""
    files = _suite_files()
    if not isinstance(name, str) or name not in files:
        raise ValueError(f"unknown suite {name!r}; the suites are {', '.join(sorted(files))}")
    return parse_suite(files[name].read_bytes(), name, f"suite file {files[name]}")


def parse_suite(blob: bytes, name: str, where: str = "suite") -> Suite:
    """The suite ``name`` from the bytes of its TOML file, checked (ValueError starting with ``where``)."""
    try:
        data = tomllib.loads(blob.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{where}: {exc}") from None
    if data.get("name") != name:
        raise ValueError(f"{where} names itself {data.get('name')!r}, not {name!r}")
    quick = data.get("quick")
    if not isinstance(quick, dict) or sorted(quick) != ["burn_in", "horizon", "runs"]:
        raise ValueError(f"{where}: [quick] must give runs, horizon and burn_in")
    tasks = tuple(_check_task(t, f"{where}, task {i + 1}") for i, t in enumerate(data.get("tasks", ())))
    if not tasks:
        raise ValueError(f"{where} has no [[tasks]]")
    names = [t.name for t in tasks]
    if len(set(names)) < len(names):
        raise ValueError(f"{where}: task names must differ, got {names}")
    return Suite(name, str(data.get("description", "")), tasks, quick, hashlib.sha256(blob).hexdigest())


@dataclass(frozen=True)
class BenchmarkPolicy:
    """A policy as given on the command line: a reference name, ``sb3:PATH`` or ``module:function``."""

    spec: str
    kind: str | None  # the tasks it runs on; None: a factory, which decides per task
    key: object  # what identifies it (the model files' digests for sb3:PATH)
    factory: object = None

    def for_task(self, task: BenchmarkTask):
        """What the harness is given for ``task`` (None: the policy skips it)."""
        if self.factory is None:
            return self.spec if task.kind == self.kind else None
        return self.factory(task)


def resolve_policy(spec: str) -> BenchmarkPolicy:
    """A reference scheduler or controller name, ``sb3:PATH`` (a saved model and its sidecar) or
    ``module:function`` (a factory called with each :class:`BenchmarkTask`); ValueError otherwise."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"a policy must be a name, sb3:PATH or module:function, got {spec!r}")
    if spec in SCHEDULERS:
        return BenchmarkPolicy(spec, "scheduling", spec)
    if spec in CONTROLLERS:
        return BenchmarkPolicy(spec, "game", spec)
    path = sb3_path(spec)
    if path is not None:
        from matbp_envs.integrations.artifacts import read_artifact

        problem = read_artifact(path)["problem"]
        return BenchmarkPolicy(spec, "scheduling" if problem == "scheduling" else "game", policy_key(spec))
    if ":" not in spec:
        raise ValueError(
            f"unknown policy {spec!r}: a scheduler ({', '.join(SCHEDULERS)}), a controller "
            f"({', '.join(CONTROLLERS)}), sb3:PATH or module:function"
        )
    if os.getcwd() not in sys.path:  # a factory in the working directory, as python -m finds it
        sys.path.insert(0, os.getcwd())
    try:
        factory = load_entry_point(spec)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"policy factory {spec!r} cannot be loaded: {type(exc).__name__}: {exc}") from None
    if not callable(factory):
        raise ValueError(f"policy factory {spec!r} is not callable: {factory!r}")
    return BenchmarkPolicy(spec, None, {"factory": spec}, factory)


def cpu_level() -> str:
    """The x86-64 micro-architecture level of this CPU (``x86-64-v1`` to ``v4``) from
    /proc/cpuinfo, else the machine's name."""
    levels = (
        ("x86-64-v2", {"cx16", "lahf_lm", "popcnt", "sse4_1", "sse4_2", "ssse3"}),
        ("x86-64-v3", {"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"}),
        ("x86-64-v4", {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"}),
    )
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.machine() or "unknown"
    flags = next((set(line.split(":", 1)[1].split()) for line in text.splitlines() if line.startswith("flags")), None)
    if flags is None or platform.machine() not in ("x86_64", "AMD64"):
        return platform.machine() or "unknown"
    level = "x86-64-v1"
    for name, need in levels:
        if not need <= flags:
            break
        level = name
    return level


def _git_revision() -> dict:
    root = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--", "matbp_envs"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"git_revision": None, "git_dirty": None}
    return {"git_revision": rev or None, "git_dirty": bool(dirty)}


def task_statistics(costs, reference_costs, yardstick: float) -> dict:
    """A task's statistics from its per-seed costs and the reference's on the same seeds: the mean
    and its 95% half-width, the gap to ``yardstick`` and the paired difference to the reference,
    both in percent of ``yardstick`` with their 95% half-widths."""
    s = summarise(costs)
    gap, gap_ci = s.gap(yardstick)
    diff, diff_ci = paired_gap(costs, reference_costs, yardstick)
    return {
        "mean": s.mean,
        "ci95": s.ci95,
        "gap": gap,
        "gap_ci95": gap_ci,
        "paired_difference": diff,
        "paired_ci95": diff_ci,
    }


def aggregate(tasks: list[dict]) -> dict:
    """Over tasks: the mean and interquartile mean of the per-task gap to the yardstick and of the
    paired difference to the reference (percent), each with a stratified bootstrap 95% interval
    (every task's runs resampled on their own), and the performance profile of the gaps."""
    out = {"tasks": len(tasks), "bootstrap": dict(BOOTSTRAP), "profile_thresholds": list(PROFILE_THRESHOLDS)}
    for metric in ("gap", "paired_difference"):
        groups = []
        for t in tasks:
            y, x = t["yardstick"]["value"], np.asarray(t["costs"], dtype=float)
            ref = np.asarray(t["reference_costs"], dtype=float) if metric == "paired_difference" else y
            groups.append(100.0 * (x - ref) / y)
        means = np.array([g.mean() for g in groups])
        entry = {}
        for stat, fn in (("mean", np.mean), ("iqm", interquartile_mean)):
            low, high = stratified_bootstrap(groups, fn, BOOTSTRAP["samples"], BOOTSTRAP["seed"])
            entry[stat] = float(fn(means))
            entry[f"{stat}_ci95"] = [low, high]
        if metric == "gap":
            entry["profile"] = performance_profile(means, PROFILE_THRESHOLDS)
        out[metric] = entry
    return out


def task_yardstick(task: BenchmarkTask, lower_bound: float) -> dict:
    """A scheduling task's yardstick: the exact optimum where it applies and is known, else LB."""
    optimum = exact_optimum(task.network()) if task.optimum else None
    if optimum is not None:
        return {"name": "optimum", "value": float(optimum)}
    return {"name": "lower_bound", "value": float(lower_bound)}


def _run_task(task, given, workers, core, store, command, seeds=None) -> dict:
    """The record of ``task`` (on ``seeds``, default the task's) for the harness's ``given``."""
    net = task.network()
    seeds = task.seeds if seeds is None else seeds
    ref = task.reference
    if task.kind == "scheduling":
        names = [given] if isinstance(given, str) and given == ref else [given, ref]
        bound, rows = evaluate_scheduling(
            net,
            names,
            seeds,
            task.horizon,
            task.burn_in,
            workers=workers,
            core=core,
            store=store,
            command=command,
        )
        costs, ref_costs = rows[0].runs.mean_cost, rows[-1].runs.mean_cost
        extra = {"lower_bound": float(bound), "feasible": bool(rows[0].feasible)}
        yardstick = task_yardstick(task, bound)
        extra["optimum"] = yardstick["value"] if yardstick["name"] == "optimum" else None
    else:
        from matbp_envs.theory.mfe import AssumptionWarning

        kw = dict(workers=workers, core=core, store=store, command=command)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", AssumptionWarning)  # the MFE is the yardstick, however it was found
            result = evaluate_consensus(net, task.scheduler, given, seeds, task.horizon, task.burn_in, **kw)
            same = isinstance(given, str) and given == ref
            reference = (
                result
                if same
                else evaluate_consensus(net, task.scheduler, ref, seeds, task.horizon, task.burn_in, **kw)
            )
        costs, ref_costs = result.run_costs, reference.run_costs
        yardstick = {"name": ref, "value": float(reference.cost.mean)}
        extra = {"lower_bound": None, "optimum": None, "feasible": bool(result.feasible)}
    return {
        "task": task.name,
        "kind": task.kind,
        "network": net.describe(),
        "settings": task.settings(),
        "reference": ref,
        "yardstick": yardstick,
        **extra,
        "costs": [float(c) for c in costs],
        "reference_costs": [float(c) for c in ref_costs],
        **task_statistics(costs, ref_costs, yardstick["value"]),
    }


def run_benchmark(
    suite: Suite,
    policy: BenchmarkPolicy,
    tasks=None,
    quick: bool = False,
    workers: int = 1,
    core: str | None = None,
    store=None,
    progress=None,
) -> dict:
    """Evaluate ``policy`` on the suite's tasks of its kind (``tasks``: names, a subset) and
    return the results record. ``progress(task_record)`` is called after each task."""
    from matbp_envs import __version__
    from matbp_envs.core.backend import resolve_backend

    chosen = suite.select(tasks, policy.kind, quick)
    command = f"benchmark {suite.name}"
    started, cpu = time.perf_counter(), time.process_time()
    records = []
    for task in chosen:
        given = policy.for_task(task)
        if given is None:
            continue
        t0 = time.perf_counter()
        try:
            record = _run_task(task, given, workers, core, store, command)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"task {task.name} ({task.network().describe()}): {exc}") from None
        record["seconds"] = round(time.perf_counter() - t0, 2)
        records.append(record)
        if progress is not None:
            progress(record)
    if not records:
        raise ValueError(f"policy {policy.spec!r} ran on none of the tasks of {suite.name}")
    return {
        "format": RESULTS_FORMAT,
        "suite": suite.name,
        "suite_sha256": suite.sha256,
        "quick": bool(quick),
        "policy": policy.spec,
        "policy_key": policy.key,
        "kind": records[0]["kind"] if len({r["kind"] for r in records}) == 1 else "mixed",
        "package": {"version": __version__, **_git_revision()},
        "core": resolve_backend(core),
        "cpu_level": cpu_level(),
        "machine": {"python": platform.python_version(), "numpy": np.__version__, "cpus": os.cpu_count()},
        "workers": workers,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "seconds": round(time.perf_counter() - started, 2),
        "cpu_seconds": round(time.process_time() - cpu, 2),  # of this process (not of --workers' processes)
        "tasks": records,
        "aggregate": aggregate(records),
    }


# ------------------------------------------------------------------ results files

_RESULT_KEYS = ("format", "suite", "suite_sha256", "quick", "policy", "policy_key", "package", "core", "tasks")
_RECORD_KEYS = ("task", "kind", "settings", "reference", "yardstick", "costs", "reference_costs")


def read_results(path) -> dict:
    """A results file, read and checked for the fields every use needs (ValueError naming the file)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"cannot read results file {path}: {exc.strerror or exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"results file {path} is not JSON: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != RESULTS_FORMAT:
        raise ValueError(f"{path} is not a {RESULTS_FORMAT} results file")
    missing = [k for k in _RESULT_KEYS if k not in data]
    if missing:
        raise ValueError(f"results file {path} lacks {missing[0]!r}")
    if not isinstance(data["tasks"], list) or not data["tasks"]:
        raise ValueError(f"results file {path}: tasks must be a non-empty list")
    for i, rec in enumerate(data["tasks"]):
        if not isinstance(rec, dict) or any(k not in rec for k in _RECORD_KEYS):
            raise ValueError(f"results file {path}: task {i + 1} lacks one of {', '.join(_RECORD_KEYS)}")
        costs, ref = rec["costs"], rec["reference_costs"]
        if not (isinstance(costs, list) and isinstance(ref, list) and len(costs) == len(ref) >= 2) or not all(
            isinstance(c, (int, float)) and not isinstance(c, bool) for c in costs + ref
        ):
            raise ValueError(f"results file {path}: task {rec['task']!r} needs two equal lists of numbers (costs)")
        y = rec["yardstick"]
        if not isinstance(y, dict) or not isinstance(y.get("value"), (int, float)) or not y["value"] > 0:
            raise ValueError(f"results file {path}: task {rec['task']!r} has no positive yardstick value")
    return data


@dataclass
class VerifyReport:
    """What :func:`verify_results` checked: ``checked`` lines, ``failures`` (empty: verified), ``notes``."""

    checked: list
    failures: list
    notes: list
    runs: int = 0

    @property
    def ok(self) -> bool:
        return not self.failures


def _same(a, b) -> bool:
    """Equal as the JSON writes them (floats bit for bit; None as None)."""
    return json.dumps(a, allow_nan=True) == json.dumps(b, allow_nan=True)


def verify_results(data: dict, samples: int = 2, seed: int | None = None, workers: int = 1, core=None) -> VerifyReport:
    """Check a results record: its tasks are the suite's, every statistic follows from its
    per-seed costs, and ``samples`` seeds of each task (drawn with ``seed``; None: at random),
    run again for the policy and the reference, give the recorded costs bit for bit."""
    report = VerifyReport([], [], [])
    suite = load_suite(data["suite"])
    from matbp_envs import __version__

    if data["suite_sha256"] != suite.sha256:
        report.failures.append(f"the file was made with another {suite.name} suite file than this package's")
    if data["package"].get("version") != __version__:
        report.notes.append(f"made with matbp-envs {data['package'].get('version')}, checked with {__version__}")
    policy = resolve_policy(data["policy"])
    if sb3_path(policy.spec) is not None:
        report.notes.append(
            "a torch policy's scores depend in their last bits on the batch it is evaluated in (and on "
            "the CPU), so a seed recomputed alone may differ from the same seed among the task's others"
        )
    if not _same(policy.key, data["policy_key"]):
        report.failures.append(f"policy {data['policy']}: its files are not those of the results (digests differ)")
        return report
    frozen = {t.name: t for t in suite.select(None, None, bool(data["quick"]))}
    rng = np.random.default_rng(seed)
    command = f"benchmark {suite.name}"
    for rec in data["tasks"]:
        name = rec["task"]
        task = frozen.get(name)
        if task is None or not _same(task.settings(), rec["settings"]):
            report.failures.append(f"{name}: not a task of {suite.name} as frozen (settings differ)")
            continue
        if len(rec["costs"]) != task.runs:
            report.failures.append(f"{name}: {len(rec['costs'])} runs recorded, the task has {task.runs}")
            continue
        mfe = {"name": task.reference, "value": summarise(rec["reference_costs"]).mean}
        if task.kind == "game" and not _same(rec["yardstick"], mfe):
            report.failures.append(f"{name}: the yardstick is not the reference's mean cost")
        stats = task_statistics(rec["costs"], rec["reference_costs"], rec["yardstick"]["value"])
        wrong = [k for k, v in stats.items() if not _same(v, rec.get(k))]
        if wrong:
            report.failures.append(f"{name}: {', '.join(wrong)} do not follow from the recorded costs")
        picks = sorted(rng.choice(task.runs, size=min(samples, task.runs), replace=False).tolist())
        given = policy.for_task(task)
        if given is None:
            report.failures.append(f"{name}: the policy now skips this task")
            continue
        if picks:
            seeds = [task.first_seed + i for i in picks]
            again = _run_task(task, given, workers, core, None, command, seeds)
            for key in ("lower_bound", "optimum", "yardstick") if task.kind == "scheduling" else ():
                if not _same(again[key], rec.get(key)):
                    report.failures.append(f"{name}: {key} {again[key]!r}, recorded {rec.get(key)!r}")
            for label, key in (("policy", "costs"), ("reference", "reference_costs")):
                for seed, i, got in zip(seeds, picks, again[key]):
                    report.runs += 1
                    if not _same(got, rec[key][i]):
                        report.failures.append(f"{name}, seed {seed}, {label}: cost {got!r}, recorded {rec[key][i]!r}")
        report.checked.append(f"{name} ({len(picks)})")
    agg = aggregate(data["tasks"])
    if not _same(agg, data.get("aggregate")):
        report.failures.append("the aggregate does not follow from the recorded costs")
    return report


# ------------------------------------------------------------------ leaderboard


def _pct(value, half=None) -> str:
    if value is None:
        return "n/a"
    text = fixed(value, 3, signed=True) + "%"
    return text if half is None else f"{text} ± {fixed(half, 3)}"


def _interval(entry: dict, stat: str) -> str:
    low, high = entry[f"{stat}_ci95"]
    return f"{_pct(entry[stat])} [{fixed(low, 3)}, {fixed(high, 3)}]"


_SEEDED = re.compile(r"^(?P<recipe>.+)_seed(?P<seed>\d+)(?P<ext>\.zip)?$")


def seed_groups(results: list[tuple[str, dict]]) -> list[tuple[str, list[tuple[str, dict]]]]:
    """The leaderboard's rows: ``(label, members)``. A policy named ``..._seedK`` (``K`` its training
    seed, e.g. ``sb3:models/ppo_seed0.zip``) is one row with the others of its recipe (the name
    without the seed) and kind, labelled ``..._seed{0,1,2}``, members in seed order; every other
    policy (and a recipe of one seed) is a row of its own, labelled by its name. ValueError when
    the members of a row ran different tasks."""
    groups: dict = {}
    for f, d in results:
        m = _SEEDED.match(d["policy"])
        key = (d["kind"], m["recipe"], m["ext"] or "") if m else (d["kind"], d["policy"], None)
        groups.setdefault(key, []).append((int(m["seed"]) if m else 0, f, d))
    rows = []
    for (_, name, ext), members in groups.items():
        members.sort(key=lambda m: m[0])
        ran = {tuple(r["task"] for r in d["tasks"]) for _, _, d in members}
        if len(ran) > 1:
            files = ", ".join(f for _, f, _ in members)
            raise ValueError(f"the training seeds of {name} ran different tasks: {files}")
        label = members[0][2]["policy"]
        if len(members) > 1:
            label = f"{name}_seed{{{','.join(str(s) for s, _, _ in members)}}}{ext}"
        rows.append((label, [(f, d) for _, f, d in members]))
    return rows


def _spread(values) -> str:
    """The mean of ``values`` (percent) and their range: ``+1.000% (+0.900 to +1.100)``."""
    return f"{_pct(float(np.mean(values)))} ({_pct(min(values))[:-1]} to {_pct(max(values))[:-1]})"


def _cells(members: list[dict], names: list[str]) -> list[str]:
    """A row's task cells: one record's gap and paired difference with their 95% half-widths, or
    several training seeds' mean and range of each."""
    cells = []
    for n in names:
        recs = [r for d in members for r in d["tasks"] if r["task"] == n]
        if not recs:
            cells.append("not run")
            continue
        if len(recs) == 1:
            (r,) = recs
            cell = f"{_pct(r['gap'], r['gap_ci95'])}<br>paired {_pct(r['paired_difference'], r['paired_ci95'])}"
        else:
            cell = f"{_spread([r['gap'] for r in recs])}<br>paired {_spread([r['paired_difference'] for r in recs])}"
        cells.append(cell + ("" if all(r.get("feasible", True) for r in recs) else "<br>infeasible"))
    return cells


def _aggregate_cells(members: list[dict]) -> list[str]:
    if len(members) == 1:
        agg = members[0]["aggregate"]
        return [_interval(agg["gap"], "iqm"), _interval(agg["paired_difference"], "iqm")]
    return [_spread([d["aggregate"][m]["iqm"] for d in members]) for m in ("gap", "paired_difference")]


def leaderboard(results: list[tuple[str, dict]], command: str, folder: str = ".") -> str:
    """The Markdown leaderboard of results records (``(file name, record)``), one table per
    kind of task, rows sorted by the interquartile mean of the gap to the yardstick; the files of
    one recipe's training seeds (:func:`seed_groups`) are one row, their mean and range. Each
    file is listed with the command that makes it (``folder``: where the files are)."""
    if not results:
        raise ValueError("a leaderboard needs at least one results file")
    suites = {d["suite"] for _, d in results}
    if len(suites) > 1:
        raise ValueError(f"the results files are of different suites: {sorted(suites)}")
    quick = {bool(d["quick"]) for _, d in results}
    if len(quick) > 1:
        raise ValueError("the results files mix --quick and full runs")
    (suite_name,), (is_quick,) = suites, quick
    suite = load_suite(suite_name)
    lines = [
        f"# Leaderboard: {suite_name}",
        "",
        f"<!-- generated by `{command}`: do not edit; the protocol is in benchmark-protocol.md -->",
        "",
    ]
    if is_quick:
        lines += [
            "**These rows are `--quick` runs (2 seeds x 60 slots per task): a smoke test of the",
            "pipeline, not the benchmark's numbers.**",
            "",
        ]
    lines += [
        f"{suite.description}. Every policy runs on the test seeds of the suite beside its task's",
        "reference on the same seeds (whittle for scheduling, mfe for the game). Cells: the gap of",
        "the mean cost to the task's yardstick (for scheduling the exact optimum OPT where the",
        "network is small enough to compute it, the `exact-` tasks, else LB, the relaxed problem's",
        "lower bound; the MFE controller's mean cost for the game) in percent, with its 95% half-width,",
        "then the paired difference to the reference in percent of the yardstick, with its 95%",
        "half-width. IQM: the interquartile mean over tasks, with a stratified bootstrap 95% interval.",
        "A policy that exceeds C somewhere (`relaxed`) is listed last, unranked: it is not a",
        "feasible scheduler.",
        "How to submit a row and what verified means: [the protocol](benchmark-protocol.md).",
        "",
    ]
    grouped = seed_groups(results)
    if any(len(members) > 1 for _, members in grouped):
        lines[-1:-1] = [
            "A trained policy's row (`..._seed{0,1,2}`) gives, in each cell, the mean over its",
            "training seeds (each model run on the same test seeds) and, in parentheses, the lowest",
            "and highest seed's value; each seed's own row follows the table.",
        ]
    header = ["| policy | IQM gap [95% CI] | IQM paired [95% CI] | ", "|"]

    def infeasible(members) -> bool:
        return not all(r.get("feasible", True) for _, d in members for r in d["tasks"])

    def row(label, members, names) -> str:
        return f"| `{label}` | " + " | ".join(_aggregate_cells(members) + _cells(members, names)) + " |"

    for kind in KINDS:
        rows = [(label, members) for label, members in grouped if members[0][1]["kind"] == kind]
        if not rows:
            continue
        # a policy that exceeds C is listed, not ranked: last
        rows.sort(key=lambda lm: (infeasible(lm[1]), float(np.mean([d["aggregate"]["gap"]["iqm"] for _, d in lm[1]]))))
        names = [t.name for t in suite.tasks if t.kind == kind]
        lines += [f"## {'Scheduling' if kind == 'scheduling' else 'The consensus game'}", ""]
        budget = ", ".join(f"{t.name} {t.runs} x {t.horizon}" for t in suite.select(None, kind, is_quick))
        lines += [f"Runs x slots per task: {budget}.", ""]
        table = [header[0] + " | ".join(names) + " |", header[1] + "---|" * (len(names) + 3)]
        lines += table
        lines += [row(label, [d for _, d in members], names) for label, members in rows]
        seeded = [(label, members) for label, members in rows if len(members) > 1]
        for label, members in seeded:
            lines += ["", f"`{label}`, each training seed:", "", *table]
            lines += [row(d["policy"], [d], names) for _, d in members]
        lines += [
            "",
            "| policy | results file | command | matbp-envs | git revision | core | CPU level |",
            "|---|---|---|---|---|---|---|",
        ]
        every = [t.name for t in suite.select(None, kind, is_quick)]
        for f, d in (fd for _, members in rows for fd in members):
            pkg = d["package"]
            rev = (pkg.get("git_revision") or "n/a")[:12] + (" (modified)" if pkg.get("git_dirty") else "")
            ran = [r["task"] for r in d["tasks"]]
            make = f"matbp benchmark {suite_name} --policy {d['policy']}" + (" --quick" if is_quick else "")
            make += ("" if ran == every else " --tasks " + ",".join(ran)) + f" --out {folder}/{Path(f).name}"
            lines.append(
                f"| `{d['policy']}` | [{Path(f).name}]({f}) | `{make}` | {pkg.get('version')} | {rev} | "
                f"{d['core']} | {d.get('cpu_level', 'n/a')} |"
            )
        lines.append("")
    return "\n".join(lines)
