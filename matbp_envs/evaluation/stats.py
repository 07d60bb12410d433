"""Summary statistics over independent runs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

__all__ = ["Summary", "summarise"]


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


def summarise(values) -> Summary:
    x = np.asarray(values, dtype=float)
    if x.size == 0 or not np.all(np.isfinite(x)):
        raise ValueError(f"need finite per-run values, got {x}")
    half = None
    if x.size > 1:
        half = float(stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size))
    q25, median, q75 = np.percentile(x, [25, 50, 75])
    return Summary(float(x.mean()), half, float(median), float(q25), float(q75), int(x.size))
