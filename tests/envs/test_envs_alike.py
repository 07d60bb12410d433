"""The two envs (and the scheduling vector env) behave alike where they mean the same thing:
render without a mode, everything before reset, the info keys and `cost`, the arguments."""

from __future__ import annotations

import inspect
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


COMMON_INFO = {"cost", "slot", "requests", "attempts", "deliveries", "saturated"}


def test_both_envs_give_the_same_info_keys_at_reset_and_at_every_step():
    env = SchedulingEnv(network=NET, horizon=3)
    _, info = env.reset(seed=0)
    assert info == {"cost": 0.0, "slot": 0, "requests": 0, "attempts": 0, "deliveries": 0, "saturated": 0}
    assert set(info) == COMMON_INFO
    for _ in range(3):
        _, reward, _, _, info = env.step(np.linspace(-1, 1, N, dtype=np.float32))
        assert set(info) == COMMON_INFO and info["cost"] == -reward >= 0
    game = consensus_v0.parallel_env(network=NET, horizon=3)
    _, infos = game.reset(seed=0)
    game_keys = COMMON_INFO | {"sent", "delivered", "over_capacity"}
    assert set(infos) == set(game.possible_agents)
    assert all(set(i) == game_keys and i["cost"] == 0.0 and i["slot"] == 0 for i in infos.values())
    rng = np.random.default_rng(0)
    while game.agents:
        actions = {a: rng.normal(size=1).astype(np.float32) for a in game.agents}
        _, rewards, _, _, infos = game.step(actions)
        assert all(set(infos[a]) == game_keys and infos[a]["cost"] == -rewards[a] >= 0 for a in rewards)


@pytest.mark.parametrize("mode", ["NextStep", "SameStep", "Disabled"])
def test_the_vector_env_infos_are_the_single_envs_batched(mode):
    """SyncVectorEnv of single envs batches their infos (reset's included): the native one equals it."""
    k, horizon = 3, 2
    native = SchedulingVectorEnv(num_envs=k, network=NET, horizon=horizon, autoreset_mode=mode)
    sync = gym.vector.SyncVectorEnv(
        [lambda: SchedulingEnv(network=NET, horizon=horizon)] * k, autoreset_mode=gym.vector.AutoresetMode(mode)
    )

    def same(a, b):
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], dict):
                same(a[key], b[key])
            elif a[key].dtype == object:
                assert all(np.array_equal(x, y) for x, y in zip(a[key], b[key]) if x is not None)
            else:
                assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), key

    same(native.reset(seed=4)[1], sync.reset(seed=4)[1])
    assert set(native.reset(seed=4)[1]) == COMMON_INFO | {f"_{key}" for key in COMMON_INFO}
    rng = np.random.default_rng(1)
    for _ in range(2 * horizon + 1 if mode != "Disabled" else horizon):
        a = rng.uniform(-1, 1, (k, N)).astype(np.float32)
        got, want = native.step(a), sync.step(a)
        for x, y in zip(got[:4], want[:4]):
            assert np.array_equal(x, y)
        same(got[4], want[4])


SHARED = ("n_agents", "capacity", "capacity_ratio", "erasure_prob", "agent_types", "preset", "counts", "network")
SHARED += ("horizon", "max_age", "render_mode", "core")
CONSTRUCTORS = {"scheduling": SchedulingEnv, "vector": SchedulingVectorEnv, "consensus": consensus_v0.ConsensusEnv}


@pytest.mark.parametrize("name", CONSTRUCTORS)
def test_the_shared_arguments_come_in_one_order_and_by_keyword_after_the_first(name):
    params = list(inspect.signature(CONSTRUCTORS[name]).parameters.values())
    names = [p.name for p in params]
    assert [n for n in names if n in SHARED] == list(SHARED)
    assert params[0].kind is inspect.Parameter.POSITIONAL_OR_KEYWORD
    assert all(p.kind is inspect.Parameter.KEYWORD_ONLY for p in params[1:])
    # the legacy order names every argument once, the first one first
    legacy = CONSTRUCTORS[name].LEGACY_ORDER
    assert sorted(legacy) == sorted(names) and legacy[0] == names[0]


def test_the_two_envs_share_their_defaults():
    shared = {}
    for name, cls in CONSTRUCTORS.items():
        for p in inspect.signature(cls).parameters.values():
            if p.name in SHARED:
                shared.setdefault(p.name, {})[name] = p.default
    for key, defaults in shared.items():
        if key == "horizon":  # the game's None: horizon or its alias max_cycles, 500 when neither
            assert defaults["consensus"] is None and defaults["scheduling"] == defaults["vector"] == 500
            assert consensus_v0.ConsensusEnv(network=NET).horizon == SchedulingEnv(network=NET).horizon == 500
        else:
            assert len(set(map(repr, defaults.values()))) == 1, (key, defaults)


def _same_env(a, b):
    assert a.network.describe() == b.network.describe() and a.network.capacity == b.network.capacity
    assert a.horizon == b.horizon and a.max_age == b.max_age
    assert a.render_mode == b.render_mode


# old positional calls: (positional arguments, the same call with keywords after the first)
OLD_CALLS = {
    "scheduling": (
        (N, 2, None, 0.3, None, None, None, 7, 40),
        dict(capacity=2, erasure_prob=0.3, horizon=7, max_age=40),
    ),
    "vector": (
        (2, N, 2, None, 0.3, None, None, None, 7, 40),
        dict(n_agents=N, capacity=2, erasure_prob=0.3, horizon=7, max_age=40),
    ),
    "consensus": ((None, None, None, None, None, None, None, NET, 7), dict(network=NET, horizon=7)),
}


@pytest.mark.parametrize("name", CONSTRUCTORS)
def test_old_positional_calls_still_work_with_a_deprecation_warning(name):
    cls, (args, kwargs) = CONSTRUCTORS[name], OLD_CALLS[name]
    with pytest.warns(DeprecationWarning, match="by keyword"):
        old = cls(*args)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the first argument by position is no warning
        new = cls(args[0], **kwargs)
    _same_env(old, new)
    with pytest.raises(TypeError, match="multiple values for argument 'capacity'"):
        cls(*args[:3], capacity=2)
    with pytest.raises(TypeError, match="at most"):
        cls(*range(len(cls.LEGACY_ORDER) + 1))


def test_an_old_positional_call_of_the_scheduling_env_gives_the_same_trajectory():
    with pytest.warns(DeprecationWarning):
        old = SchedulingEnv(N, 2, None, 0.3, None, None, None, 7)
    new = SchedulingEnv(N, capacity=2, erasure_prob=0.3, horizon=7)
    old.reset(seed=3)
    new.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(7):
        a = rng.uniform(-1, 1, N).astype(np.float32)
        got, want = old.step(a), new.step(a)
        assert np.array_equal(got[0], want[0]) and got[1:] == want[1:]
