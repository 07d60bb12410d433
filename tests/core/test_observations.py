"""The envs' observations, one env and batched: layout, dtype, clip, built entry by entry."""

from __future__ import annotations

import numpy as np
import pytest

from matbp_envs.core.observations import ConsensusObservation, SchedulingObservation, type_one_hot
from matbp_envs.model import AgentType, Network


@pytest.fixture
def net():
    types = (AgentType(A=0.9, name="a"), AgentType(A=1.1, name="b"), AgentType(A=0.5, name="c"))
    return Network(types=types, counts=(2, 0, 3), capacity=2, erasure_prob=0.1)


def test_type_one_hot_by_hand(net):
    expected = np.zeros((5, 2 + 3), dtype=np.float32)
    for agent, t in enumerate((0, 0, 2, 2, 2)):
        expected[agent, 2 + t] = 1.0
    got = type_one_hot(net, lead=2)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("lead_shape", [(), (3,), (2, 3)])
def test_scheduling_observation_entry_by_entry(net, lead_shape):
    rng = np.random.default_rng(0)
    age = rng.integers(0, 50, size=lead_shape + (5,))
    obs = SchedulingObservation(net)(age)
    assert obs.shape == lead_shape + (5, 4) and obs.dtype == np.float32
    types = (0, 0, 2, 2, 2)
    for idx in np.ndindex(*lead_shape):
        for agent in range(5):
            row = obs[idx + (agent,)]
            assert row[0] == age[idx + (agent,)]
            assert list(row[1:]) == [float(t == types[agent]) for t in range(3)]


@pytest.mark.parametrize("lead_shape", [(), (3,), (2, 3)])
def test_consensus_observation_entry_by_entry(net, lead_shape):
    n, horizon, z_max, k = 2, 40, 3.0, 7
    rng = np.random.default_rng(1)
    z = rng.normal(0.0, 4.0, size=lead_shape + (5, n))  # some beyond +-z_max
    age = rng.integers(0, 50, size=lead_shape + (5,))
    obs = ConsensusObservation(net, n, horizon, z_max)(z, age, k)
    assert obs.shape == lead_shape + (5, n + 2 + 3) and obs.dtype == np.float32
    types = (0, 0, 2, 2, 2)
    for idx in np.ndindex(*lead_shape):
        for agent in range(5):
            row = obs[idx + (agent,)]
            zi = z[idx + (agent,)]
            clipped = [min(max(v, -z_max), z_max) for v in zi]
            np.testing.assert_array_equal(row[:n], np.float32(clipped))
            assert row[n] == age[idx + (agent,)]
            assert row[n + 1] == np.float32(k / horizon)
            assert list(row[n + 2 :]) == [float(t == types[agent]) for t in range(3)]


def test_batched_observations_are_the_single_ones_stacked(net):
    rng = np.random.default_rng(2)
    z = rng.normal(0.0, 4.0, size=(4, 5, 1))
    age = rng.integers(0, 9, size=(4, 5))
    cobs = ConsensusObservation(net, 1, 10, 2.5)
    sobs = SchedulingObservation(net)
    np.testing.assert_array_equal(cobs(z, age, 3), np.stack([cobs(z[r], age[r], 3) for r in range(4)]))
    np.testing.assert_array_equal(sobs(age), np.stack([sobs(age[r]) for r in range(4)]))


def test_observations_do_not_alias_the_template_or_each_other(net):
    obs = SchedulingObservation(net)
    a = obs(np.full((2, 5), 3))
    b = obs(np.full((2, 5), 4))
    assert a[0, 0, 0] == 3 and b[0, 0, 0] == 4
    c = ConsensusObservation(net, 1, 10, 2.5)
    x = c(np.ones((2, 5, 1)), np.zeros((2, 5), dtype=int), 1)
    y = c(-np.ones((2, 5, 1)), np.zeros((2, 5), dtype=int), 1)
    assert x[0, 0, 0] == 1 and y[0, 0, 0] == -1


def test_type_one_hot_default_has_no_lead_columns(net):
    np.testing.assert_array_equal(type_one_hot(net), np.eye(3, dtype=np.float32)[[0, 0, 2, 2, 2]])
