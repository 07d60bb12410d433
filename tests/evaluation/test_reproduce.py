"""``reproduce`` on its results store: other settings never reused, no row twice, a cut-short CSV
or an interrupted sweep resumed to the bytes of an uninterrupted one."""

from __future__ import annotations

import csv
import importlib.util
import io
import sqlite3

import pytest

import matbp_envs.evaluation.harness as harness
from matbp_envs import make_network, relaxed_solution
from matbp_envs.evaluation.reproduce import ReproduceConfig, reproduce, store_path
from matbp_envs.evaluation.store import RunStore

PLOTS = importlib.util.find_spec("matplotlib") is not None  # the PNGs need the plot extra

QUICK = ReproduceConfig(quick=True, progress=False)
NAME = "fig2-capacity"
ALPHAS = ("0.2", "0.45", "0.7")


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """The quick fig2-capacity of a fresh folder, 8 and 3 seeds: (printed text, CSV bytes)."""
    out = {}
    for seeds in (None, 3):
        d = tmp_path_factory.mktemp(f"fresh{seeds}")
        text = reproduce(NAME, str(d), ReproduceConfig(quick=True, progress=False, seeds=seeds))
        out[seeds] = (text, (d / f"{NAME}.csv").read_bytes())
    return out


@pytest.fixture
def computed(monkeypatch):
    """The seeds of every consensus simulation run from now on, per call."""
    calls = []
    real = harness.simulate_consensus

    def counting(network, scheduler, controller, seeds, *args, **kwargs):
        calls.append([int(s) for s in seeds])
        return real(network, scheduler, controller, seeds, *args, **kwargs)

    monkeypatch.setattr(harness, "simulate_consensus", counting)
    return calls


def csv_rows(data: bytes) -> list[dict]:
    return list(csv.DictReader(io.StringIO(data.decode(), newline="")))


def test_other_settings_are_never_reused(tmp_path, fresh, computed):
    """3 seeds, then the default 8 into the same folder: the second run computes seeds 3..7 of
    each point and nothing else, and its CSV and table are those of a fresh folder. (The CSV's
    resume key used to be (alpha, p): the 3-seed rows answered for 8.)"""
    reproduce(NAME, str(tmp_path), ReproduceConfig(quick=True, progress=False, seeds=3))
    assert computed == [[0, 1, 2]] * 3
    computed.clear()
    text = reproduce(NAME, str(tmp_path), QUICK)
    assert computed == [[3, 4, 5, 6, 7]] * 3
    assert (text, (tmp_path / f"{NAME}.csv").read_bytes()) == fresh[None]
    assert "8 runs per point" in text
    # and back to 3 seeds: all in the store, nothing computed, the CSV holds the 3-seed runs only
    computed.clear()
    assert reproduce(NAME, str(tmp_path), ReproduceConfig(quick=True, progress=False, seeds=3)) == fresh[3][0]
    assert computed == [] and (tmp_path / f"{NAME}.csv").read_bytes() == fresh[3][1]
    with RunStore(store_path(str(tmp_path))) as store:
        assert len(store) == 3 * 8


def test_a_second_run_into_one_folder_adds_no_row(tmp_path, fresh, computed):
    reproduce(NAME, str(tmp_path), QUICK)
    reproduce(NAME, str(tmp_path), QUICK)
    assert computed == [list(range(8))] * 3
    rows = csv_rows((tmp_path / f"{NAME}.csv").read_bytes())
    assert len(rows) == 3 * 8 and len({(r["alpha"], r["seed"]) for r in rows}) == 3 * 8
    assert (tmp_path / f"{NAME}.csv").read_bytes() == fresh[None][1]
    db = sqlite3.connect(tmp_path / "results.sqlite")
    assert db.execute("SELECT count(*), count(DISTINCT config || ' ' || seed) FROM results").fetchone() == (24, 24)


@pytest.mark.parametrize("with_store", [True, False])
def test_a_csv_ending_in_a_partial_line(tmp_path, fresh, computed, with_store):
    """A CSV cut short mid-line is not read at all: it is rewritten from the store (with one),
    or recomputed (a folder of an older version, no store). It used to be taken as done, and
    the truncated value used or a rerun failing on every try."""
    reproduce(NAME, str(tmp_path), QUICK)
    path = tmp_path / f"{NAME}.csv"
    data = path.read_bytes()
    cut = data[: data.rindex(b"\r\n", 0, len(data) - 2) + 9]  # the last line cut after 7 characters
    assert not cut.endswith(b"\n") and cut.count(b"\r\n") == 3 * 8
    path.write_bytes(cut)
    if not with_store:
        (tmp_path / "results.sqlite").unlink()
    computed.clear()
    assert reproduce(NAME, str(tmp_path), QUICK) == fresh[None][0]
    assert path.read_bytes() == fresh[None][1]
    assert computed == ([] if with_store else [list(range(8))] * 3)


@pytest.mark.parametrize("after", [0, 1, 2])
def test_an_interrupted_sweep_resumes_to_the_same_bytes(tmp_path, fresh, monkeypatch, after):
    """A Ctrl-C after ``after`` points: the CSV of an earlier run is left whole, the store has
    the finished points; the rerun computes the rest only."""
    reproduce(NAME, str(tmp_path), ReproduceConfig(quick=True, progress=False, seeds=3))
    before = (tmp_path / f"{NAME}.csv").read_bytes()
    real = harness.simulate_consensus
    calls = []

    def interrupted(network, scheduler, controller, seeds, *args, **kwargs):
        if len(calls) == after:
            raise KeyboardInterrupt
        calls.append(list(seeds))
        return real(network, scheduler, controller, seeds, *args, **kwargs)

    monkeypatch.setattr(harness, "simulate_consensus", interrupted)
    with pytest.raises(KeyboardInterrupt):
        reproduce(NAME, str(tmp_path), QUICK)
    assert (tmp_path / f"{NAME}.csv").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{NAME}.csv", *[f"{NAME}.png"] * PLOTS, "results.sqlite"]
    with RunStore(store_path(str(tmp_path))) as store:
        assert len(store) == 3 * 3 + 5 * after
    calls.clear()
    monkeypatch.setattr(harness, "simulate_consensus", lambda *a, **k: calls.append(a[3]) or real(*a, **k))
    assert reproduce(NAME, str(tmp_path), QUICK) == fresh[None][0]
    assert (tmp_path / f"{NAME}.csv").read_bytes() == fresh[None][1]
    assert calls == [[3, 4, 5, 6, 7]] * (3 - after)


def test_the_store_can_live_elsewhere(tmp_path, fresh):
    cfg = ReproduceConfig(quick=True, progress=False, store=str(tmp_path / "elsewhere.sqlite"))
    assert reproduce(NAME, str(tmp_path / "out"), cfg) == fresh[None][0]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [f"{NAME}.csv", *[f"{NAME}.png"] * PLOTS]
    with RunStore(tmp_path / "elsewhere.sqlite") as store:
        assert len(store) == 3 * 8


def test_heterogeneity_figure_tiny(tmp_path):
    """The links' spread sweep: a row per size, spread, policy and seed; each point's LB is the
    relaxed solution of its own links, and the PNG is written."""
    text = reproduce("heterogeneity", str(tmp_path), ReproduceConfig(quick=True, progress=False, seeds=2))
    assert text.startswith("heterogeneity: paper types, p = (0.2 - d, 0.2, 0.2 + d)")
    with open(tmp_path / "heterogeneity.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 3 * 4 * 2
    assert {r["policy"] for r in rows} == {"matbp", "matbp-wc", "whittle", "greedy-cost"}
    for r in rows:
        d, n = float(r["spread"]), int(r["n_agents"])
        links = (round(0.2 - d, 12), 0.2, round(0.2 + d, 12))
        assert r["erasure"] == "/".join(f"{q:g}" for q in links)
        lb = relaxed_solution(make_network(n, capacity_ratio=0.25, erasure_prob=links)).lower_bound
        assert float(r["lower_bound"]) == lb and int(r["capacity"]) == n // 4
        assert float(r["gap_to_lb"]) == pytest.approx(100 * (float(r["mean_cost"]) - lb) / lb, rel=1e-12)
        assert float(r["attempts_per_slot"]) <= n // 4
    assert (
        (tmp_path / "heterogeneity.png").stat().st_size > 0 if PLOTS else not (tmp_path / "heterogeneity.png").exists()
    )
