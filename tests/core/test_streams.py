"""Seed streams and the block-drawn raw stream, against plain numpy generators."""

from __future__ import annotations

import re

import numpy as np
import pytest
from gymnasium.utils import seeding

from matbp_envs.core.streams import RawStream, as_raw_stream, channel_rng, noise_rng, run_streams, scheduler_rng


def first_raw(g, k=8):
    return g.bit_generator.random_raw(k)


@pytest.mark.parametrize("seed", [0, 7, 2**70])
def test_streams_are_the_seed_sequences_children(seed):
    # the channel stream is Gymnasium's np_random; scheduler and noise are the seed's spawned
    # children 1 and 2 (numpy's own way to split one seed into independent streams)
    gym_rng, _ = seeding.np_random(seed)
    children = np.random.SeedSequence(seed).spawn(3)
    expected = [gym_rng] + [np.random.Generator(np.random.PCG64(c)) for c in children[1:]]
    singles = (channel_rng(seed), scheduler_rng(seed), noise_rng(seed))
    for got, want in zip(singles, expected):
        assert np.array_equal(first_raw(got), first_raw(want))


def test_run_streams_is_the_three_single_streams_in_order():
    for got, make in zip(run_streams(11), (channel_rng, scheduler_rng, noise_rng)):
        assert np.array_equal(first_raw(got), first_raw(make(11)))


def test_an_unseeded_channel_stream_is_fresh():
    assert not np.array_equal(first_raw(channel_rng(None)), first_raw(channel_rng(None)))


@pytest.mark.parametrize("block", [1, 2, 3, 32])
def test_raw_stream_hands_out_each_runs_draws_slot_by_slot(block):
    seeds, width, slots = (3, 4, 5), 6, 10
    stream = RawStream([channel_rng(s) for s in seeds], width, block=block)
    plain = [channel_rng(s) for s in seeds]
    assert stream.n_runs == 3 and stream.width == width and stream.block == block
    for _ in range(slots):
        got = stream.next().copy()
        assert got.shape == (3, width) and got.dtype == np.uint64
        want = np.stack([g.bit_generator.random_raw(width) for g in plain])
        assert np.array_equal(got, want)


def test_restart_drops_the_rest_of_a_block_and_runs_may_sit_apart():
    width, block = 2, 4
    gens = [channel_rng(1), channel_rng(2)]
    stream = RawStream(gens, width, block=block)
    flat = channel_rng(1).bit_generator.random_raw(40 * width).reshape(-1, width)
    flat2 = channel_rng(2).bit_generator.random_raw(40 * width).reshape(-1, width)
    got0, got1 = [], []
    for k in range(9):
        if k == 2:  # run 0 starts a new block: its slots 2, 3 of the first block are skipped
            stream.restart(np.array([True, False]))
        out = stream.next()
        got0.append(out[0].copy())
        got1.append(out[1].copy())
    # run 0: slots 0, 1 of block one, then blocks two and three from slot 0
    want0 = [flat[0], flat[1]] + [flat[4 + j] for j in range(7)]
    assert np.array_equal(np.stack(got0), np.stack(want0))
    assert np.array_equal(np.stack(got1), flat2[:9])


def test_restart_with_new_generators():
    stream = RawStream([channel_rng(1), channel_rng(2)], 3, block=5)
    stream.next()
    stream.restart(np.array([False, True]), generators=[channel_rng(1), channel_rng(9)])
    out = stream.next()
    assert np.array_equal(out[1], channel_rng(9).bit_generator.random_raw(3))
    assert np.array_equal(out[0], channel_rng(1).bit_generator.random_raw(2 * 3)[3:])
    assert stream.generators[1] is not None and len(stream.generators) == 2


def test_raw_stream_rejects_bad_arguments():
    with pytest.raises(TypeError, match=r"^generators must be numpy Generators \(one per run\)$"):
        RawStream([channel_rng(0), np.random.PCG64(0)], 2)
    with pytest.raises(ValueError, match=r"^width must be >= 1, got 0$"):
        RawStream([channel_rng(0)], 0)
    with pytest.raises(ValueError, match=r"^block must be >= 1, got 0$"):
        RawStream([channel_rng(0)], 1, block=0)
    assert RawStream([channel_rng(0)], 1, block=1).block == 1


def test_as_raw_stream():
    stream = RawStream([channel_rng(0)], 4)
    assert as_raw_stream(stream, 4) is stream
    with pytest.raises(ValueError, match=f"^{re.escape('stream gives 4 draws per run and slot, 5 needed')}$"):
        as_raw_stream(stream, 5)
    plain = as_raw_stream([channel_rng(3), channel_rng(4)], 2)
    assert isinstance(plain, RawStream) and plain.block == 1 and plain.width == 2
    # unbuffered: the generators advance by exactly one slot's draws per call
    gens = [channel_rng(3)]
    s = as_raw_stream(gens, 2)
    s.next()
    assert np.array_equal(gens[0].bit_generator.random_raw(2), channel_rng(3).bit_generator.random_raw(4)[2:])


def test_runs_at_one_position_get_views_of_their_block():
    # runs in step hand out one column of the block per slot, no copy (valid until the next call)
    stream = RawStream([np.random.default_rng(s) for s in (1, 2, 3)], 4, block=5)
    first, second = stream.next(), stream.next()
    assert first.base is not None and first.base is second.base
    expected = [np.random.default_rng(s).bit_generator.random_raw((5, 4))[1] for s in (1, 2, 3)]
    assert np.array_equal(second, expected)
