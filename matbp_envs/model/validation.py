"""Argument checks shared by every public constructor and function: errors name the argument."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["check_int", "check_real", "check_seed"]


def check_int(name: str, value, minimum: int | None = None) -> int:
    """``value`` as an int (integral floats accepted), or an error naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, (float, np.floating)) and float(value).is_integer():
            value = int(value)
        else:
            raise TypeError(f"{name} must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def check_real(name: str, value, lo: float | None = None, hi: float | None = None, *,
               open_lo: bool = False, open_hi: bool = False) -> float:
    """``value`` as a finite float in the given range (a real number, not a bool), or an error naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    low_bad = lo is not None and (value <= lo if open_lo else value < lo)
    high_bad = hi is not None and (value >= hi if open_hi else value > hi)
    if low_bad or high_bad:
        left = "(" if open_lo else "["
        right = ")" if open_hi else "]"
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        raise ValueError(f"{name} must be in {left}{lo_s}, {hi_s}{right}, got {value:g}")
    return value


def check_seed(name: str, seed) -> int | None:
    """A seed as Gymnasium takes it: None or a non-negative integer (not a bool, not a float)."""
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"{name} must be None or a non-negative integer, got {seed!r}")
    if seed < 0:
        raise ValueError(f"{name} must be None or a non-negative integer, got {seed}")
    return int(seed)
