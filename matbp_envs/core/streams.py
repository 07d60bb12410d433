"""Seed streams: one run, one seed, three independent generators.

The channel stream equals Gymnasium's ``np_random`` for the same seed, so ``matbp/Scheduling-v0``
reset with seed s, the game's embedded scheduler and harness run s see the same erasures.
"""

from __future__ import annotations

import numpy as np

from matbp_envs.model import check_int

__all__ = ["channel_rng", "scheduler_rng", "noise_rng", "run_streams", "RawStream", "as_raw_stream"]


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


class RawStream:
    """Per-run raw 64-bit draws, ``width`` per run and slot, fetched from each run's generator in
    blocks of slots to amortise the per-call cost over R runs.

    Drawing a block of (B, width) values and handing them out slot by slot yields exactly the
    values of B separate draws of ``width``: a run's sequence does not depend on the block size or
    on which runs share the batch. ``restart(mask)`` drops the rest of the masked runs' blocks
    (what a fresh stream would do on an env's reset), so runs may sit at different positions.
    """

    def __init__(self, generators, width: int, block: int = 32):
        self.generators = list(generators)
        if not all(isinstance(g, np.random.Generator) for g in self.generators):
            raise TypeError("generators must be numpy Generators (one per run)")
        self.width = check_int("width", width, 1)
        self.block = check_int("block", block, 1)
        self._buf = np.empty((self.n_runs, self.block, self.width), dtype=np.uint64)
        self._positions = np.full(self.n_runs, self.block, dtype=np.int64)

    @property
    def n_runs(self) -> int:
        return len(self.generators)

    def restart(self, mask: np.ndarray, generators=None) -> None:
        """Start the masked runs on a new block (of new generators, if given)."""
        if generators is not None:
            self.generators = list(generators)
        self._positions[mask] = self.block

    def subset(self, mask: np.ndarray) -> RawStream:
        """A stream over the masked runs only, drawing from this one's buffers: the other runs
        keep their positions (a sub-env that is being reset instead of stepped draws nothing)."""
        return _SubsetStream(self, np.asarray(mask, dtype=bool))

    def next(self) -> np.ndarray:
        """The next slot's draws, shape (R, width), uint64 (valid until the next call)."""
        pos = self._positions
        if self.n_runs == 1:  # one env: plain integers
            p = int(pos[0])
            if p >= self.block:
                self._buf[0] = self.generators[0].bit_generator.random_raw((self.block, self.width))
                p = 0
            pos[0] = p + 1
            return self._buf[:, p]
        for r in np.flatnonzero(pos >= self.block):
            self._buf[r] = self.generators[r].bit_generator.random_raw((self.block, self.width))
            pos[r] = 0
        first = pos[0]
        if np.all(pos == first):
            out = self._buf[:, first]
        else:
            out = self._buf[np.arange(self.n_runs), pos]
        pos += 1
        return out


class _SubsetStream(RawStream):
    """:meth:`RawStream.subset`: the masked runs of a parent stream."""

    def __init__(self, parent: RawStream, mask: np.ndarray):
        self.parent, self.runs = parent, np.flatnonzero(mask)
        self.width = parent.width
        self.generators = [parent.generators[r] for r in self.runs]

    def restart(self, mask: np.ndarray, generators=None) -> None:
        raise TypeError("restart the parent stream, not a subset of it")

    def next(self) -> np.ndarray:
        p = self.parent
        pos = p._positions
        for r in self.runs[pos[self.runs] >= p.block]:
            p._buf[r] = p.generators[r].bit_generator.random_raw((p.block, p.width))
            pos[r] = 0
        out = p._buf[self.runs, pos[self.runs]]
        pos[self.runs] += 1
        return out


def as_raw_stream(rngs, width: int) -> RawStream:
    """A RawStream as given, or an unbuffered one over a sequence of generators."""
    if isinstance(rngs, RawStream):
        if rngs.width != width:
            raise ValueError(f"stream gives {rngs.width} draws per run and slot, {width} needed")
        return rngs
    return RawStream(rngs, width, block=1)
