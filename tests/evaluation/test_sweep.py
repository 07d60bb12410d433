"""matbp_envs.evaluation.sweep and parallel: only the missing runs computed, interrupts harmless,
workers ended with the sweep."""

from __future__ import annotations

import contextlib
import os
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from matbp_envs.evaluation.parallel import run_calls
from matbp_envs.evaluation.store import RunStore
from matbp_envs.evaluation.sweep import Task, run_sweep


def value(point: int, seed: int) -> float:
    """The 'run' of a point and a seed: a draw from its own stream, as the harness's runs are."""
    return float(np.random.default_rng([point, seed]).normal())


class Budget:
    """Calls allowed before a KeyboardInterrupt (None: any number); the seeds of every call."""

    def __init__(self, calls=None):
        self.left, self.calls = calls, []


def run_point(point: int, seeds: list[int], budget: Budget | None = None) -> list[dict]:
    if budget is not None:
        if budget.left == 0:
            raise KeyboardInterrupt
        budget.left = None if budget.left is None else budget.left - 1
        budget.calls.append((point, list(seeds)))
    return [{"seed": s, "point": point, "value": value(point, s)} for s in seeds]


def tasks(points, seeds, budget=None, horizon=10):
    return [
        Task({"command": "test", "point": p, "horizon": horizon}, seeds, run_point, {"point": p, "budget": budget})
        for p in points
    ]


def expected(points, seeds):
    return [[{"seed": s, "point": p, "value": value(p, s)} for s in seeds] for p in points]


def test_only_the_missing_runs_are_computed():
    budget = Budget()
    with RunStore(":memory:") as store:
        assert run_sweep(tasks([0, 1], [0, 1, 2], budget), store) == expected([0, 1], [0, 1, 2])
        assert budget.calls == [(0, [0, 1, 2]), (1, [0, 1, 2])]
        budget.calls.clear()
        # more seeds, one more point: exactly what the store lacks, the rest read back
        assert run_sweep(tasks([0, 1, 2], [0, 1, 2, 3, 4], budget), store) == expected([0, 1, 2], [0, 1, 2, 3, 4])
        assert budget.calls == [(0, [3, 4]), (1, [3, 4]), (2, [0, 1, 2, 3, 4])]
        budget.calls.clear()
        # another horizon is another configuration: nothing reused
        run_sweep(tasks([0], [0, 1], budget, horizon=20), store)
        assert budget.calls == [(0, [0, 1])]
        assert len(store) == 2 * 5 + 5 + 2
        # chunks split a task's missing seeds into batches, same rows
        budget.calls.clear()
        assert run_sweep(tasks([3], list(range(7)), budget), store, chunks=3) == expected([3], range(7))
        assert budget.calls == [(3, [0, 1, 2]), (3, [3, 4]), (3, [5, 6])]


def wrong_seeds(seeds):
    return [{"seed": s + 1} for s in seeds]


def test_a_task_returning_other_seeds_is_caught_before_the_store():
    with RunStore(":memory:") as store:
        with pytest.raises(RuntimeError, match="wrong_seeds returned the runs of seeds"):
            run_sweep([Task({"command": "test"}, [0, 1], wrong_seeds)], store)
        assert len(store) == 0


@settings(max_examples=40, deadline=None)
@given(
    runs=st.lists(
        st.tuples(
            st.lists(st.integers(0, 3), min_size=1, max_size=4, unique=True),
            st.lists(st.integers(0, 7), min_size=1, max_size=8, unique=True),
            st.integers(0, 4),
            st.integers(1, 3),
        ),
        max_size=6,
    )
)
def test_any_interleaving_of_interrupted_runs_gives_the_same_export(runs):
    """Runs of any points and seeds, each cut short by a Ctrl-C after some batches, then the full
    sweep: its rows are those of one uninterrupted sweep, each run stored once."""
    with RunStore(":memory:") as store:
        stored = set()
        for points, seeds, allowed, chunks in runs:
            budget = Budget(allowed)
            with contextlib.suppress(KeyboardInterrupt):
                run_sweep(tasks(points, seeds, budget), store, chunks=chunks)
            for p, batch in budget.calls:
                assert not stored & {(p, s) for s in batch}, "a stored run was computed again"
                stored |= {(p, s) for s in batch}
            assert len(store) == len(stored)
        assert run_sweep(tasks(range(4), range(8)), store) == expected(range(4), range(8))
        assert len(store) == 4 * 8


def test_workers_give_the_serial_rows():
    with RunStore(":memory:") as a, RunStore(":memory:") as b:
        serial = run_sweep(tasks([0, 1, 2], list(range(5))), a)
        assert run_sweep(tasks([0, 1, 2], list(range(5))), b, workers=2, chunks=2) == serial


def worker_pid(pause: float) -> int:
    time.sleep(pause)
    return os.getpid()


def test_an_interrupt_ends_the_workers(processes):
    """A KeyboardInterrupt in the sweep's loop (where a Ctrl-C lands) ends the worker processes
    before it propagates."""
    pids = set()
    with pytest.raises(KeyboardInterrupt):
        with contextlib.closing(run_calls([(worker_pid, (0.2,), {}) for _ in range(100)], 2)) as results:
            for pid in results:
                pids.add(pid)
                if len(pids) == 2:
                    raise KeyboardInterrupt
    assert len(pids) == 2 and os.getpid() not in pids
    assert processes.wait_gone(pids, timeout=10) == []
