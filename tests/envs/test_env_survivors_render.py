"""Rendering of the envs through their public constructors: the warning without a render mode
reads as Gymnasium's own envs word it."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import matbp_envs  # noqa: F401  (registers matbp/Scheduling-v0)
from matbp_envs.envs import consensus_v0
from matbp_envs.envs.reset import ResetNeeded
from matbp_envs.envs.scheduling_v0 import SchedulingEnv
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
    'gym.make("matbp/Scheduling-v0", ...': lambda: gym.make("matbp/Scheduling-v0", network=NET, core="numpy"),
    'gym.make_vec("matbp/Scheduling-v0", ..., vectorization_mode="vector_entry_point"': lambda: gym.make_vec(
        "matbp/Scheduling-v0", num_envs=2, vectorization_mode="vector_entry_point", network=NET, core="numpy"
    ),
    "consensus_v0.parallel_env(...": lambda: consensus_v0.parallel_env(network=NET, core="numpy"),
}


@pytest.mark.parametrize("make", MAKERS, ids=["scheduling", "vector", "consensus"])
def test_render_without_a_mode_warns_in_gymnasiums_words(make):
    env = MAKERS[make]()
    env.reset(seed=0)
    assert warning_texts(env.render) == [gymnasium_wording(make)]


def test_scheduling_ansi_reports_the_slot_it_rendered():
    env = gym.make("matbp/Scheduling-v0", network=NET, horizon=5, render_mode="ansi", core="numpy")
    env.reset(seed=1)
    assert env.render() == (
        f"slot 0/5  {NET.describe()}\nAoI mean 0.00 max 0  last slot: cost 0.000, attempts 0, deliveries 0\n"
    )
    seen = np.zeros(3, bool)
    for k in range(1, 6):
        obs, _, _, _, info = env.step(np.linspace(-1, 1, NET.n_agents, dtype=np.float32))
        age = obs[:, 0]  # the raw AoI column
        assert env.render() == (
            f"slot {k}/5  {NET.describe()}\nAoI mean {age.mean():.2f} max {int(age.max())}  last slot: cost "
            f"{info['cost']:.3f}, attempts {info['attempts']}, deliveries {info['deliveries']}\n"
        )
        seen |= [info["cost"] > 0.001, info["attempts"] > 0, info["deliveries"] > 0]
    assert seen.all()  # each number was shown non-zero at least once


def test_scheduling_render_before_reset_says_so():
    env = SchedulingEnv(network=NET, render_mode="rgb_array", core="numpy")
    with pytest.raises(ResetNeeded) as excinfo:
        env.render()
    assert str(excinfo.value) == "call reset() before render()"
