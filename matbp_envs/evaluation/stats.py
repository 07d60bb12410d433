"""Summary statistics over independent runs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from matbp_envs.model.numerics import student_t_quantile

__all__ = ["Summary", "summarise", "t_half_width", "paired_gap"]


@dataclass(frozen=True)
class Summary:
    """Mean with its 95% t-interval half-width, and the box-plot statistics, over runs."""

    mean: float
    ci95: float | None  # None for a single run
    median: float
    q25: float
    q75: float
    n_runs: int

    def gap(self, bound: float) -> tuple[float, float | None]:
        """Gap to a positive bound in percent, with the half-width of its 95% interval."""
        half = None if self.ci95 is None else 100.0 * self.ci95 / bound
        return 100.0 * (self.mean - bound) / bound, half


def t_half_width(values, level: float = 0.95) -> float | None:
    """Half-width of the Student-t interval of the mean at ``level`` (None for a single value)."""
    x = np.asarray(values, dtype=float).reshape(-1)
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    if x.size < 2:
        return None
    with np.errstate(over="ignore"):
        std = x.std(ddof=1)
    if not np.isfinite(std) and np.isfinite(x).all():
        # the squares overflow (costs near 1e199): scale by the largest deviation first
        d = x - x.mean()
        scale = np.abs(d).max()
        std = scale * np.sqrt(np.sum((d / scale) * (d / scale)) / (x.size - 1))
    return float(student_t_quantile(0.5 + level / 2, x.size - 1) * std / np.sqrt(x.size))


def paired_gap(values, reference, scale: float | None = None) -> tuple[float, float | None]:
    """Gap of ``values`` to ``reference`` in percent of ``scale`` (default the reference mean; a
    bound such as LB for schedulers), with the 95% half-width of the paired interval (run i of
    both on the same seed: common random numbers)."""
    x, ref = np.asarray(values, dtype=float), np.asarray(reference, dtype=float)
    if x.shape != ref.shape or x.ndim != 1 or x.size == 0:
        raise ValueError(f"values and reference must be paired runs of one shape, got {x.shape} and {ref.shape}")
    d = 100.0 * (x - ref) / (ref.mean() if scale is None else scale)
    return float(d.mean()), t_half_width(d)


def summarise(values) -> Summary:
    x = np.asarray(values, dtype=float)
    if x.size == 0 or not np.all(np.isfinite(x)):
        raise ValueError(f"need finite per-run values, got {x}")
    half = t_half_width(x)
    q25, median, q75 = np.percentile(x, [25, 50, 75])
    return Summary(float(x.mean()), half, float(median), float(q25), float(q75), int(x.size))
