"""The comparison tables' rows on file: the CSV of :data:`COLUMNS` and the training CSV of
:data:`TRAINING_COLUMNS`, written whole or not at all and typed again when read."""

from __future__ import annotations

import csv
from collections.abc import Sequence

from matbp_envs.evaluation.store import write_csv as export_csv

__all__ = ["COLUMNS", "TRAINING_COLUMNS", "p_text", "write_csv", "read_csv", "training_row", "read_training_csv"]

COLUMNS = (
    "problem",
    "n_agents",
    "capacity",
    "alpha",
    "p",
    "policy",
    "mean_cost",
    "ci95",
    "gap_to_lb",
    "gap_to_mfe",
    "attempts_per_slot",
    "feasible",
    "n_runs",
    "horizon",
    "burn_in",
    "train_timesteps",
    "train_seconds",
    "saturated",
    "paired_to",
    "paired_gap",
    "paired_ci95",
)
# Rows of the training table (training_row, read_training_csv).
TRAINING_COLUMNS = (
    "problem",
    "policy",
    "model",
    "n_agents",
    "env_steps",
    "agent_steps",
    "wall_seconds",
    "cpu_seconds",
    "env_steps_per_cpu_s",
    "agent_steps_per_cpu_s",
)


def p_text(p) -> str | float:
    """p of the rows: one number, or one per type as ``0.1/0.2/0.4`` (one CSV cell)."""
    return "/".join(repr(float(q)) for q in p) if isinstance(p, (tuple, list)) else p


def write_csv(path, rows: Sequence[dict]) -> None:
    """The rows as a CSV of :data:`COLUMNS` (None as an empty cell), written atomically; the path
    first, as in :func:`~matbp_envs.evaluation.store.write_csv`."""
    export_csv(path, COLUMNS, [{**r, "p": p_text(r.get("p"))} for r in rows])


_INTS = ("n_agents", "capacity", "n_runs", "horizon", "burn_in", "train_timesteps", "saturated")
_FLOATS = (
    "alpha",
    "p",
    "mean_cost",
    "ci95",
    "gap_to_lb",
    "gap_to_mfe",
    "attempts_per_slot",
    "train_seconds",
    "paired_gap",
    "paired_ci95",
)


def read_csv(path) -> list[dict]:
    """The rows of :func:`write_csv`, typed again (empty cells are None)."""
    with open(path, newline="") as fh:
        raw = list(csv.DictReader(fh))
    if raw and set(raw[0]) != set(COLUMNS):
        raise ValueError(f"{path}: columns must be {COLUMNS}, got {tuple(raw[0])}")
    rows = []
    for r in raw:
        row = {}
        for k, v in r.items():
            if v == "":
                row[k] = None
            elif k in _INTS:
                row[k] = int(v)
            elif k == "p" and "/" in v:
                row[k] = tuple(float(q) for q in v.split("/"))
            elif k in _FLOATS:
                row[k] = float(v)
            elif k == "feasible":
                row[k] = v == "True"
            else:
                row[k] = v
        rows.append(row)
    return rows


def training_row(policy: str, model: str, meta: dict) -> dict:
    """A row of :data:`TRAINING_COLUMNS` from a model's sidecar ``meta``: its steps, seconds and
    rates per CPU-second (one torch thread: wall time on a shared machine depends on its load).
    The scheduling script counts env steps, the consensus one agent-steps (N per env step)."""
    t = meta.get("training", {})
    n = int(sum(meta["network"]["counts"]))
    steps, cpu = t.get("num_timesteps"), t.get("cpu_seconds")
    env_steps = None if steps is None else (steps if meta["problem"] == "scheduling" else steps / n)
    rate = None if not (env_steps and cpu) else env_steps / cpu
    return {
        "problem": meta["problem"],
        "policy": policy,
        "model": model,
        "n_agents": n,
        "env_steps": None if env_steps is None else int(round(env_steps)),
        "agent_steps": None if env_steps is None else int(round(env_steps * n)),
        "wall_seconds": t.get("wall_seconds"),
        "cpu_seconds": cpu,
        "env_steps_per_cpu_s": None if rate is None else round(rate, 1),
        "agent_steps_per_cpu_s": None if rate is None else int(round(rate * n)),
    }


def read_training_csv(path) -> list[dict]:
    """The rows of a training CSV (:data:`TRAINING_COLUMNS`), typed again."""
    with open(path, newline="") as fh:
        raw = list(csv.DictReader(fh))
    if raw and tuple(raw[0]) != TRAINING_COLUMNS:
        raise ValueError(f"{path}: columns must be {TRAINING_COLUMNS}, got {tuple(raw[0])}")
    ints = ("n_agents", "env_steps", "agent_steps", "agent_steps_per_cpu_s")
    floats = ("wall_seconds", "cpu_seconds", "env_steps_per_cpu_s")
    return [
        {k: None if v == "" else int(v) if k in ints else float(v) if k in floats else v for k, v in r.items()}
        for r in raw
    ]
