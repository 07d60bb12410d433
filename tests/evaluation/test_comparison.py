"""matbp_envs.evaluation.comparison, records, tables and figures: final evaluations, the comparison
tables' rows, CSV, Markdown, figure; and baselines/compare.py --plot-only."""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from matbp_envs.evaluation.comparison import consensus_rows, evaluate_controllers, scheduling_rows
from matbp_envs.evaluation.figures import plot
from matbp_envs.evaluation.harness import simulate_consensus, simulate_scheduling
from matbp_envs.evaluation.records import COLUMNS, read_csv, read_training_csv, training_row, write_csv
from matbp_envs.evaluation.tables import format_controller_table, gap_line, markdown
from matbp_envs.model import make_network
from matbp_envs.theory.relaxed import relaxed_solution

ROOT = Path(__file__).resolve().parents[2]
COMMITTED = ROOT / "docs" / "baselines"
NET = make_network(n_agents=12, capacity_ratio=0.25, erasure_prob=0.2)
needs_matplotlib = pytest.mark.skipif(importlib.util.find_spec("matplotlib") is None, reason="needs matplotlib")


class Half:
    """U = -Z / 2: a fixed linear feedback (any deterministic rule will do)."""

    name = "half"

    def control(self, z, age, k):
        return -0.5 * z


def test_evaluate_controllers_runs_the_harness_and_pairs_the_gap():
    seeds = [3, 4, 5]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = evaluate_controllers(NET, Half(), "matbp", seeds, 20)
        runs = {c: simulate_consensus(NET, "matbp", c, seeds, 20).mean_cost for c in ("mfe", "zero")}
        runs["half"] = simulate_consensus(NET, "matbp", Half(), seeds, 20).mean_cost
    assert [r["controller"] for r in rows] == ["half", "mfe", "zero"]
    t975 = scipy.stats.t.ppf(0.975, 2)
    for r in rows:
        x = runs[r["controller"]]
        np.testing.assert_allclose(r["per_run"], x, rtol=1e-12)
        assert r["mean_cost"] == pytest.approx(x.mean(), rel=1e-12)
        assert r["ci95"] == pytest.approx(t975 * x.std(ddof=1) / np.sqrt(3), rel=1e-9)
        d = 100 * (x - runs["mfe"]) / runs["mfe"].mean()  # paired differences, in % of the MFE mean
        assert r["gap_to_mfe"] == pytest.approx(d.mean(), rel=1e-9, abs=1e-12)
        assert r["gap_ci95"] == pytest.approx(t975 * d.std(ddof=1) / np.sqrt(3), rel=1e-9, abs=1e-12)
    table = format_controller_table(rows).splitlines()
    assert len(table) == 4 and table[2].split()[:5] == [
        "mfe",
        f"{rows[1]['mean_cost']:.6g}",
        f"{rows[1]['ci95']:.4g}",
        "0.00%",
        "0.00",
    ]
    # without the MFE controller among the references there is no gap
    alone = evaluate_controllers(NET, None, "matbp", seeds, 20, references=("zero",))
    assert [r["controller"] for r in alone] == ["zero"] and alone[0]["gap_to_mfe"] is None


def test_gap_line_formats_the_figure_and_its_yardsticks():
    assert gap_line("LB", "ppo", 6.5734, 0.93, {"whittle": 4.0813, "greedy-cost": 8.372}) == (
        "gap to LB: ppo +6.57% +- 0.93% (whittle +4.08%, greedy-cost +8.37% on the same seeds)"
    )
    assert gap_line("MFE", "ppo", -0.5, None, {}) == "gap to MFE: ppo -0.50%"
    assert gap_line("MFE", "ppo", 1.0, 0.1, {"zero": 4.94e59}) == (
        "gap to MFE: ppo +1.00% +- 0.10% (zero +4.94e+59% on the same seeds)"
    )


def test_scheduling_and_consensus_rows_are_the_harness_runs():
    seeds = [0, 1]
    rows = scheduling_rows(
        NET,
        0.25,
        ["whittle", "greedy-age"],
        seeds,
        60,
        10,
        training={"whittle": {"num_timesteps": 7, "wall_seconds": 1.5}},
        paired_to={"greedy-age": "whittle"},
    )
    lb = relaxed_solution(NET).lower_bound
    whittle, greedy = (simulate_scheduling(NET, p, seeds, 60, 10) for p in ("whittle", "greedy-age"))
    d = 100 * (greedy.mean_cost - whittle.mean_cost) / lb  # paired differences, in % of LB
    assert rows[1]["paired_to"] == "whittle" and rows[1]["paired_gap"] == pytest.approx(d.mean(), rel=1e-9)
    assert rows[1]["paired_ci95"] == pytest.approx(scipy.stats.t.ppf(0.975, 1) * d.std(ddof=1) / np.sqrt(2), rel=1e-9)
    assert rows[0]["paired_to"] is None and rows[0]["paired_gap"] is None
    assert [r["saturated"] for r in rows[:2]] == [whittle.saturated, greedy.saturated]
    with pytest.raises(ValueError, match="paired_to"):
        scheduling_rows(NET, 0.25, ["whittle"], seeds, 60, 10, paired_to={"whittle": "matbp"})
    assert [r["policy"] for r in rows] == ["whittle", "greedy-age", "LB"]
    for r in rows[:2]:
        x = simulate_scheduling(NET, r["policy"], seeds, 60, 10).mean_cost
        assert r["mean_cost"] == pytest.approx(x.mean(), rel=1e-12)
        assert r["gap_to_lb"] == pytest.approx(100 * (x.mean() - lb) / lb, rel=1e-9)
        assert set(r) == set(COLUMNS) and r["alpha"] == 0.25 and r["capacity"] == 3 and r["n_runs"] == 2
    assert rows[0]["train_timesteps"] == 7 and rows[1]["train_timesteps"] is None
    assert rows[2]["mean_cost"] == pytest.approx(lb, rel=1e-12) and rows[2]["gap_to_lb"] == 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cons = consensus_rows(NET, 0.25, Half(), "matbp", seeds, 20)
    assert [r["policy"] for r in cons] == ["half", "mfe", "zero"]
    assert {r["problem"] for r in cons} == {"consensus (MATB-P)"} and cons[1]["gap_to_mfe"] == 0.0
    assert [r["paired_to"] for r in cons] == ["mfe", None, "mfe"] and cons[0]["paired_gap"] == cons[0]["gap_to_mfe"]


def test_training_row_rates_per_cpu_second():
    meta = {
        "problem": "consensus",
        "network": {"counts": [30, 30, 40]},
        "training": {"num_timesteps": 6_000_000, "wall_seconds": 400.0, "cpu_seconds": 300.0},
    }
    row = training_row("ppo", "m.zip", meta)
    # the consensus script counts agent-steps: 60,000 env steps of 100 agents
    assert row["n_agents"] == 100 and row["env_steps"] == 60_000 and row["agent_steps"] == 6_000_000
    assert row["env_steps_per_cpu_s"] == 200.0 and row["agent_steps_per_cpu_s"] == 20_000
    row = training_row("ppo", "s.zip", {**meta, "problem": "scheduling"})
    assert row["env_steps"] == 6_000_000 and row["agent_steps_per_cpu_s"] == 2_000_000
    assert training_row("x", "y.zip", {**meta, "training": {}})["env_steps_per_cpu_s"] is None


def test_csv_round_trip_and_the_committed_tables(tmp_path):
    rows = read_csv(COMMITTED / "results.csv")
    sched = [r for r in rows if r["problem"] == "scheduling"]
    ns = sorted({r["n_agents"] for r in sched})
    assert ns == [10, 100, 900, 10_000] and all(r["feasible"] for r in sched)
    for n in ns:  # each network's rows end with LB, which has no CI
        group = [r for r in sched if r["n_agents"] == n]
        assert group[-1]["policy"] == "LB" and group[-1]["ci95"] is None and group[-1]["gap_to_lb"] == 0.0
    cons = [r for r in rows if r["problem"].startswith("consensus")]
    assert sorted({r["n_agents"] for r in cons}) == [100, 900]
    write_csv(tmp_path / "again.csv", rows)
    assert read_csv(tmp_path / "again.csv") == rows
    # the committed Markdown is the tables of the committed CSVs
    text = (COMMITTED / "results.md").read_text()
    command = re.search(r"^Command: `(.*)`$", text, re.M).group(1)
    training = read_training_csv(COMMITTED / "training.csv")
    assert markdown(rows, "full", command, training=training) == text
    (tmp_path / "bad.csv").write_text("problem,policy\nscheduling,ppo\n")
    with pytest.raises(ValueError, match="columns"):
        read_csv(tmp_path / "bad.csv")
    with pytest.raises(ValueError, match="columns"):
        read_training_csv(tmp_path / "bad.csv")


def test_rows_of_per_type_links_survive_the_csv(tmp_path):
    net = make_network(12, capacity=3, erasure_prob=(0.1, 0.2, 0.4))
    rows = scheduling_rows(net, 0.25, ["whittle"], [0, 1], 30, 0)
    assert {r["p"] for r in rows} == {(0.1, 0.2, 0.4)}
    write_csv(tmp_path / "het.csv", rows)
    assert "0.1/0.2/0.4" in (tmp_path / "het.csv").read_text()
    assert read_csv(tmp_path / "het.csv") == rows
    assert "p = 0.1/0.2/0.4" in markdown(rows, "full", "cmd")


def _bars(ax):
    from matplotlib.container import BarContainer

    return [b for c in ax.containers if isinstance(c, BarContainer) for b in c]


@needs_matplotlib
def test_plot_draws_gaps_on_linear_axes_and_names_the_diverging(tmp_path):
    rows = read_csv(COMMITTED / "results.csv")
    fig = plot(rows, tmp_path / "results.png")
    assert (tmp_path / "results.png").stat().st_size > 10_000
    sched, cons = fig.axes[:2]
    assert sched.get_yscale() == cons.get_yscale() == "linear"
    # a policy absent at some N (the flat MLP acts at its training N only) has an empty (NaN) bar there
    heights = sorted(round(b.get_height(), 9) for b in _bars(sched) if np.isfinite(b.get_height()))
    expect = sorted(
        round(r["gap_to_lb"], 9) for r in rows if r["problem"] == "scheduling" and r["policy"] not in ("LB", "random")
    )
    assert heights == expect and max(heights) < 100
    names = [p for p in dict.fromkeys(r["policy"] for r in rows if r["problem"] == "scheduling") if p != "LB"]
    assert [t.get_text() for t in sched.get_xticklabels()] == names
    notes = " ".join(t.get_text() for ax in fig.axes for t in ax.texts)
    assert "zero at N = 100" in notes and "zero at N = 900" in notes
    drawn = [r for r in rows if r["problem"].startswith("consensus") and r["policy"] not in ("mfe", "zero")]
    assert [round(b.get_height(), 9) for b in _bars(cons)] == [round(r["gap_to_mfe"], 9) for r in drawn]
    assert [t.get_text() for t in cons.get_xticklabels()] == [f"{r['policy']}\nN = {r['n_agents']}" for r in drawn]


@needs_matplotlib
def test_compare_plot_only_redraws_from_the_csv(tmp_path):
    shutil.copy(COMMITTED / "results.csv", tmp_path / "results.csv")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    proc = subprocess.run(
        [sys.executable, "baselines/compare.py", "--plot-only", "--out", str(tmp_path)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "results.png").stat().st_size > 10_000
    assert (tmp_path / "results.csv").read_bytes() == (COMMITTED / "results.csv").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.csv", "results.png"]
    proc = subprocess.run(
        [sys.executable, "baselines/compare.py", "--plot-only", "--out", str(tmp_path / "none")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2 and "no " in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_tables_from_a_store_are_the_tables_computed_afresh(tmp_path, monkeypatch):
    """Rows built from a results store equal those computed without one, and a rebuild with the
    store computes nothing; the committed CSV is written back byte for byte."""
    import matbp_envs.evaluation.harness as harness
    from matbp_envs.evaluation.harness import policy_key
    from matbp_envs.evaluation.store import RunStore

    seeds = [0, 1, 2]
    half = Half()
    half.store_key = {"controller": "half"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fresh = (
            scheduling_rows(NET, 0.25, ["whittle", "matbp"], seeds, 40, 5),
            consensus_rows(NET, 0.25, half, "matbp", seeds, 20),
        )
        with RunStore(tmp_path / "r.sqlite") as store:
            first = (
                scheduling_rows(NET, 0.25, ["whittle", "matbp"], seeds, 40, 5, store=store),
                consensus_rows(NET, 0.25, half, "matbp", seeds, 20, store=store),
            )
            calls = []
            monkeypatch.setattr(harness, "simulate_scheduling", lambda *a, **k: calls.append(a))
            monkeypatch.setattr(harness, "simulate_consensus", lambda *a, **k: calls.append(a))
            again = (
                scheduling_rows(NET, 0.25, ["whittle", "matbp"], seeds, 40, 5, store=store),
                consensus_rows(NET, 0.25, half, "matbp", seeds, 20, store=store),
            )
            assert len(store) == 2 * 3 + 3 * 3
    assert calls == [] and first == fresh == again
    assert policy_key(half) == {"controller": "half"}
    write_csv(tmp_path / "again.csv", read_csv(COMMITTED / "results.csv"))
    assert (tmp_path / "again.csv").read_bytes() == (COMMITTED / "results.csv").read_bytes()


def test_the_names_that_moved_still_import_from_comparison_with_a_warning(tmp_path):
    import matbp_envs.evaluation.comparison as comparison
    from matbp_envs.evaluation import records, tables

    with pytest.warns(DeprecationWarning, match="matbp_envs.evaluation.tables"):
        assert comparison.markdown is tables.markdown
    with pytest.warns(DeprecationWarning, match=r"records.write_csv\(path, rows\)"):
        comparison.write_csv(read_csv(COMMITTED / "results.csv"), tmp_path / "old.csv")
    assert records.read_csv(tmp_path / "old.csv") == read_csv(COMMITTED / "results.csv")
    with pytest.raises(AttributeError, match="no_such_name"):
        comparison.no_such_name  # noqa: B018
