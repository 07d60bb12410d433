"""Seed streams: one run, one seed, three independent generators.

The channel stream equals Gymnasium's ``np_random`` for the same seed, so ``matbp/Scheduling-v0``
reset with seed s, the game's embedded scheduler and harness run s see the same erasures.
"""

from __future__ import annotations

import numpy as np

__all__ = ["channel_rng", "scheduler_rng", "noise_rng", "run_streams"]


def channel_rng(seed: int | None) -> np.random.Generator:
    """Erasures and tie-breaks (what ``gymnasium.Env.np_random`` is after ``reset(seed=seed)``)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))


def scheduler_rng(seed: int) -> np.random.Generator:
    """Randomness of a reference scheduler (boundary randomisation, the random policy)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(1,))))


def noise_rng(seed: int) -> np.random.Generator:
    """Initial states and process noise of the game."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(2,))))


def run_streams(seed: int) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """(channel, scheduler, noise) generators of one run."""
    return channel_rng(seed), scheduler_rng(seed), noise_rng(seed)
