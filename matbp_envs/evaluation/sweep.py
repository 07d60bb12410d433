"""Sweeps: configurations x seeds, run in worker processes, kept in a results store.

A task is one configuration and the seeds it wants. Only the seeds the store lacks are run, in
batches (one call per task, or ``chunks`` calls to spread one task over the workers); each
finished batch is written to the store by this process in one transaction. So an interrupted
sweep run again computes exactly what is missing, whatever else the store holds, and results do
not depend on the number of workers or on how the seeds were batched: every run draws from its
own seed.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from matbp_envs.evaluation.parallel import run_calls
from matbp_envs.evaluation.store import RunStore

__all__ = ["Task", "run_sweep", "STORE_NAME"]

STORE_NAME = "results.sqlite"  # the store of a sweep that writes its CSVs into a folder
PROGRESS_DELAY = 2.0  # seconds before a progress bar shows: a shorter job finishes without one


@dataclass(frozen=True)
class Task:
    """``fn(seeds=[...], **kwargs)`` returns one row dict per seed, in order, each with its
    ``"seed"``; ``config`` names everything those rows depend on (see
    :class:`~matbp_envs.evaluation.store.RunStore`); ``fields``: what every row must hold (a
    stored row without one is an error, not a KeyError later)."""

    config: dict
    seeds: Sequence[int]
    fn: Callable
    kwargs: dict = field(default_factory=dict)
    fields: Sequence[str] = ()


def _batches(seeds: list[int], chunks: int) -> list[list[int]]:
    if not seeds:
        return []
    k = max(1, min(chunks, len(seeds)))
    return [[int(s) for s in c] for c in np.array_split(np.array(seeds, dtype=np.int64), k)]


def run_sweep(
    tasks: Sequence[Task],
    store: RunStore,
    workers: int = 1,
    parallel_backend: str = "loky",
    progress: bool = False,
    desc: str = "runs",
    chunks: int = 1,
) -> list[list[dict]]:
    """Run what ``store`` lacks of ``tasks``; return, per task, the rows of its seeds in order.

    ``progress``: a bar of the runs on stderr, shown once the sweep has lasted
    :data:`PROGRESS_DELAY` seconds; it moves when a batch finishes (``chunks`` batches per task).
    """
    from tqdm.auto import tqdm

    todo = [(t, batch) for t in tasks for batch in _batches(store.missing(t.config, t.seeds), chunks)]
    total = sum(len(t.seeds) for t in tasks)
    calls = [(t.fn, (), {**t.kwargs, "seeds": batch}) for t, batch in todo]
    with (
        tqdm(
            total=total,
            initial=total - sum(len(b) for _, b in todo),
            disable=not progress,
            desc=desc,
            unit="run",
            delay=PROGRESS_DELAY,
            file=sys.stderr,
            dynamic_ncols=True,
        ) as bar,
        contextlib.closing(run_calls(calls, workers, parallel_backend)) as results,
    ):
        for (task, batch), rows in zip(todo, results):
            got = [r.get("seed") for r in rows]
            if got != batch:
                raise RuntimeError(
                    f"{getattr(task.fn, '__name__', task.fn)} returned the runs of seeds {got} for seeds {batch}"
                )
            store.put(task.config, rows)
            bar.update(len(batch))
    return [store.get(t.config, t.seeds, t.fields) for t in tasks]
