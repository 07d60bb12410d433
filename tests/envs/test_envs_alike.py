"""The two envs (and the scheduling vector env) behave alike where they mean the same thing:
render without a mode, everything before reset, the info keys and `cost`, the arguments."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import matbp_envs  # noqa: F401  (registers the env)
from matbp_envs.envs import consensus_v0, rendering, scheduling_v0
from matbp_envs.envs.reset import ResetNeeded
from matbp_envs.envs.scheduling_v0 import SchedulingEnv
from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
from matbp_envs.model import make_network

N = 6
NET = make_network(n_agents=N, capacity=2, erasure_prob=0.3)


def zero_actions(env):
    return {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.agents}


def _aec_cycle(aec):
    a = aec.agent_selection
    aec.step(None if aec.terminations[a] or aec.truncations[a] else np.zeros(1))


def test_both_frames_live_in_rendering():
    assert scheduling_v0.SchedulingFrame is rendering.SchedulingFrame
    assert scheduling_v0.render_text is rendering.render_text
    assert {"SchedulingFrame", "ConsensusFrame"} <= set(rendering.__all__)


RENDERABLE = {
    "scheduling": lambda **kw: SchedulingEnv(network=NET, **kw),
    "vector": lambda **kw: SchedulingVectorEnv(num_envs=2, network=NET, **kw),
    "consensus": lambda **kw: consensus_v0.parallel_env(network=NET, **kw),
    "aec": lambda **kw: consensus_v0.raw_env(network=NET, **kw),
    "aec-wrapped": lambda **kw: consensus_v0.env(network=NET, **kw),
}


@pytest.mark.parametrize("name", RENDERABLE)
def test_render_without_a_mode_warns_and_returns_none(name):
    env = RENDERABLE[name]()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="without specifying any render mode"):
        assert env.render() is None


@pytest.mark.parametrize("mode", [None, "ansi", "rgb_array"])
@pytest.mark.parametrize("name", RENDERABLE)
def test_render_before_reset_raises_reset_needed(name, mode):
    env = RENDERABLE[name](render_mode=mode)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # refused, not warned about
        with pytest.raises(gym.error.ResetNeeded, match="call reset"):
            env.render()
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.render()  # then it renders (or warns, without a mode)


def test_state_before_reset_raises_reset_needed():
    for env in (consensus_v0.parallel_env(network=NET), consensus_v0.env(network=NET)):
        with pytest.raises(ResetNeeded, match="call reset"):
            env.state()
        env.reset(seed=0)
        assert env.state().shape == (N * 3,)


def test_the_wrapped_aec_env_refuses_as_pettingzoo_and_as_the_package_do():
    # ResetNeeded, which is also PettingZoo's AssertionError and the package's RuntimeError
    env = consensus_v0.env(network=NET)
    for call in (lambda: env.step(np.zeros(1)), env.render, env.state):
        for error in (ResetNeeded, gym.error.ResetNeeded, AssertionError, RuntimeError):
            with pytest.raises(error):
                call()
    env.reset(seed=0)
    _aec_cycle(env)
