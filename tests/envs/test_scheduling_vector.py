"""The native vector env against K single ``SchedulingEnv`` stepped by hand, one autoreset mode at a time.

The expected values come from the single envs and from Gymnasium's documented autoreset rules,
written out here step by step (no ``SyncVectorEnv``): truncation at the horizon (or at
``max_episode_steps``), what each mode returns in the truncating step and the one after,
``info["slot"]`` and its mask, ``final_obs`` / ``final_info``, and each sub-env's frame.
"""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from matbp_envs.envs.reset import ResetNeeded
from matbp_envs.envs.scheduling_v0 import SchedulingEnv
from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
from matbp_envs.model import make_network

pytestmark = pytest.mark.envs

NET = make_network(n_agents=6, capacity=2, erasure_prob=0.3)
KEYS = ("cost", "requests", "attempts", "deliveries", "saturated", "slot")
DTYPES = {"cost": np.float64}


def _actions(rng, k):
    """Scores with exact ties and non-requests."""
    return rng.choice(np.array([-1.0, -0.2, 0.4, 1.0], dtype=np.float32), size=(k, NET.n_agents))


def _vector_info(infos: list[dict | None]) -> dict:
    """Gymnasium's batching of single-env infos: ``key`` (0 where absent) and the mask ``_key``."""
    out = {}
    for key in KEYS:
        present = [info is not None and key in info for info in infos]
        if not any(present):
            continue
        dtype = DTYPES.get(key, np.int64)
        out[key] = np.array([info[key] if p else 0 for info, p in zip(infos, present)], dtype=dtype)
        out[f"_{key}"] = np.array(present)
    return out


def _assert_info(got: dict, expected: dict, what: str) -> None:
    assert set(got) == set(expected), f"{what}: keys {sorted(got)} != {sorted(expected)}"
    for key, value in expected.items():
        if key == "final_info":
            _assert_info(got[key], value, f"{what} final_info")
        elif key == "final_obs":
            assert got[key].dtype == object and got[key].shape == value.shape, what
            for j, v in enumerate(value):
                if v is None:
                    assert got[key][j] is None, f"{what}: final_obs[{j}]"
                else:
                    np.testing.assert_array_equal(got[key][j], v, err_msg=f"{what}: final_obs[{j}]")
        else:
            assert got[key].dtype == value.dtype, f"{what}: {key} dtype {got[key].dtype}"
            np.testing.assert_array_equal(got[key], value, err_msg=f"{what}: {key}")


class HandStepped:
    """K single envs with the vector env's seeds, autoreset by hand as ``mode`` prescribes."""

    def __init__(self, k, horizon, mode, limit=None, render_mode=None):
        self.envs = [SchedulingEnv(network=NET, horizon=horizon, render_mode=render_mode) for _ in range(k)]
        self.mode, self.limit = mode, horizon if limit is None else limit
        self.slot = np.zeros(k, dtype=np.int64)
        self.ended = np.zeros(k, dtype=bool)

    def reset(self, seeds, mask):
        obs, infos = [], []
        for j, env in enumerate(self.envs):
            if mask[j]:
                o, i = env.reset(seed=seeds[j])
                self.slot[j], self.ended[j] = 0, False
            else:
                o, i = None, None
            obs.append(o)
            infos.append(i)
        return obs, _vector_info(infos)

    def step(self, actions):
        k = len(self.envs)
        obs, rew, trunc, infos = [None] * k, np.zeros(k), np.zeros(k, dtype=bool), [None] * k
        final_obs, final_infos = np.full(k, None, dtype=object), [None] * k
        for j, env in enumerate(self.envs):
            if self.ended[j]:
                if self.mode is AutoresetMode.DISABLED:
                    raise AssertionError("the test never steps an ended sub-env in DISABLED")
                # NEXT_STEP: this step resets the sub-env, its action ignored, reward 0
                obs[j], infos[j] = env.reset()
                self.slot[j], self.ended[j] = 0, False
                continue
            o, r, te, tr, i = env.step(actions[j])
            assert te is False
            self.slot[j] += 1
            tr = tr or self.slot[j] >= self.limit
            obs[j], rew[j], trunc[j], infos[j] = o, r, tr, i
            if tr and self.mode is AutoresetMode.SAME_STEP:
                final_obs[j], final_infos[j] = o, i
                obs[j], infos[j] = env.reset()
                self.slot[j] = 0
            elif tr:
                self.ended[j] = True
        info = _vector_info(infos)
        if trunc.any() and self.mode is AutoresetMode.SAME_STEP:
            info["final_obs"], info["_final_obs"] = final_obs, trunc.copy()
            info["final_info"], info["_final_info"] = _vector_info(final_infos), trunc.copy()
        return np.stack(obs), rew, trunc, info


def _check_run(mode, k=3, horizon=4, limit=None, steps=30, masked_reset_at=6, render_mode=None):
    vec = SchedulingVectorEnv(
        num_envs=k, network=NET, horizon=horizon, autoreset_mode=mode, max_episode_steps=limit, render_mode=render_mode
    )
    hand = HandStepped(k, horizon, mode, limit, render_mode)
    seeds = [17, 4, 250]
    obs, info = vec.reset(seed=seeds)
    hand_obs, hand_info = hand.reset(seeds, np.ones(k, dtype=bool))
    np.testing.assert_array_equal(obs, np.stack(hand_obs))
    _assert_info(info, hand_info, "reset")
    rng = np.random.default_rng(5)
    truncations = []
    for t in range(steps):
        if t == masked_reset_at or (mode is AutoresetMode.DISABLED and hand.ended.any()):
            # a masked reset puts the sub-envs out of phase; DISABLED resets the ended ones
            mask = hand.ended.copy() if hand.ended.any() else np.array([False, True, False])
            obs, info = vec.reset(options={"reset_mask": mask})
            hand_obs, hand_info = hand.reset([None] * k, mask)
            for j in np.flatnonzero(mask):
                np.testing.assert_array_equal(obs[j], hand_obs[j], err_msg=f"masked reset, sub-env {j}")
            _assert_info(info, hand_info, f"masked reset at {t}")
        a = _actions(rng, k)
        obs, rew, term, trunc, info = vec.step(a)
        e_obs, e_rew, e_trunc, e_info = hand.step(a)
        what = f"{mode.name} step {t}"
        np.testing.assert_array_equal(obs, e_obs, err_msg=what)
        assert obs.dtype == np.float32 and rew.dtype == np.float64, what
        np.testing.assert_array_equal(rew, e_rew, err_msg=what)
        assert term.dtype == np.bool_ and not term.any(), what
        assert trunc.dtype == np.bool_, what
        np.testing.assert_array_equal(trunc, e_trunc, err_msg=what)
        _assert_info(info, e_info, what)
        # the slot of every sub-env counts its steps since its (auto)reset
        np.testing.assert_array_equal(info["slot"], hand.slot, err_msg=what)
        np.testing.assert_array_equal(vec.age, np.stack([env.age for env in hand.envs]), err_msg=what)
        if render_mode is not None:
            frames = vec.render()
            for j, env in enumerate(hand.envs):
                expected = env.render()
                if render_mode == "ansi":
                    assert frames[j] == expected, f"{what}: frame {j}"
                else:
                    np.testing.assert_array_equal(frames[j], expected, err_msg=f"{what}: frame {j}")
        truncations.append(np.flatnonzero(trunc).tolist())
    return truncations


@pytest.mark.parametrize("mode", list(AutoresetMode))
def test_each_autoreset_mode_equals_single_envs_stepped_by_hand(mode):
    truncations = _check_run(mode)
    assert truncations[3] == [0, 1, 2], truncations  # horizon 4: the fourth step
    # after the masked reset some sub-envs truncate while others go on
    assert any(0 < len(t) < 3 for t in truncations), truncations
    assert all(sum(j in t for t in truncations) >= 3 for j in range(3)), truncations


@pytest.mark.parametrize("mode", list(AutoresetMode))
def test_max_episode_steps_truncates_below_the_horizon(mode):
    truncations = _check_run(mode, horizon=50, limit=3, steps=14)
    assert truncations[2] == [0, 1, 2], truncations


@pytest.mark.parametrize("render_mode", ["ansi", "rgb_array"])
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_each_sub_envs_frame_is_the_single_envs_across_autoresets(mode, render_mode):
    _check_run(mode, steps=12, render_mode=render_mode)


def test_next_step_reset_step_of_every_sub_env_at_once():
    """All sub-envs truncate together; the next step is a reset step for all, with no step info."""
    vec = SchedulingVectorEnv(num_envs=2, network=NET, horizon=2)
    vec.reset(seed=0)
    never = -np.ones((2, NET.n_agents), np.float32)
    vec.step(never)
    _, rew, _, trunc, info = vec.step(never)
    assert trunc.tolist() == [True, True] and info["slot"].tolist() == [2, 2] and np.all(rew < 0)
    obs, rew, term, trunc, info = vec.step(never)
    assert rew.tolist() == [0.0, 0.0] and not trunc.any() and not term.any()
    assert np.all(obs[..., 0] == 0) and np.all(vec.age == 0)
    # a reset step: every sub-env's info is its reset info (the step's keys, at their start values)
    reset_info = {"cost": 0.0, "requests": 0, "attempts": 0, "deliveries": 0, "saturated": 0, "slot": 0}
    assert set(info) == set(reset_info) | {"_" + k for k in reset_info}
    assert all(info[k].tolist() == [v, v] and info["_" + k].all() for k, v in reset_info.items())
    assert info["slot"].tolist() == [0, 0] and info["_slot"].tolist() == [True, True]
    # a masked reset right after it, and the episode runs normally: ages 1 after one step
    obs, info = vec.reset(options={"reset_mask": np.array([False, True])})
    assert info["_slot"].tolist() == [False, True] and np.all(obs[..., 0] == 0)
    obs, _, _, trunc, info = vec.step(never)
    assert not trunc.any() and info["slot"].tolist() == [1, 1] and np.all(obs[..., 0] == 1)


def test_same_step_truncation_of_every_sub_env_at_once():
    vec = SchedulingVectorEnv(num_envs=2, network=NET, horizon=2, autoreset_mode="SameStep")
    singles = [SchedulingEnv(network=NET, horizon=2) for _ in range(2)]
    vec.reset(seed=3)
    for j, env in enumerate(singles):
        env.reset(seed=3 + j)
    ones = np.ones((2, NET.n_agents), np.float32)
    vec.step(ones)
    [env.step(ones[j]) for j, env in enumerate(singles)]
    obs, _, _, trunc, info = vec.step(ones)
    last = [env.step(ones[j]) for j, env in enumerate(singles)]
    assert trunc.all() and np.all(obs[..., 0] == 0)
    assert info["slot"].tolist() == [0, 0] and info["_slot"].tolist() == [True, True]
    # every sub-env restarted: its info is its reset info, not the old episode's last slot
    assert info["cost"].tolist() == [0.0, 0.0] and info["attempts"].tolist() == [0, 0]
    for j in range(2):
        np.testing.assert_array_equal(info["final_obs"][j], last[j][0])
        assert info["final_info"]["cost"][j] == last[j][4]["cost"]
        assert info["final_info"]["slot"][j] == 2
    assert info["_final_obs"].tolist() == [True, True] == info["_final_info"].tolist()


def test_disabled_mode_raises_only_while_some_sub_env_has_ended():
    vec = SchedulingVectorEnv(num_envs=3, network=NET, horizon=2, autoreset_mode=AutoresetMode.DISABLED)
    vec.reset(seed=1)
    zeros = np.zeros((3, NET.n_agents), np.float32)
    vec.step(zeros)
    vec.reset(options={"reset_mask": np.array([False, True, False])})
    _, _, _, trunc, _ = vec.step(zeros)
    assert trunc.tolist() == [True, False, True]
    age = vec.age
    with pytest.raises(
        RuntimeError,
        match=r"^sub-envs \[0, 2\] ended their episodes at the horizon; reset them "
        r"\(reset\(options=\{'reset_mask': mask\}\)\) before stepping$",
    ):
        vec.step(zeros)
    np.testing.assert_array_equal(vec.age, age)
    vec.reset(options={"reset_mask": np.array([True, False, True])})
    _, _, _, trunc, info = vec.step(zeros)
    assert trunc.tolist() == [False, True, False] and info["slot"].tolist() == [1, 2, 1]


def test_seeds_of_a_reset():
    vec = SchedulingVectorEnv(num_envs=3, network=NET, horizon=5)
    vec.reset(seed=10)
    assert vec.np_random_seeds == (10, 11, 12)
    vec.reset(seed=[None, 5, None], options={"reset_mask": np.array([True, True, False])})
    assert vec.np_random_seeds == (10, 5, 12)
    vec.reset(seed=np.array([1, 2, 3]))
    assert vec.np_random_seeds == (1, 2, 3)
    with pytest.raises(ValueError, match="1-D"):
        vec.reset(seed=np.array([[1, 2, 3]]))
    with pytest.raises(ValueError, match="num_envs = 3 entries, got 2"):
        vec.reset(seed=[1, 2])
    with pytest.raises(ValueError, match="^seed must be None or a non-negative integer, got -1$"):
        vec.reset(seed=-1)
    fresh = SchedulingVectorEnv(num_envs=2, network=NET, horizon=5)
    fresh.reset()
    assert fresh.np_random_seeds == (None, None) and all(r is not None for r in fresh.channel_rngs)


@pytest.mark.parametrize(
    "mask, message",
    [
        (np.array([1, 0, 1]), "bool numpy array of shape"),
        ([True, False, True], "bool numpy array of shape"),
        (np.array([True, False]), "bool numpy array of shape"),
        (np.zeros(3, dtype=bool), "^options\\['reset_mask'\\] must select at least one sub-env$"),
    ],
)
def test_reset_mask_is_checked(mask, message):
    vec = SchedulingVectorEnv(num_envs=3, network=NET, horizon=5)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        vec.reset(options={"reset_mask": mask})


def test_the_first_reset_resets_every_sub_env():
    vec = SchedulingVectorEnv(num_envs=2, network=NET, horizon=5)
    with pytest.raises(ResetNeeded, match=r"^call reset\(\) before step\(\)$"):
        vec.step(np.zeros((2, NET.n_agents), np.float32))
    with pytest.raises(ValueError, match="^the first reset must reset every sub-env$"):
        vec.reset(options={"reset_mask": np.array([True, False])})
    obs, info = vec.reset(options={"reset_mask": np.array([True, True])})
    assert info["_slot"].tolist() == [True, True]


def test_single_env_and_repr():
    vec = SchedulingVectorEnv(num_envs=2, network=NET, horizon=7, max_age=50, render_mode="ansi")
    single = vec.single_env()
    assert single.network is NET and single.horizon == 7 and single.max_age == 50 and single.render_mode == "ansi"
    assert vec.single_env(horizon=3).horizon == 3
    assert repr(vec) == f"SchedulingVectorEnv(num_envs=2, {NET.describe()})"


def test_constructor_defaults_and_checks():
    vec = SchedulingVectorEnv(network=NET)
    assert vec.num_envs == 1 and vec.horizon == 500  # the game's and the paper's T
    with pytest.raises(ValueError, match="^num_envs must be >= 1, got 0$"):
        SchedulingVectorEnv(num_envs=0, network=NET)
    with pytest.raises(ValueError, match="^max_episode_steps must be >= 1, got 0$"):
        SchedulingVectorEnv(network=NET, max_episode_steps=0)
    with pytest.raises(ValueError, match="core must be one of"):
        SchedulingVectorEnv(network=NET, core="fortran")
    with pytest.raises(
        ValueError,
        match=r"^autoreset_mode must be one of AutoresetMode.NEXT_STEP \('NextStep'\), "
        r"AutoresetMode.SAME_STEP \('SameStep'\), AutoresetMode.DISABLED \('Disabled'\), got 'x'$",
    ):
        SchedulingVectorEnv(network=NET, autoreset_mode="x")
    one = SchedulingVectorEnv(num_envs=2, network=NET, max_episode_steps=1)
    one.reset(seed=0)
    assert one.step(np.zeros((2, NET.n_agents), np.float32))[3].all()


def test_an_int_seed_seeds_the_vector_envs_own_generator():
    a, b = (SchedulingVectorEnv(num_envs=2, network=NET) for _ in range(2))
    a.reset(seed=8)
    b.reset(seed=8)
    assert a.np_random.integers(2**62) == b.np_random.integers(2**62)
