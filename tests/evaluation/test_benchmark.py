"""The frozen benchmark: the suite, `matbp benchmark` runs, --verify, the aggregate statistics."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from matbp_envs.cli import main
from matbp_envs.evaluation import benchmark as bm
from matbp_envs.evaluation.harness import simulate_consensus, simulate_scheduling
from matbp_envs.evaluation.stats import interquartile_mean, performance_profile, stratified_bootstrap
from matbp_envs.theory.relaxed import relaxed_solution

ROOT = Path(__file__).resolve().parents[2]
SUITE = "matbp-bench-v1"

HAS_SB3 = importlib.util.find_spec("stable_baselines3") is not None
NEEDS_SB3 = pytest.mark.skipif(not HAS_SB3, reason="needs stable-baselines3")


def run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


# ----------------------------------------------------------------------------- the suite


def test_the_suite_covers_scheduling_at_every_size_the_exact_networks_and_the_game():
    suite = bm.load_suite(SUITE)
    sched = [t for t in suite.tasks if t.kind == "scheduling"]
    game = [t for t in suite.tasks if t.kind == "game"]
    assert {10, 100, 900, 10_000} <= {t.n_agents for t in sched}
    assert {(t.n_agents, t.capacity) for t in sched if t.optimum} == {(4, 1), (6, 2)}
    assert all(t.erasure_prob == 0.2 for t in sched if t.optimum)
    assert {100, 900} <= {t.n_agents for t in game}
    for kind in (sched, game):
        assert sum(isinstance(t.erasure_prob, tuple) for t in kind) == 1  # one per-type-p task
    assert all(t.scheduler == "matbp" for t in game)
    assert (
        suite.sha256
        == __import__("hashlib")
        .sha256((ROOT / "matbp_envs/evaluation/suites" / f"{SUITE}.toml").read_bytes())
        .hexdigest()
    )


def _seed_lines():
    files = [ROOT / "README.md", *(ROOT / "docs").rglob("*.md"), *(ROOT / "train").glob("*.py")]
    files += [*(ROOT / "baselines").glob("*.py")]
    for f in files:
        if f.name.startswith("benchmark"):  # the benchmark's own pages name its test seeds
            continue
        for line in f.read_text().splitlines():
            if re.search("seed", line, re.IGNORECASE):
                yield f, line


def test_the_test_seeds_are_disjoint_from_every_seed_of_the_docs_training_and_baselines():
    # every integer on a line that mentions seeds (first seeds, counts, ranges, defaults); a range
    # written as a first seed and a count ends below the sum of the two, so below 2 x the largest
    numbers = [int(n.replace("_", "")) for _, line in _seed_lines() for n in re.findall(r"\d[\d_]*", line)]
    assert len(numbers) > 50 and max(numbers) >= 40_000  # the scan sees the evaluation seeds
    largest = max(numbers)
    suite = bm.load_suite(SUITE)
    spans = sorted((t.first_seed, t.first_seed + t.runs) for t in suite.tasks)
    assert spans[0][0] > 2 * largest
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:]))  # the tasks' seeds differ too


def test_every_suite_loads():
    assert SUITE in bm.suite_names()
    for name in bm.suite_names():
        assert bm.load_suite(name).name == name


SMALL = """name = "s"
[quick]
runs = 2
horizon = 5
burn_in = 0
[[tasks]]
name = "t"
kind = "scheduling"
n_agents = 10
capacity = 3
erasure_prob = 0.2
horizon = 5
burn_in = 0
runs = 2
first_seed = 0
"""


def test_a_small_suite_parses():
    suite = bm.parse_suite(SMALL.encode(), "s")
    assert [t.name for t in suite.tasks] == ["t"] and suite.tasks[0].seeds == [0, 1]


@pytest.mark.parametrize(
    "edit, pattern",
    [
        (('kind = "scheduling"', 'kind = "race"'), "kind must be one of"),
        (("runs = 2\nfirst", "colour = 1\nruns = 2\nfirst"), "unknown field 'colour'"),
        (("runs = 2\nfirst", "first"), "missing field 'runs'"),
        (("runs = 2\nfirst", "runs = 1\nfirst"), "runs must be >= 2"),
        (
            ("horizon = 5\nburn_in = 0\nruns", 'horizon = "long"\nburn_in = 0\nruns'),
            "field 'horizon' has the wrong type",
        ),
        (("capacity = 3", "capacity = 10"), "capacity"),
        (("first_seed = 0", 'first_seed = 0\nscheduler = "matbp"'), "no scheduler field"),
        (("first_seed = 0\n", "first_seed = 0\n" + SMALL[SMALL.index("[[tasks]]") :]), "task names must differ"),
        (("[quick]\nruns = 2", "[quick]\nruns = 2\nspeed = 1"), "[quick] must give"),
        (('name = "s"', 'name = "v2"'), "names itself 'v2'"),
    ],
)
def test_a_malformed_suite_is_refused_naming_the_task_and_field(edit, pattern):
    old, new = edit
    assert old in SMALL
    with pytest.raises(ValueError, match=re.escape(pattern)):
        bm.parse_suite(SMALL.replace(old, new, 1).encode(), "s", "suite s.toml")


# ----------------------------------------------------------------------------- statistics


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=40))
def test_the_interquartile_mean_is_scipys_trimmed_mean(values):
    assert interquartile_mean(values) == pytest.approx(stats.trim_mean(values, 0.25), rel=1e-9, abs=1e-6)


def test_the_performance_profile_counts_the_scores_at_or_below_each_threshold():
    scores = [0.0, 0.05, 0.3, 2.0, 50.0]
    assert performance_profile(scores, [0.0, 0.1, 1.0, 100.0]) == [0.2, 0.4, 0.6, 1.0]


def test_the_stratified_bootstrap_interval_of_a_mean_is_the_normal_one():
    # one group of n normal values: the percentile interval of the mean approaches mean +- 1.96 s / sqrt(n)
    x = np.random.default_rng(5).normal(3.0, 2.0, 400)
    low, high = stratified_bootstrap([x], np.mean, n_boot=4000, seed=1)
    half = 1.959964 * x.std(ddof=1) / np.sqrt(x.size)
    assert low == pytest.approx(x.mean() - half, abs=0.15 * half)
    assert high == pytest.approx(x.mean() + half, abs=0.15 * half)
    assert stratified_bootstrap([x], np.mean, 500, 7) == stratified_bootstrap([x], np.mean, 500, 7)


def test_the_stratified_bootstrap_resamples_each_group_on_its_own():
    # groups of constant values have no spread however many runs each has: the interval is a point
    groups = [np.full(3, 1.0), np.full(50, 4.0), np.full(7, -2.0)]
    assert stratified_bootstrap(groups, np.mean) == pytest.approx((1.0, 1.0))
    # a mean of means: group sizes do not weight it (the 3-run group counts as much as the others)
    x = [np.random.default_rng(s).normal(m, 0.01, n) for s, (m, n) in enumerate([(10.0, 3), (0.0, 300)])]
    low, high = stratified_bootstrap(x, np.mean)
    assert 4.9 < low < 5.0 < high < 5.1


# ----------------------------------------------------------------------------- runs


@pytest.fixture(scope="module")
def quick_results(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "greedy-cost.json"
    code, text, err = run(["benchmark", SUITE, "--policy", "greedy-cost", "--quick", "--out", out])
    assert code == 0, err
    return out, text


def test_quick_runs_every_scheduling_task_and_prints_the_table(quick_results):
    out, text = quick_results
    data = bm.read_results(out)
    suite = bm.load_suite(SUITE)
    assert [r["task"] for r in data["tasks"]] == [t.name for t in suite.tasks if t.kind == "scheduling"]
    assert data["quick"] and data["suite"] == SUITE and data["policy"] == "greedy-cost"
    assert data["suite_sha256"] == suite.sha256 and data["package"]["version"]
    assert data["core"] in ("numba", "numpy") and data["cpu_level"]
    for r in data["tasks"]:
        # the small tasks' yardstick is their exact optimum, the others' LB
        label, value = ("OPT", r["optimum"]) if r["optimum"] is not None else ("LB", r["lower_bound"])
        assert f"{r['task']:>20}" in text and f"{label} {value:.5g}" in text
        assert (r["optimum"] is not None) == r["task"].startswith("exact-") and r["yardstick"]["value"] == value
    assert "IQM" in text and f"--verify {out}" in text


def test_the_recorded_costs_are_the_harness_runs_on_the_test_seeds(quick_results):
    data = bm.read_results(quick_results[0])
    suite = bm.load_suite(SUITE)
    for rec, task in zip(data["tasks"], suite.select(None, "scheduling", quick=True)):
        net = task.network()
        seeds = [task.first_seed + i for i in range(suite.quick["runs"])]
        for policy, key in (("greedy-cost", "costs"), ("whittle", "reference_costs")):
            runs = simulate_scheduling(net, policy, seeds, task.horizon, task.burn_in)
            assert rec[key] == runs.mean_cost.tolist()
        assert rec["lower_bound"] == relaxed_solution(net).lower_bound
        # the yardstick: the shipped exact optimum of a small task, LB otherwise
        optimum = bm.shipped_optima().get(bm.network_digest(net))
        name, lb = ("optimum", optimum["optimum"]) if optimum else ("lower_bound", rec["lower_bound"])
        assert rec["yardstick"] == {"name": name, "value": lb}
        costs, ref = np.array(rec["costs"]), np.array(rec["reference_costs"])
        assert rec["gap"] == pytest.approx(100 * (costs.mean() - lb) / lb, rel=1e-12)
        assert rec["paired_difference"] == pytest.approx(100 * (costs - ref).mean() / lb, rel=1e-10, abs=1e-12)
        d = 100 * (costs - ref) / lb
        assert rec["paired_ci95"] == pytest.approx(stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size))


def test_the_aggregate_is_the_iqm_of_the_task_gaps(quick_results):
    data = bm.read_results(quick_results[0])
    gaps = [r["gap"] for r in data["tasks"]]
    agg = data["aggregate"]["gap"]
    assert agg["iqm"] == pytest.approx(stats.trim_mean(gaps, 0.25), rel=1e-9)
    assert agg["mean"] == pytest.approx(np.mean(gaps), rel=1e-9)
    assert agg["iqm_ci95"][0] <= agg["iqm"] <= agg["iqm_ci95"][1]


def test_verify_recomputes_runs_bit_for_bit_and_catches_an_edited_cost(quick_results, tmp_path):
    out, _ = quick_results
    code, text, err = run(["benchmark", "--verify", out, "--samples", 1, "--sample-seed", 3])
    assert code == 0, err
    assert "verified" in text and "14 runs recomputed" in text
    data = json.loads(out.read_text())
    data["tasks"][3]["costs"][1] = float(np.nextafter(data["tasks"][3]["costs"][1], 0))  # one ulp
    bad = tmp_path / "edited.json"
    bad.write_text(json.dumps(data))
    code, text, _ = run(["benchmark", "--verify", bad, "--samples", 2])
    assert code == 1
    assert "NOT verified" in text and "sched-N100, seed 1000300001, policy" in text
    assert "do not follow from the recorded costs" in text


def test_verify_refuses_results_of_an_edited_suite(quick_results, tmp_path):
    data = json.loads(quick_results[0].read_text())
    data["tasks"][0]["settings"]["horizon"] += 1
    data["suite_sha256"] = "0" * 64
    bad = tmp_path / "other.json"
    bad.write_text(json.dumps(data))
    report = bm.verify_results(bm.read_results(bad), samples=0)
    assert not report.ok
    assert any("another matbp-bench-v1 suite file" in f for f in report.failures)
    assert any("exact-N4: not a task" in f for f in report.failures)


def test_a_quick_game_run_pairs_the_controller_with_the_mfe(tmp_path):
    out = tmp_path / "zero.json"
    code, text, err = run(["benchmark", SUITE, "--policy", "zero", "--quick", "--tasks", "game-N100", "--out", out])
    assert code == 0, err
    (rec,) = bm.read_results(out)["tasks"]
    task = bm.load_suite(SUITE).select(["game-N100"], quick=True)[0]
    net = task.network()
    with pytest.warns(Warning):
        mfe = simulate_consensus(net, "matbp", "mfe", task.seeds, task.horizon, task.burn_in)
    assert rec["reference_costs"] == mfe.mean_cost.tolist()
    assert rec["yardstick"] == {"name": "mfe", "value": float(np.mean(mfe.mean_cost))}
    assert rec["gap"] > 1000  # no control: the unstable type's state grows
    assert "mfe" in text


def test_a_user_factory_runs_through_the_same_harness(tmp_path, monkeypatch):
    (tmp_path / "my_policies.py").write_text(
        "from matbp_envs.policies.schedulers import make_scheduler\n"
        "def make(task):\n"
        "    return make_scheduler('greedy-cost', task.network()) if task.kind == 'scheduling' else None\n"
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", list(sys.path))
    args = ["--quick", "--tasks", "sched-N10,game-N100", "--out"]
    code, _, err = run(["benchmark", SUITE, "--policy", "my_policies:make", *args, "mine.json"])
    assert code == 0, err
    code, _, err = run(
        ["benchmark", SUITE, "--policy", "greedy-cost", "--quick", "--tasks", "sched-N10", "--out", "b.json"]
    )
    assert code == 0, err
    mine, builtin = bm.read_results("mine.json"), bm.read_results("b.json")
    assert [r["task"] for r in mine["tasks"]] == ["sched-N10"]  # the game task skipped (None)
    assert mine["tasks"][0]["costs"] == builtin["tasks"][0]["costs"]
    code, text, _ = run(["benchmark", "--verify", "mine.json", "--samples", 1])
    assert code == 0 and "verified" in text


@pytest.mark.parametrize(
    "argv, pattern",
    [
        (["benchmark", "bench-v0", "--policy", "whittle"], "unknown suite 'bench-v0'; the suites are matbp-bench-v1"),
        (["benchmark", SUITE], "needs --policy"),
        (["benchmark", SUITE, "--policy", "wittle"], "unknown policy 'wittle'"),
        (["benchmark", SUITE, "--policy", "nowhere_module:make"], "cannot be loaded: ModuleNotFoundError"),
        (["benchmark", SUITE, "--policy", "json:__version__"], "is not callable"),
        (["benchmark", SUITE, "--policy", "whittle", "--tasks", "sched-N11"], "has no task 'sched-N11'"),
        (["benchmark", SUITE, "--policy", "whittle", "--tasks", "game-N100"], "is a game task, not a scheduling"),
        (["benchmark", SUITE, "--policy", "mfe", "--tasks", ","], "--tasks must name at least one task"),
        # without stable-baselines3 installed, that is what an sb3: policy is told first
        pytest.param(["benchmark", SUITE, "--policy", "sb3:"], "names no model", marks=NEEDS_SB3),
        pytest.param(["benchmark", SUITE, "--policy", "sb3:missing/model"], "no sidecar", marks=NEEDS_SB3),
        (["benchmark", SUITE, "--policy", "sb3:x.zip"], "needs stable-baselines3" if not HAS_SB3 else "no sidecar"),
        (["benchmark"], "give a SUITE with --policy"),
        (["benchmark", SUITE, "--policy", "whittle", "--verify", "r.json"], "not SUITE and --verify"),
        (["benchmark", "--verify", "r.json", "--quick"], "--quick applies to SUITE only"),
        (["benchmark", "--verify", "missing.json"], "cannot read results file missing.json"),
        (["benchmark", "--verify", "not-json.json"], "is not JSON"),
        (["benchmark", "--verify", "other.json"], "is not a matbp-benchmark/1 results file"),
        (["benchmark", "--leaderboard", "nowhere"], "not a folder of results files"),
        (["benchmark", "--leaderboard", "empty"], "no results files"),
        (["benchmark", "--leaderboard", "empty", "--samples", "2"], "--samples applies to --verify only"),
        (["benchmark", SUITE, "--policy", "whittle", "--out", "empty"], "is a directory"),
    ],
)
def test_benchmark_errors_are_one_line_and_status_2(argv, pattern, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "empty").mkdir()
    (tmp_path / "not-json.json").write_text("{")
    (tmp_path / "other.json").write_text('{"format": "something/2"}')
    (tmp_path / "r.json").write_text("{}")
    code, out, err = run(argv)
    assert code == 2 and out == "", (argv, code, out, err)
    assert err.count("\n") == 1 and err.startswith("matbp: error: "), err
    assert pattern in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "not-json.json", "other.json", "r.json"]


def test_the_exact_tasks_take_their_optimum_as_yardstick_and_the_others_lb(monkeypatch):
    task = bm.load_suite(SUITE).select(["exact-N4"])[0]
    optimum = bm.exact_optimum(task.network())
    assert task.optimum and optimum is not None
    lb = relaxed_solution(task.network()).lower_bound
    assert bm.task_yardstick(task, lb) == {"name": "optimum", "value": optimum}
    monkeypatch.setattr(bm, "exact_optimum", lambda net: None)  # none shipped: LB
    assert bm.task_yardstick(task, lb) == {"name": "lower_bound", "value": lb}
    monkeypatch.setattr(bm, "exact_optimum", lambda net: 21.5)
    other = bm.load_suite(SUITE).select(["sched-N10"])[0]
    assert bm.task_yardstick(other, lb)["name"] == "lower_bound"  # a task without the field keeps LB


@pytest.mark.parametrize("policy", ["whittle", "zero"])
def test_the_committed_results_verify(policy):
    data = bm.read_results(ROOT / "docs" / "benchmark" / SUITE / f"{policy}.json")
    assert not data["quick"] and data["package"]["git_dirty"] is False
    report = bm.verify_results(data, samples=1, seed=11)
    assert report.ok, report.failures
    assert report.runs == 2 * len(data["tasks"])


def _seeded(data: dict, seed: int, gaps: list[float]) -> dict:
    """A copy of ``data`` as the results of a model trained with ``seed``, its task gaps ``gaps``."""
    d = json.loads(json.dumps(data))
    d["policy"] = f"sb3:models/ppo_seed{seed}.zip"
    for r, g in zip(d["tasks"], gaps):
        r["gap"], r["paired_difference"] = g, g - 1.0
    d["aggregate"]["gap"]["iqm"] = float(stats.trim_mean(gaps, 0.25))
    return d


def _spread_cell(cell: str):
    """(mean, low, high) of a cell ``+1.000% (+0.900 to +1.100)``."""
    m = re.fullmatch(r"([+-][\d.]+)% \(([+-][\d.]+) to ([+-][\d.]+)\)", cell)
    assert m, cell
    return tuple(float(v) for v in m.groups())


def test_the_training_seeds_of_a_recipe_are_one_row_their_mean_and_range(quick_results):
    data = bm.read_results(quick_results[0])
    n = len(data["tasks"])
    gaps = np.random.default_rng(5).uniform(-1.0, 9.0, (3, n))
    files = [(f"r/ppo_seed{s}.json", _seeded(data, s, list(gaps[i]))) for i, s in enumerate((2, 0, 1))]
    page = bm.leaderboard([("r/greedy-cost.json", data), *files], "cmd")
    label = "`sb3:models/ppo_seed{0,1,2}.zip`"
    (row,) = [line for line in page.splitlines() if line.startswith(f"| {label} |")]
    cells = row.strip("| ").split(" | ")
    by_seed = gaps[[1, 2, 0]]  # the files of seeds 0, 1, 2
    for j in range(n):
        gap_cell, paired_cell = cells[3 + j].split("<br>paired ")
        for cell, values in ((gap_cell, by_seed[:, j]), (paired_cell, by_seed[:, j] - 1.0)):
            mean, low, high = _spread_cell(cell)
            assert mean == pytest.approx(values.mean(), abs=5e-4)
            assert (low, high) == pytest.approx((values.min(), values.max()), abs=5e-4)
    mean, low, high = _spread_cell(cells[1])
    iqms = [stats.trim_mean(g, 0.25) for g in by_seed]
    assert (mean, low, high) == pytest.approx((np.mean(iqms), min(iqms), max(iqms)), abs=5e-4)
    # each seed keeps its own row (in seed order) and its file
    seed_rows = [line for line in page.splitlines() if re.match(r"\| `sb3:models/ppo_seed\d\.zip` \| [+-]", line)]
    assert [r.split("`")[1] for r in seed_rows] == [f"sb3:models/ppo_seed{s}.zip" for s in (0, 1, 2)]
    for f, _ in files:
        assert f"]({f}) |" in page
    assert page.count(f"| {label} |") == 1 and "`greedy-cost`" in page


def test_a_recipe_whose_seeds_ran_different_tasks_is_refused(quick_results):
    data = bm.read_results(quick_results[0])
    a, b = _seeded(data, 0, [1.0] * len(data["tasks"])), _seeded(data, 1, [1.0] * len(data["tasks"]))
    b["tasks"] = b["tasks"][:-1]
    with pytest.raises(ValueError, match=r"training seeds of sb3:models/ppo ran different tasks: a.json, b.json"):
        bm.leaderboard([("a.json", a), ("b.json", b)], "cmd")
    single = bm.leaderboard([("a.json", a)], "cmd")  # one seed: an ordinary row with its intervals
    assert "| `sb3:models/ppo_seed0.zip` | " in single and "each training seed" not in single


def test_the_shipped_optima_are_those_of_the_small_tasks_and_recompute():
    from matbp_envs.evaluation.benchmark import OPTIMUM_STATES, exact_optimum, network_digest, shipped_optima
    from matbp_envs.model import make_network
    from matbp_envs.theory.optimal import optimal_solution

    optima = shipped_optima()
    small = [t for t in bm.load_suite("matbp-bench-v1").tasks if t.optimum]
    assert {network_digest(t.network()) for t in small} == set(optima)
    for task in small:
        entry = optima[network_digest(task.network())]
        assert entry["task"] == task.name and exact_optimum(task.network()) == entry["optimum"]
        lo, hi = entry["bounds"]
        # LB relaxes the capacity to an average: it is below the optimum
        assert relaxed_solution(task.network()).lower_bound < lo <= entry["optimum"] <= hi <= entry["upper_bound"]
        assert entry["truncation_bound"] < 1e-4 * entry["optimum"]
    n4 = next(t for t in small if t.n_agents == 4)
    sol = optimal_solution(n4.network(), max_states=OPTIMUM_STATES)
    entry = optima[network_digest(n4.network())]
    assert (sol.average_cost, list(sol.bounds), sol.max_age) == (entry["optimum"], entry["bounds"], entry["max_age"])
    assert exact_optimum(make_network(5, capacity=1)) is None  # not shipped: LB is the yardstick


def test_verify_with_no_samples_checks_the_statistics_alone(quick_results, tmp_path):
    out, _ = quick_results
    code, text, err = run(["benchmark", "--verify", out, "--samples", 0])
    assert code == 0, err
    assert "0 runs recomputed" in text and "verified" in text
    data = json.loads(out.read_text())
    data["tasks"][0]["gap"] += 1.0  # a statistic that no longer follows from the costs
    bad = tmp_path / "edited.json"
    bad.write_text(json.dumps(data))
    code, text, _ = run(["benchmark", "--verify", bad, "--samples", 0])
    assert code == 1 and "gap do not follow from the recorded costs" in text and "0 runs recomputed" in text
