"""SchedulingEnv's errors around an episode, word for word."""

from __future__ import annotations

import numpy as np
import pytest

from matbp_envs.envs.reset import ResetNeeded
from matbp_envs.envs.scheduling_v0 import SchedulingEnv
from matbp_envs.model import make_network

pytestmark = pytest.mark.envs

NET = make_network(n_agents=6, capacity=2, erasure_prob=0.3)


def test_step_before_reset_and_after_the_horizon():
    env = SchedulingEnv(network=NET, horizon=2, core="numpy")
    action = np.zeros(6, np.float32)
    with pytest.raises(ResetNeeded) as excinfo:
        env.step(action)
    assert str(excinfo.value) == "call reset() before step()"
    env.reset(seed=0)
    env.step(action)
    env.step(action)
    with pytest.raises(RuntimeError) as excinfo:
        env.step(action)
    assert str(excinfo.value) == (
        "the episode ended: it was truncated at slot 2 (the horizon); call reset() to start a new one"
    )


def test_a_bad_horizon_is_named():
    with pytest.raises(ValueError) as excinfo:
        SchedulingEnv(network=NET, horizon=0, core="numpy")
    assert str(excinfo.value) == "horizon must be >= 1, got 0"
