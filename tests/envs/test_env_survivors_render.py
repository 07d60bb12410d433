"""Rendering of the envs through their public constructors: the warning without a render mode
reads as Gymnasium's own envs word it."""

from __future__ import annotations

import warnings

import gymnasium as gym
import pytest

import matbp_envs  # noqa: F401  (registers matbp/Scheduling-v0)
from matbp_envs.envs import consensus_v0
from matbp_envs.model import make_network

pytestmark = pytest.mark.envs

NET = make_network(n_agents=6, capacity=2, erasure_prob=0.3)


def warning_texts(call):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert call() is None
    return [str(w.message) for w in caught]


def gymnasium_wording(make: str) -> str:
    """The warning of Gymnasium's MountainCarContinuous with its make call replaced by ``make``."""
    env = gym.make("MountainCarContinuous-v0").unwrapped
    env.reset(seed=0)
    (text,) = warning_texts(env.render)
    theirs = 'gym.make("MountainCarContinuous-v0"'
    assert text.count(theirs) == 1
    return text.replace(theirs, make)


MAKERS = {
    'gym.make("matbp/Scheduling-v0", ...': lambda: gym.make("matbp/Scheduling-v0", network=NET, backend="numpy"),
    'gym.make_vec("matbp/Scheduling-v0", ..., vectorization_mode="vector_entry_point"': lambda: gym.make_vec(
        "matbp/Scheduling-v0", num_envs=2, vectorization_mode="vector_entry_point", network=NET, backend="numpy"
    ),
    "consensus_v0.parallel_env(...": lambda: consensus_v0.parallel_env(network=NET, backend="numpy"),
}


@pytest.mark.parametrize("make", MAKERS, ids=["scheduling", "vector", "consensus"])
def test_render_without_a_mode_warns_in_gymnasiums_words(make):
    env = MAKERS[make]()
    env.reset(seed=0)
    assert warning_texts(env.render) == [gymnasium_wording(make)]
