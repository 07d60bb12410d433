"""Feedback on long work: the progress bar of ``matbp evaluate`` and ``matbp reproduce`` (stderr,
at a terminal only, never with --quiet) and the batches it runs in, which change no result."""

from __future__ import annotations

import io
import sys

import pytest

from matbp_envs.cli import main
from matbp_envs.evaluation import harness, sweep
from matbp_envs.evaluation.harness import evaluate_consensus, evaluate_scheduling
from matbp_envs.model import make_network


class Terminal(io.StringIO):
    """stderr as a terminal would be (tqdm writes its bar there)."""

    def isatty(self) -> bool:
        return True


class Pipe(io.StringIO):
    def isatty(self) -> bool:
        return False


@pytest.fixture
def no_delay(monkeypatch):
    """The bar at once rather than after PROGRESS_DELAY seconds, and one batch per seed: the
    tests' jobs are short and small."""
    monkeypatch.setattr(sweep, "PROGRESS_DELAY", 0.0)
    monkeypatch.setattr(harness, "PROGRESS_WIDTH", 1)


def evaluate_stderr(monkeypatch, stream, *extra):
    monkeypatch.setattr("sys.stderr", stream)
    code = main(["evaluate", "--n-agents", "10", "--seeds", "4", "--horizon", "30", "--policies", "whittle", *extra])
    assert code == 0
    return stream.getvalue()


def test_evaluate_shows_a_bar_of_the_runs_at_a_terminal(monkeypatch, no_delay, capsys):
    err = evaluate_stderr(monkeypatch, Terminal())
    assert "4/4" in err and "run" in err
    assert "lower bound" in capsys.readouterr().out  # the table is on stdout, the bar is not


@pytest.mark.parametrize("flag", ["--quiet", "-q"])
def test_quiet_means_no_bar(monkeypatch, no_delay, capsys, flag):
    assert evaluate_stderr(monkeypatch, Terminal(), flag) == ""


def test_no_bar_when_stderr_is_not_a_terminal(monkeypatch, no_delay, capsys):
    assert evaluate_stderr(monkeypatch, Pipe()) == ""


def test_consensus_evaluate_shows_a_bar(monkeypatch, no_delay, capsys):
    monkeypatch.setattr("sys.stderr", Terminal())
    code = main(["evaluate", "--env", "consensus", "--n-agents", "10", "--seeds", "3", "--horizon", "20"])
    assert code == 0
    assert "3/3" in sys.stderr.getvalue()


def test_no_bar_for_a_job_shorter_than_the_delay(monkeypatch, capsys):
    monkeypatch.setattr(sweep, "PROGRESS_DELAY", 3600.0)
    assert evaluate_stderr(monkeypatch, Terminal()) == ""


def test_reproduce_follows_the_same_rules(monkeypatch, capsys, tmp_path):
    """reproduce asks its sweeps (the same bar as evaluate's) for a bar on the same rules."""
    from matbp_envs.evaluation import reproduce

    asked = []
    monkeypatch.setattr(reproduce, "reproduce", lambda name, out, cfg: asked.append(cfg.progress) or "")
    for stream, extra in ((Terminal(), []), (Terminal(), ["--quiet"]), (Pipe(), []), (Terminal(), ["--no-progress"])):
        monkeypatch.setattr("sys.stderr", stream)
        assert main(["reproduce", "fig1", "--quick", "--out", str(tmp_path / "out"), *extra]) == 0
    assert asked == [True, False, False, False]


def test_batches_for_a_bar_change_no_result(monkeypatch, quiet_assumption):
    """Split into one batch per seed (for the bar) or run in one: the same numbers."""
    net = make_network(n_agents=12, capacity=3, erasure_prob=0.2)
    monkeypatch.setattr(sweep, "PROGRESS_DELAY", 3600.0)
    plain = evaluate_scheduling(net, ["matbp", "greedy-age"], range(5), 40, 5)
    monkeypatch.setattr(harness, "PROGRESS_WIDTH", 1)
    split = evaluate_scheduling(net, ["matbp", "greedy-age"], range(5), 40, 5, progress=True)
    assert plain[0] == split[0]
    for a, b in zip(plain[1], split[1]):
        assert a.runs.mean_cost.tolist() == b.runs.mean_cost.tolist()
        assert a.runs.attempts_per_slot.tolist() == b.runs.attempts_per_slot.tolist()
    c_plain = evaluate_consensus(net, seeds=range(4), horizon=20)
    c_split = evaluate_consensus(net, seeds=range(4), horizon=20, progress=True)
    assert c_plain.run_costs.tolist() == c_split.run_costs.tolist()


@pytest.mark.parametrize(
    ("seeds", "agents", "workers", "expected"),
    [
        (10, 100, 1, 1),  # 10 x 100 agent-runs fit one batch of PROGRESS_WIDTH
        (10, 1 << 15, 1, 10),  # one run fills a batch
        (100, 1 << 15, 1, 20),  # at most PROGRESS_BATCHES
        (10, 1 << 14, 1, 5),  # two runs per batch
    ],
)
def test_batches_per_task(seeds, agents, workers, expected):
    assert harness.PROGRESS_WIDTH == 1 << 15 and harness.PROGRESS_BATCHES == 20
    per = -(-harness.PROGRESS_WIDTH // agents)
    assert expected == max(workers, min(20, -(-seeds // per)))  # the rule, spelled out
    assert harness.progress_batches(seeds, agents, workers, True) == expected
    assert sweep_batches(seeds, agents, workers) == expected
    assert sweep_batches(seeds, agents, workers, progress=False) == workers


def test_never_fewer_batches_than_workers():
    assert harness.progress_batches(3, 1 << 16, 4, True) == 4
    assert harness.progress_batches(30, 10, 3, False) == 3


def sweep_batches(seeds, agents, workers, progress=True):
    """How many batches ``evaluate_scheduling`` runs one policy in, counted from the calls."""
    calls = []
    real = harness.scheduling_runs

    def counting(**kw):
        calls.append(len(kw["seeds"]))
        return [
            {"seed": s, "mean_cost": 1.0, "attempts_per_slot": 0.0, "max_attempts": 0, "saturated": 0}
            for s in kw["seeds"]
        ]

    mp = pytest.MonkeyPatch()
    mp.setattr(harness, "scheduling_runs", counting)
    mp.setattr(sweep, "PROGRESS_DELAY", 3600.0)
    try:
        net = make_network(n_agents=agents, capacity=agents // 4, erasure_prob=0.2)
        evaluate_scheduling(net, ["round-robin"], range(seeds), 1, 0, workers=workers, core="numpy", progress=progress)
    finally:
        mp.undo()
    assert real is harness.scheduling_runs and sum(calls) == seeds
    return len(calls)
