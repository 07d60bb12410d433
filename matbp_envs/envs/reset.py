"""What every env of the package checks about reset(): arguments first, and no step before it."""

from __future__ import annotations

from gymnasium import error

from matbp_envs.model import check_seed

__all__ = ["ResetNeeded", "check_reset_args"]


class ResetNeeded(error.ResetNeeded, RuntimeError):
    """``step`` before a successful ``reset``: Gymnasium's ``ResetNeeded`` (and a RuntimeError,
    as the envs raised before)."""


def check_reset_args(seed, options):
    """``seed`` checked (None or a non-negative integer) and ``options`` (None or a dict), before
    a reset touches any state: a refused reset leaves the env as it was."""
    seed = check_seed("seed", seed)
    if options is not None and not isinstance(options, dict):
        raise TypeError(f"options must be a dict or None, got {type(options).__name__}")
    return seed
