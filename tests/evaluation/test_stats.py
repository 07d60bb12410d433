"""Summary statistics at the edges of float range."""

from __future__ import annotations

import math
import statistics
import warnings

import pytest
from scipy import stats

from matbp_envs.evaluation.stats import summarise, t_half_width


@pytest.mark.parametrize("scale", [1.0, 1e150, 1e199, 1e300])
def test_the_half_width_of_huge_costs_is_finite_and_scales(scale):
    base = [7.9, 5.9, 6.4, 7.1]
    expected = scale * stats.t.ppf(0.975, 3) * statistics.stdev(base) / math.sqrt(4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow on the way either
        got = t_half_width([scale * b for b in base])
    assert got == pytest.approx(expected, rel=1e-12)
    assert summarise([scale * b for b in base]).ci95 == pytest.approx(expected, rel=1e-12)
