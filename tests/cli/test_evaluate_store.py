"""``matbp evaluate --store``: runs kept, reruns compute what is missing, Ctrl-C says how to resume."""

from __future__ import annotations

import json

import pytest

import matbp_envs.evaluation.harness as harness
from matbp_envs.cli import main

BASE = [
    "evaluate",
    "--n-agents",
    "12",
    "--capacity",
    "3",
    "--policies",
    "matbp,whittle",
    "--horizon",
    "40",
    "--burn-in",
    "5",
    "--json",
]


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture
def computed(monkeypatch):
    calls = []
    real = harness.simulate_scheduling

    def counting(network, scheduler, seeds, *a, **k):
        calls.append([int(s) for s in seeds])
        return real(network, scheduler, seeds, *a, **k)

    monkeypatch.setattr(harness, "simulate_scheduling", counting)
    return calls


def test_more_seeds_into_a_store_compute_only_the_new_ones(capsys, tmp_path, computed):
    store = str(tmp_path / "runs.sqlite")
    assert run(capsys, *BASE, "--seeds", "3", "--store", store)[0] == 0
    assert computed == [[0, 1, 2]] * 2
    computed.clear()
    code, out, _ = run(capsys, *BASE, "--seeds", "5", "--store", store, "--csv", str(tmp_path / "runs.csv"))
    assert code == 0 and computed == [[3, 4]] * 2
    computed.clear()
    _, fresh, _ = run(capsys, *BASE, "--seeds", "5")
    assert computed == [[0, 1, 2, 3, 4]] * 2
    assert json.loads(out) == json.loads(fresh)
    lines = (tmp_path / "runs.csv").read_text().splitlines()
    assert lines[0] == "policy,seed,mean_cost,attempts_per_slot,lower_bound,horizon,burn_in" and len(lines) == 11
    # the same seeds again: nothing to compute
    computed.clear()
    assert run(capsys, *BASE, "--seeds", "5", "--store", store)[1] == out and computed == []


def test_a_store_that_cannot_be_opened_fails_before_the_work(capsys, tmp_path, computed):
    code, out, err = run(capsys, *BASE, "--store", str(tmp_path / "no" / "runs.sqlite"))
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and "--store" in err and "no directory" in err
    (tmp_path / "text.sqlite").write_text("not a database " * 50)
    code, _, err = run(capsys, *BASE, "--store", str(tmp_path / "text.sqlite"))
    assert code == 2 and "not a usable results store" in err and computed == []


@pytest.mark.parametrize("with_store", [True, False])
def test_ctrl_c_prints_one_line_and_the_rerun_resumes(capsys, tmp_path, monkeypatch, with_store):
    store = ["--store", str(tmp_path / "runs.sqlite")] if with_store else []
    real = harness.simulate_scheduling
    calls = []

    def interrupted(network, scheduler, seeds, *a, **k):
        if calls:
            raise KeyboardInterrupt
        calls.append(list(seeds))
        return real(network, scheduler, seeds, *a, **k)

    monkeypatch.setattr(harness, "simulate_scheduling", interrupted)
    code, out, err = run(capsys, *BASE, "--seeds", "4", *store, "--csv", str(tmp_path / "runs.csv"))
    assert code == 130 and out == "" and len(err.strip().splitlines()) == 1
    assert ("run the same command again to resume" if with_store else "add --store PATH") in err
    assert not (tmp_path / "runs.csv").exists()
    monkeypatch.setattr(harness, "simulate_scheduling", lambda *a, **k: calls.append(list(a[2])) or real(*a, **k))
    calls.clear()
    code, out, _ = run(capsys, *BASE, "--seeds", "4", *store)
    assert code == 0 and calls == ([[0, 1, 2, 3]] if with_store else [[0, 1, 2, 3]] * 2)
