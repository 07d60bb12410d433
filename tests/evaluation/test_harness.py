"""The evaluation harness: batching invariance, agreement with the envs, sweeps and resume."""

import csv
import importlib.util
import re

import gymnasium as gym
import numpy as np
import pytest
import scipy.stats

from matbp_envs.core.streams import scheduler_rng
from matbp_envs.evaluation.harness import evaluate_scheduling, simulate_consensus, simulate_scheduling
from matbp_envs.evaluation.parallel import run_calls
from matbp_envs.evaluation.reproduce import ReproduceConfig, fit_decay, reproduce
from matbp_envs.evaluation.stats import paired_gap, summarise, t_half_width
from matbp_envs.model import make_network
from matbp_envs.policies.schedulers import make_scheduler

NET = make_network(30, capacity=7, erasure_prob=0.3)


@pytest.mark.parametrize("policy", ["matbp", "whittle", "random", "round-robin", "relaxed"])
def test_scheduling_runs_batched_equal_runs_one_by_one(policy):
    seeds = [3, 11, 12, 40]
    batched = simulate_scheduling(NET, policy, seeds, horizon=300, burn_in=20)
    for i, s in enumerate(seeds):
        single = simulate_scheduling(NET, policy, [s], horizon=300, burn_in=20)
        assert single.mean_cost[0] == batched.mean_cost[i]
        assert single.attempts_per_slot[0] == batched.attempts_per_slot[i]


@pytest.mark.parametrize("policy", ["matbp", "random"])
def test_harness_run_is_the_gym_env_driven_by_the_scheduler(policy):
    seed, horizon = 5, 250
    env = gym.make("matbp/Scheduling-v0", network=NET, horizon=horizon)
    scheduler = make_scheduler(policy, NET)
    scheduler.reset(1)
    rng = scheduler_rng(seed)
    obs, _ = env.reset(seed=seed)
    total = 0.0
    for _ in range(horizon):
        obs, reward, _, _, _ = env.step(scheduler.act(obs, rng))
        total -= reward
    run = simulate_scheduling(NET, policy, [seed], horizon)
    assert run.mean_cost[0] == pytest.approx(total / horizon, rel=1e-12)


def test_hard_capacity_policies_are_feasible_and_bounded_below_by_lb():
    bound, rows = evaluate_scheduling(NET, ["matbp", "whittle", "greedy-age", "relaxed"], range(6), 1500, 100)
    by = {r.policy: r for r in rows}
    for name in ("matbp", "whittle", "greedy-age"):
        r = by[name]
        assert r.feasible
        # LB is below every hard-constrained policy (one-sided, with the run-to-run CI)
        assert r.cost.mean + r.cost.ci95 > bound
    assert not by["relaxed"].feasible


def test_consensus_runs_batched_equal_runs_one_by_one():
    net = make_network(24, capacity_ratio=0.4, erasure_prob=0.2)
    batched = simulate_consensus(net, "matbp", "mfe", [1, 2, 3], horizon=60)
    for i, s in enumerate([1, 2, 3]):
        single = simulate_consensus(net, "matbp", "mfe", [s], horizon=60)
        assert single.mean_cost[0] == batched.mean_cost[i]


def test_mfe_beats_zero_control_and_more_capacity_helps():
    net = make_network(60, capacity_ratio=0.45, erasure_prob=0.2)
    mfe = simulate_consensus(net, "matbp", "mfe", range(4), horizon=100).mean_cost
    zero = simulate_consensus(net, "matbp", "zero", range(4), horizon=100).mean_cost
    assert np.all(mfe < zero)
    small = simulate_consensus(
        make_network(60, capacity_ratio=0.15, erasure_prob=0.2), "matbp", "mfe", range(4), horizon=100
    ).mean_cost
    assert small.mean() > mfe.mean()


def test_summary_statistics_against_numpy():
    x = np.random.default_rng(0).normal(size=50)
    s = summarise(x)
    assert s.mean == pytest.approx(x.mean())
    assert s.median == pytest.approx(np.median(x))
    # quartiles by linear interpolation between order statistics: position 0.25 * 49 = 12.25
    xs = np.sort(x)
    assert s.q25 == pytest.approx(xs[12] + 0.25 * (xs[13] - xs[12]), rel=1e-12)
    assert s.q75 == pytest.approx(xs[36] + 0.75 * (xs[37] - xs[36]), rel=1e-12)
    # 95% t interval: t_{49, 0.975} = 2.009575 (tables), here to 7 digits
    assert s.ci95 == pytest.approx(2.009575 * x.std(ddof=1) / np.sqrt(50), rel=1e-6)
    assert summarise([1.0]).ci95 is None
    with pytest.raises(ValueError):
        summarise([1.0, np.nan])


def test_t_half_width_and_paired_gap():
    x = np.random.default_rng(3).normal(5.0, 2.0, size=10)
    # t_{9, 0.975} = 2.262157 and t_{9, 0.95} = 1.833113 (tables)
    assert t_half_width(x) == pytest.approx(2.262157 * x.std(ddof=1) / np.sqrt(10), rel=1e-6)
    assert t_half_width(x, level=0.9) == pytest.approx(1.833113 * x.std(ddof=1) / np.sqrt(10), rel=1e-6)
    assert t_half_width([2.0]) is None
    with pytest.raises(ValueError, match="level"):
        t_half_width(x, level=1.0)
    # paired: a common shift of both series leaves the difference, not the spread of each
    ref = x + 1.0
    y = ref + np.linspace(-0.1, 0.1, 10)
    gap, half = paired_gap(y, ref)
    d = 100.0 * (y - ref) / ref.mean()
    assert gap == pytest.approx(100.0 * (y.mean() - ref.mean()) / ref.mean(), rel=1e-12)
    assert half == pytest.approx(2.262157 * d.std(ddof=1) / np.sqrt(10), rel=1e-6)
    assert half < 100.0 * t_half_width(y) / ref.mean()
    assert paired_gap([3.0], [2.0]) == (pytest.approx(50.0), None)
    assert paired_gap([3.0], [2.0], scale=4.0) == (pytest.approx(25.0), None)  # in percent of a bound
    with pytest.raises(ValueError, match="paired"):
        paired_gap([1.0, 2.0], [1.0])


def _power(base, exponent=2):
    return base**exponent


@pytest.mark.parametrize("workers, backend", [(1, "loky"), (2, "loky"), (2, "threading")])
def test_run_calls_keeps_the_call_order(workers, backend):
    calls = [(_power, (b,), {"exponent": e}) for b, e in ((2, 3), (3, 2), (5, 1), (7, 0), (4, 2))]
    assert list(run_calls(calls, workers, backend)) == [8, 9, 5, 1, 16]
    assert list(run_calls([], workers, backend)) == []


def test_fit_decay_recognises_power_laws_and_exponentials():
    n = np.arange(5, 100, 5)
    assert fit_decay(n, 3.0 * n**-0.7)["better"] == "polynomial"
    assert fit_decay(n, 3.0 * n**-0.7)["polynomial"]["slope"] == pytest.approx(-0.7)
    assert fit_decay(n, np.exp(-0.05 * n))["better"] == "exponential"


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_reproduce_quick_writes_csv_png_and_resumes(tmp_path):
    cfg = ReproduceConfig(quick=True, progress=False)
    text = reproduce("fig2-capacity", str(tmp_path), cfg)
    path = tmp_path / "fig2-capacity.csv"
    rows = _rows(path)
    assert len(rows) == 3 * 8 and {r["seed"] for r in rows} == {str(s) for s in range(8)}
    # the printed table: per alpha, box-plot statistics and the mean's 95% t interval of the
    # per-run costs in the CSV, recomputed here (printed to 4 decimals)
    table = re.findall(r"^\s*(\d\.\d{3})" + r"\s+(-?\d+\.\d{4})" * 5 + r"\s*$", text, re.M)
    assert [float(r[0]) for r in table] == [0.2, 0.45, 0.7]
    for alpha, *printed in table:
        x = np.array([float(r["mean_cost"]) for r in rows if float(r["alpha"]) == float(alpha)])
        assert x.size == 8
        q25, median, q75 = np.percentile(x, [25, 50, 75])
        ci = scipy.stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size)
        np.testing.assert_allclose([float(v) for v in printed], [median, q25, q75, x.mean(), ci], rtol=0, atol=5.1e-5)
    if importlib.util.find_spec("matplotlib") is not None:
        assert (tmp_path / "fig2-capacity.png").exists()
    # the CSV is an export of the store: rows lost from it come back, byte for byte
    exported = path.read_bytes()
    path.write_bytes(b"".join(exported.splitlines(keepends=True)[: 1 + 16]))
    assert reproduce("fig2-capacity", str(tmp_path), cfg) == text
    assert path.read_bytes() == exported


def test_workers_give_the_serial_results(tmp_path):
    serial = reproduce("fig1", str(tmp_path / "a"), ReproduceConfig(quick=True, progress=False))
    parallel = reproduce("fig1", str(tmp_path / "b"), ReproduceConfig(quick=True, workers=2, progress=False))
    assert serial == parallel
    key = lambda r: (r["n_agents"], r["policy"], r["seed"])
    a = sorted(_rows(tmp_path / "a" / "fig1.csv"), key=key)
    b = sorted(_rows(tmp_path / "b" / "fig1.csv"), key=key)
    assert a == b
    # the printed table against the CSV: LB, then mean +/- 95% t half-width per policy (3 decimals)
    lines = re.findall(r"^\s*(\d+)\s+(\d+\.\d{3})((?:\s+\S+ \+/- \S+)+)\s*$", serial, re.M)
    assert [int(n) for n, _, _ in lines] == [5, 10, 20, 40]
    gaps = []
    for n, lb, cells in lines:
        mine = [r for r in a if int(r["n_agents"]) == int(n)]
        assert float(lb) == pytest.approx(float(mine[0]["lower_bound"]), abs=5.1e-4)
        printed = [tuple(map(float, c)) for c in re.findall(r"(\S+) \+/- (\S+)", cells)]
        assert len(printed) == 5
        for (mean, ci), policy in zip(printed, ("relaxed", "matbp", "whittle", "matbp-wc", "greedy-cost")):
            x = np.array([float(r["mean_cost"]) for r in mine if r["policy"] == policy])
            assert x.size == 3
            half = scipy.stats.t.ppf(0.975, 2) * x.std(ddof=1) / np.sqrt(3)
            np.testing.assert_allclose([mean, ci], [x.mean(), half], rtol=0, atol=5.1e-4)
            if policy == "matbp":
                gaps.append(x.mean() - float(mine[0]["lower_bound"]))
    # the fitted decay of MATB-P's gap: least squares of log(gap) on log(N) and on N
    fit = re.search(r"log-log slope (\S+) \(R\^2 (\S+)\); exponential rate (\S+)/agent \(R\^2 (\S+)\)", serial)
    y = np.log(gaps)
    expect = []
    for x in (np.log([5, 10, 20, 40]), np.array([5.0, 10, 20, 40])):
        slope, icpt = np.polyfit(x, y, 1)
        expect += [slope, 1 - np.var(y - slope * x - icpt) / np.var(y)]
    printed = np.array([float(v) for v in fit.groups()])
    assert np.all(np.abs(printed - expect) <= [5.1e-4, 5.1e-4, 5.1e-5, 5.1e-4]), (printed, expect)


def test_ray_backend_smoke(tmp_path):
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'matbp-envs[ray]')")
    ray.init(num_cpus=1, include_dashboard=False, ignore_reinit_error=True)
    try:
        out = reproduce(
            "fig1", str(tmp_path), ReproduceConfig(quick=True, parallel_backend="ray", workers=1, progress=False)
        )
    finally:
        ray.shutdown()
    assert out == reproduce("fig1", str(tmp_path / "serial"), ReproduceConfig(quick=True, progress=False))


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match="seeds"):
        ReproduceConfig(seeds=1)
    with pytest.raises(ValueError, match="backend"):
        ReproduceConfig(parallel_backend="dask")
    with pytest.raises(ValueError, match="unknown figure"):
        reproduce("fig9", "unused")
    with pytest.raises(ValueError, match="horizon"):
        simulate_scheduling(NET, "matbp", [0], horizon=0)
    with pytest.raises(ValueError, match="seeds"):
        simulate_scheduling(NET, "matbp", [], horizon=5)


@pytest.fixture
def counted(monkeypatch):
    """The (scheduler, seeds) of every batched simulation from now on."""
    import matbp_envs.evaluation.harness as harness

    calls = []
    real_s, real_c = harness.simulate_scheduling, harness.simulate_consensus

    def scheduling(network, scheduler, seeds, *a, **k):
        calls.append((getattr(scheduler, "name", scheduler), [int(s) for s in seeds]))
        return real_s(network, scheduler, seeds, *a, **k)

    def consensus(network, scheduler, controller, seeds, *a, **k):
        calls.append((getattr(controller, "name", controller), [int(s) for s in seeds]))
        return real_c(network, scheduler, controller, seeds, *a, **k)

    monkeypatch.setattr(harness, "simulate_scheduling", scheduling)
    monkeypatch.setattr(harness, "simulate_consensus", consensus)
    return calls


def test_evaluations_in_a_store_compute_only_the_missing_runs(tmp_path, counted, quiet_assumption):
    from matbp_envs.evaluation.harness import evaluate_consensus
    from matbp_envs.evaluation.store import RunStore

    net = make_network(12, capacity=3, erasure_prob=0.2)
    plain = evaluate_scheduling(net, ["matbp", "whittle"], range(5), 60, 10)
    assert counted == [("matbp", [0, 1, 2, 3, 4]), ("whittle", [0, 1, 2, 3, 4])]
    with RunStore(tmp_path / "r.sqlite") as store:
        evaluate_scheduling(net, ["matbp", "whittle"], range(3), 60, 10, store=store)
        counted.clear()
        bound, rows = evaluate_scheduling(net, ["matbp", "whittle"], range(5), 60, 10, store=store)
        assert counted == [("matbp", [3, 4]), ("whittle", [3, 4])]
        assert bound == plain[0]
        for a, b in zip(rows, plain[1]):
            assert a.as_dict() == b.as_dict()
            np.testing.assert_array_equal(a.runs.mean_cost, b.runs.mean_cost)
            assert (a.runs.max_attempts, a.runs.saturated) == (b.runs.max_attempts, b.runs.saturated)
        # another burn-in, another network: other runs
        counted.clear()
        evaluate_scheduling(net, ["matbp"], range(2), 60, 11, store=store)
        evaluate_scheduling(make_network(12, capacity=4, erasure_prob=0.2), ["matbp"], range(2), 60, 10, store=store)
        assert counted == [("matbp", [0, 1])] * 2
        # consensus: the initial state is part of the configuration
        counted.clear()
        first = evaluate_consensus(net, "matbp", "zero", range(3), 20, store=store)
        again = evaluate_consensus(net, "matbp", "zero", range(3), 20, store=store)
        moved = evaluate_consensus(net, "matbp", "zero", range(3), 20, x0_mean=1.0, store=store)
        assert counted == [("zero", [0, 1, 2])] * 2
        np.testing.assert_array_equal(first.run_costs, again.run_costs)
        assert not np.array_equal(first.run_costs, moved.run_costs)
        np.testing.assert_array_equal(first.run_costs, evaluate_consensus(net, "matbp", "zero", range(3), 20).run_costs)


def test_what_names_a_policy_in_a_store(tmp_path):
    from matbp_envs.evaluation.harness import policy_key
    from matbp_envs.evaluation.store import RunStore, file_digest

    (tmp_path / "m.zip").write_bytes(b"model")
    (tmp_path / "m.json").write_text("{}")
    key = policy_key(f"sb3:{tmp_path / 'm'}")
    assert key == {"sb3": file_digest(tmp_path / "m.zip"), "sidecar": file_digest(tmp_path / "m.json")}
    assert policy_key(f"sb3:{tmp_path / 'm.zip'}") == key
    (tmp_path / "m.zip").write_bytes(b"retrained")
    assert policy_key(f"sb3:{tmp_path / 'm'}") != key
    with pytest.raises(ValueError, match="cannot read the model"):
        policy_key(f"sb3:{tmp_path / 'none'}")
    assert policy_key("whittle") == "whittle"
    sched = make_scheduler("whittle", NET)
    with pytest.raises(ValueError, match="store_key"):
        policy_key(sched)
    sched.store_key = {"custom": 1}
    assert policy_key(sched) == {"custom": 1}
    # an object without a key: fine for a store in memory, refused by one on disk
    plain = make_scheduler("matbp", NET)
    evaluate_scheduling(NET, [plain], [0], 20)
    with RunStore(tmp_path / "r.sqlite") as store, pytest.raises(ValueError, match="store_key"):
        evaluate_scheduling(NET, [plain], [0], 20, store=store)
