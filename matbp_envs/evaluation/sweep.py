"""Sweeps: points x policies x seeds, run in worker processes, resumable from a CSV.

Each task (one point, one policy, all its seeds batched) returns rows; finished tasks are appended
to the CSV as they complete, so an interrupted sweep re-run with the same arguments only runs what
is missing. Results do not depend on the number of workers: every run draws from its own seed.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from typing import Callable, Sequence

from matbp_envs.evaluation.parallel import run_calls

__all__ = ["Task", "run_sweep", "read_rows"]


@dataclass(frozen=True)
class Task:
    """One unit of work: ``fn(**kwargs)`` returns a list of row dicts (one per run)."""

    key: tuple          # identifies the task in the CSV, e.g. ("fig1", 50, "matbp")
    fn: Callable
    kwargs: dict


def read_rows(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _task_key(row: dict, key_fields: Sequence[str]) -> tuple:
    return tuple(str(row[k]) for k in key_fields)


def run_sweep(tasks: Sequence[Task], csv_path: str, key_fields: Sequence[str], fieldnames: Sequence[str],
              workers: int = 1, backend: str = "loky", progress: bool = True) -> list[dict]:
    """Run the tasks missing from ``csv_path``; return all rows (old and new) of these tasks."""
    from tqdm.auto import tqdm

    done = {_task_key(r, key_fields) for r in read_rows(csv_path)}
    todo = [t for t in tasks if tuple(str(k) for k in t.key) not in done]
    new_file = not os.path.exists(csv_path)
    os.makedirs(os.path.dirname(os.path.abspath(csv_path)), exist_ok=True)
    with open(csv_path, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(fieldnames))
        if new_file:
            writer.writeheader()
        bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), disable=not progress,
                   desc=os.path.basename(csv_path), unit="task")
        if backend == "ray":
            from ray.util.joblib import register_ray

            register_ray()
        results = run_calls([(t.fn, (), t.kwargs) for t in todo], workers, backend)
        for rows in results:
            writer.writerows(rows)
            f.flush()
            bar.update(1)
        bar.close()
    wanted = {tuple(str(k) for k in t.key) for t in tasks}
    return [r for r in read_rows(csv_path) if _task_key(r, key_fields) in wanted]

