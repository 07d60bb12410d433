"""Native vector env, normalisation wrappers, SB3 adapter, tiny PPO and the sb3: policy loader."""

from __future__ import annotations

import dataclasses
import pickle
import re
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import scipy.stats
from gymnasium.envs.registration import load_env_creator
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.vector.utils import batch_space
from gymnasium.wrappers import TimeLimit

from matbp_envs import make_network
from matbp_envs.envs.scheduling_v0 import SchedulingEnv
from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
from matbp_envs.envs.scheduling_wrappers import NormalizeScheduling, NormalizeSchedulingVector, SchedulingNormalization
from matbp_envs.theory.relaxed import relaxed_solution

# .ci/run also runs the `envs` tests in the ray[rllib] venv (another gymnasium version).
pytestmark = pytest.mark.envs

ROOT = Path(__file__).resolve().parents[2]
NET = make_network(n_agents=10, capacity_ratio=0.25, erasure_prob=0.2)
VEC_ID = "matbp/Scheduling-v0"

# the reset info of a sub-env: no slot played yet
NOTHING_PLAYED = {"cost": 0.0, "requests": 0, "attempts": 0, "deliveries": 0, "saturated": 0, "slot": 0}


def _actions(rng, k, n):
    """Random scores with many exact ties (and non-requests), to exercise every tie-break path."""
    return rng.choice(np.array([-1.0, -0.3, 0.5, 1.0], dtype=np.float32), size=(k, n))


def _sync(k, horizon, **kw):
    return SyncVectorEnv(
        [lambda: SchedulingEnv(network=NET, horizon=horizon, **kw) for _ in range(k)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )


def _assert_same(a, b, what):
    assert data_equivalence(a, b, exact=True), what


# -- the native vector env -------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [7, [11, 3, 3, 0]])
def test_vector_env_matches_sync_vector_env_bit_for_bit(seed):
    """Obs, rewards, flags and infos (final_obs/final_info included) over 250 steps and 6 autoresets."""
    k, horizon = 4, 37  # 37: autoresets fall mid-way through the core's blocks of draws
    vec, sync = (
        SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=k, network=NET, horizon=horizon),
        _sync(k, horizon),
    )
    _assert_same(vec.reset(seed=seed), sync.reset(seed=seed), "reset")
    rng = np.random.default_rng(0)
    for t in range(250):
        a = _actions(rng, k, NET.n_agents)
        for x, y, name in zip(vec.step(a), sync.step(a), ("obs", "reward", "term", "trunc", "info")):
            _assert_same(x, y, f"{name} differs at step {t}")


def test_vector_env_matches_independent_single_envs():
    """Env j with seed s + j is the single env reset with s + j (no vector machinery on that side)."""
    k, horizon, seed = 3, 1000, 42
    vec = SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=k, network=NET, horizon=horizon)
    singles = [SchedulingEnv(network=NET, horizon=horizon) for _ in range(k)]
    obs, _ = vec.reset(seed=seed)
    for j, env in enumerate(singles):
        o, _ = env.reset(seed=seed + j)
        np.testing.assert_array_equal(obs[j], o)
    rng = np.random.default_rng(1)
    for _ in range(220):
        a = _actions(rng, k, NET.n_agents)
        obs, rew, term, trunc, _ = vec.step(a)
        for j, env in enumerate(singles):
            o, r, te, tr, _ = env.step(a[j])
            np.testing.assert_array_equal(obs[j], o)
            assert rew[j] == r and term[j] == te and trunc[j] == tr


def test_partial_reset_with_mask_matches_sync():
    k = 3
    vec, sync = (
        SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=k, network=NET, horizon=50),
        _sync(k, 50),
    )
    vec.reset(seed=0), sync.reset(seed=0)
    rng = np.random.default_rng(2)
    for t in range(60):
        if t == 20:
            mask = np.array([True, False, True])
            _assert_same(
                vec.reset(seed=[5, None, None], options={"reset_mask": mask}),
                sync.reset(seed=[5, None, None], options={"reset_mask": mask.copy()}),
                "reset",
            )
        a = _actions(rng, k, NET.n_agents)
        _assert_same(vec.step(a), sync.step(a), f"step {t}")


def test_spaces_metadata_and_observations_in_space():
    k = 3
    vec, single = (
        SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=k, network=NET, horizon=30),
        SchedulingEnv(network=NET),
    )
    assert vec.single_observation_space == single.observation_space
    assert vec.single_action_space == single.action_space
    assert vec.observation_space == batch_space(single.observation_space, k)
    assert vec.action_space == batch_space(single.action_space, k)
    assert vec.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    obs, _ = vec.reset(seed=0)
    assert obs.dtype == np.float32 and obs in vec.observation_space
    never = np.full((k, NET.n_agents), -1.0, dtype=np.float32)  # the worst policy: AoI runs to the cap
    for _ in range(1000):
        obs, rew, _, _, info = vec.step(never)
        assert obs in vec.observation_space and np.all(np.isfinite(rew))
        if "final_obs" in info:
            assert all(f in vec.single_observation_space for f in info["final_obs"][info["_final_obs"]])


def test_returned_data_not_reused():
    from gymnasium.utils import env_checker

    check = getattr(env_checker, "check_returned_data_not_reused", None)  # gymnasium >= 1.4
    if check is not None:  # written for single envs; with num_envs = 1 it applies as it is
        check(SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=1, network=NET, horizon=1))
        check(SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=1, network=NET, horizon=10))
    vec = SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=3, network=NET, horizon=2)
    o0, _ = vec.reset(seed=0)
    o1, _, _, _, _ = vec.step(vec.action_space.sample())
    o2, _, _, _, i2 = vec.step(vec.action_space.sample())
    assert not np.shares_memory(o0, o1) and not np.shares_memory(o1, o2)
    assert not any(np.shares_memory(f, o2) for f in i2["final_obs"])


def test_bad_actions_raise_and_leave_state_unchanged():
    vec = SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=2, network=NET, horizon=30)
    with pytest.raises(RuntimeError):
        vec.step(np.zeros((2, NET.n_agents), np.float32))
    vec.reset(seed=3)
    vec.step(np.ones((2, NET.n_agents), np.float32))
    age, state = vec.age, vec.channel_rngs[0].bit_generator.state
    bad = np.ones((2, NET.n_agents), np.float32)
    bad[1, 4] = np.nan
    for action in (np.ones((NET.n_agents,), np.float32), np.ones((3, NET.n_agents)), bad):
        with pytest.raises(ValueError):
            vec.step(action)
    np.testing.assert_array_equal(vec.age, age)
    assert vec.channel_rngs[0].bit_generator.state == state
    with pytest.raises(ValueError):
        vec.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError):
        vec.reset(seed=-1)


def test_pickle_round_trip_continues_identically():
    vec = SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=2, network=NET, horizon=25)
    vec.reset(seed=9)
    rng = np.random.default_rng(0)
    for _ in range(10):
        vec.step(_actions(rng, 2, NET.n_agents))
    clone = pickle.loads(pickle.dumps(vec))
    for t in range(40):
        a = _actions(rng, 2, NET.n_agents)
        _assert_same(vec.step(a), clone.step(a), f"step {t}")


def test_registration_has_the_vector_entry_point():
    spec = gym.spec(VEC_ID)
    assert spec.vector_entry_point is not None, f"{VEC_ID} is registered without a vector_entry_point"
    assert load_env_creator(spec.vector_entry_point) is SchedulingVectorEnv, spec.vector_entry_point
    assert load_env_creator(spec.entry_point) is SchedulingEnv, spec.entry_point


def test_make_vec_through_vector_entry_point():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        envs = gym.make_vec(
            VEC_ID, num_envs=3, vectorization_mode="vector_entry_point", n_agents=10, capacity_ratio=0.25, horizon=20
        )
    assert isinstance(envs.unwrapped, SchedulingVectorEnv) and envs.num_envs == 3
    assert envs.spec.kwargs["n_agents"] == 10
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (3, 10, 4)
    envs.close()
    # with no mode given, make_vec takes the vector entry point when the registration has one
    envs = gym.make_vec(VEC_ID, num_envs=2, n_agents=10, capacity_ratio=0.25)
    assert type(envs) is SchedulingVectorEnv, type(envs)
    envs.close()


def _limited(build, limit, horizon, k=3):
    kw = dict(n_agents=10, capacity_ratio=0.25, erasure_prob=0.2, horizon=horizon)
    if build == "direct":
        return SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=k, max_episode_steps=limit, **kw)
    kw["autoreset_mode"] = AutoresetMode.SAME_STEP
    if build == "make_vec kwarg":
        return gym.make_vec(VEC_ID, num_envs=k, vectorization_mode="vector_entry_point", max_episode_steps=limit, **kw)
    # a registration that sets max_episode_steps (make_vec passes it to the vector entry point)
    spec = dataclasses.replace(gym.spec(VEC_ID), max_episode_steps=limit)
    return gym.make_vec(spec, num_envs=k, vectorization_mode="vector_entry_point", **kw)


@pytest.mark.parametrize("build", ["direct", "make_vec kwarg", "make_vec spec"])
def test_vector_env_truncates_at_max_episode_steps(build):
    limit, horizon, k = 7, 20, 3
    envs = _limited(build, limit, horizon, k)
    assert isinstance(envs.unwrapped, SchedulingVectorEnv)
    envs.reset(seed=4)
    rng = np.random.default_rng(0)
    for t in range(1, 3 * limit + 1):
        _, _, term, trunc, info = envs.step(_actions(rng, k, NET.n_agents))
        assert not term.any()
        assert trunc.tolist() == [t % limit == 0] * k, f"step {t}: truncated {trunc.tolist()}"
        if t % limit == 0:
            assert info["final_info"]["slot"].tolist() == [limit] * k
            assert info["slot"].tolist() == [0] * k  # same-step autoreset
        else:
            assert info["slot"].tolist() == [t % limit] * k
    # below the horizon the limit binds; above it, the horizon does
    envs = _limited(build, 30, 5, k)
    envs.reset(seed=4)
    steps = [t for t in range(1, 11) if envs.step(_actions(rng, k, NET.n_agents))[3].all()]
    assert steps == [5, 10], f"horizon 5, max_episode_steps 30: truncated at steps {steps}"


def test_vector_env_with_max_episode_steps_matches_time_limited_single_envs():
    k, limit = 3, 9
    vec = SchedulingVectorEnv(
        autoreset_mode=AutoresetMode.SAME_STEP, num_envs=k, network=NET, horizon=20, max_episode_steps=limit
    )
    sync = SyncVectorEnv(
        [lambda: TimeLimit(SchedulingEnv(network=NET, horizon=20), limit) for _ in range(k)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )
    _assert_same(vec.reset(seed=2), sync.reset(seed=2), "reset")
    rng = np.random.default_rng(1)
    for t in range(40):
        a = _actions(rng, k, NET.n_agents)
        for x, y, name in zip(vec.step(a), sync.step(a), ("obs", "reward", "term", "trunc", "info")):
            _assert_same(x, y, f"{name} differs at step {t}")


def test_render_ansi():
    vec = SchedulingVectorEnv(
        autoreset_mode=AutoresetMode.SAME_STEP, num_envs=2, network=NET, horizon=5, render_mode="ansi"
    )
    vec.reset(seed=0)
    vec.step(np.ones((2, NET.n_agents), np.float32))
    frames = vec.render()
    assert len(frames) == 2 and all("slot 1/5" in f for f in frames)


def test_render_rgb_array_matches_single_envs():
    """Each sub-env's frame is the single env's, across autoresets (slot 0, no marks) and a masked reset."""
    k, horizon = 3, 7
    vec = SchedulingVectorEnv(
        autoreset_mode=AutoresetMode.SAME_STEP, num_envs=k, network=NET, horizon=horizon, render_mode="rgb_array"
    )
    sync = _sync(k, horizon, render_mode="rgb_array")
    vec.reset(seed=4), sync.reset(seed=4)
    rng = np.random.default_rng(3)
    for t in range(20):
        if t == 10:
            mask = np.array([False, True, False])
            vec.reset(seed=[None, 9, None], options={"reset_mask": mask})
            sync.reset(seed=[None, 9, None], options={"reset_mask": mask.copy()})
        frames, expected = vec.render(), sync.render()
        assert isinstance(frames, tuple) and len(frames) == k
        for j in range(k):
            assert frames[j].dtype == np.uint8 and frames[j].shape == expected[j].shape
            assert np.array_equal(frames[j], expected[j]), f"sub-env {j} at step {t}"
        a = _actions(rng, k, NET.n_agents)
        vec.step(a)
        sync.step(a)


# -- normalisation ---------------------------------------------------------------------------------


def test_normalization_transforms():
    lb = relaxed_solution(NET).lower_bound
    env = SchedulingEnv(network=NET, max_age=790)
    norm = SchedulingNormalization.for_env(env)
    assert norm.cost_scale == pytest.approx(lb) and norm.max_age == 790
    obs = np.zeros((2, NET.n_agents, 4), np.float32)
    obs[..., 0] = np.arange(NET.n_agents) * 80.0
    obs[..., 1] = 1.0
    out = norm.observation(obs)
    np.testing.assert_allclose(out[..., 0], np.log1p(np.minimum(obs[..., 0], 790)) / np.log1p(790), rtol=1e-6)
    np.testing.assert_array_equal(out[..., 1:], obs[..., 1:])
    assert out.dtype == np.float32 and out.min() >= 0 and out.max() <= 1
    # linear below the knee (objective preserved), continuous, increasing and compressed above it
    x = np.array([0.0, 0.5, 1.0, 9.999, 10.0, 10.001, 100.0, 1e6, 1e300]) * lb
    r = norm.reward(-x)
    np.testing.assert_allclose(r[:5], -x[:5] / lb)
    assert np.all(np.diff(r) < 0) and abs(r[5] - r[4]) < 1e-3 and np.all(np.isfinite(r)) and r[-1] > -1e4
    exact = SchedulingNormalization.for_env(env, knee=None)
    assert exact.reward(-3 * lb) == pytest.approx(-3.0)
    log = SchedulingNormalization.for_env(env, reward_mode="log")
    assert log.reward(-lb) == pytest.approx(-np.log(2.0))
    assert SchedulingNormalization.from_dict(norm.as_dict()) == norm
    with pytest.raises(ValueError, match="age_mode"):
        SchedulingNormalization(max_age=10, age_mode="sqrt")


def test_normalize_single_env_check_env_and_worst_policy():
    from gymnasium.utils.env_checker import check_env

    env = NormalizeScheduling(SchedulingEnv(network=NET, horizon=50))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*different from the unwrapped version.*")
        check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs in env.observation_space
    for _ in range(1000):  # never send: every AoI reaches the cap, rewards stay finite
        obs, rew, _, trunc, info = env.step(-np.ones(NET.n_agents, np.float32))
        assert obs in env.observation_space and np.isfinite(rew) and info["cost"] >= 0
        if trunc:
            env.reset()


def test_normalize_vector_matches_normalized_single_envs():
    k, horizon = 3, 17
    vec = NormalizeSchedulingVector(
        SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=k, network=NET, horizon=horizon)
    )
    sync = SyncVectorEnv(
        [lambda: NormalizeScheduling(SchedulingEnv(network=NET, horizon=horizon)) for _ in range(k)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )
    assert vec.single_observation_space == sync.single_observation_space
    _assert_same(vec.reset(seed=1), sync.reset(seed=1), "reset")
    rng = np.random.default_rng(3)
    for t in range(60):
        a = _actions(rng, k, NET.n_agents)
        _assert_same(vec.step(a), sync.step(a), f"step {t}")


# -- Stable-Baselines3 -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sb3():
    return pytest.importorskip("stable_baselines3", reason="stable-baselines3 not installed (train extra)")


def test_sb3_check_env_on_single_env(sb3):
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # SB3 recommends flat observations; its MlpPolicy flattens the (N, 1 + n_types) Box itself
        warnings.filterwarnings("ignore", message=".*unconventional shape.*")
        check_env(SchedulingEnv(network=NET, horizon=30))
        check_env(NormalizeScheduling(SchedulingEnv(network=NET, horizon=30)))


def test_adapter_rgb_array_images_and_tiling(sb3):
    from stable_baselines3.common.vec_env.base_vec_env import tile_images

    from matbp_envs.integrations.sb3 import SB3VecEnvAdapter

    k = 3
    inner = SchedulingVectorEnv(
        autoreset_mode=AutoresetMode.SAME_STEP, num_envs=k, network=NET, horizon=9, render_mode="rgb_array"
    )
    ref = SchedulingVectorEnv(
        autoreset_mode=AutoresetMode.SAME_STEP, num_envs=k, network=NET, horizon=9, render_mode="rgb_array"
    )
    venv = SB3VecEnvAdapter(NormalizeSchedulingVector(inner))
    assert venv.render_mode == "rgb_array"
    venv.seed(5)
    venv.reset()
    ref.reset(seed=5)
    rng = np.random.default_rng(1)
    for _ in range(4):
        a = _actions(rng, k, NET.n_agents)
        venv.step(a)
        ref.step(a)
    expected = ref.render()
    images = venv.get_images()
    assert len(images) == k and all(np.array_equal(x, y) for x, y in zip(images, expected))
    big = venv.render()
    assert isinstance(big, np.ndarray) and np.array_equal(big, tile_images(list(expected)))
    assert big.shape == (2 * 256, 2 * 640, 3)  # 3 frames tiled 2 x 2


def test_adapter_api_and_terminal_observation(sb3):
    from matbp_envs.integrations.sb3 import SB3VecEnvAdapter

    k, horizon = 3, 5
    inner = NormalizeSchedulingVector(
        SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=k, network=NET, horizon=horizon)
    )
    ref = NormalizeSchedulingVector(
        SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=k, network=NET, horizon=horizon)
    )
    venv = SB3VecEnvAdapter(inner)
    assert venv.num_envs == k and venv.observation_space == inner.single_observation_space
    assert venv.seed(21) == [21, 22, 23]
    obs = venv.reset()
    ref_obs, _ = ref.reset(seed=21)
    np.testing.assert_array_equal(obs, ref_obs)
    assert venv.reset_infos == [NOTHING_PLAYED] * k
    rng = np.random.default_rng(0)
    for t in range(2 * horizon):
        a = _actions(rng, k, NET.n_agents)
        out = venv.step(a)
        assert len(out) == 4
        obs, rew, dones, infos = out
        r_obs, r_rew, _, r_trunc, r_info = ref.step(a)
        np.testing.assert_array_equal(obs, r_obs)
        np.testing.assert_allclose(rew, r_rew.astype(np.float32))
        assert rew.dtype == np.float32 and dones.dtype == bool and len(infos) == k
        np.testing.assert_array_equal(dones, r_trunc)
        for j in range(k):
            assert infos[j]["TimeLimit.truncated"] == bool(r_trunc[j])
            assert "cost" in infos[j]
            if dones[j]:
                np.testing.assert_array_equal(infos[j]["terminal_observation"], r_info["final_obs"][j])
                assert infos[j]["slot"] == horizon and venv.reset_infos[j] == NOTHING_PLAYED
                assert not np.array_equal(infos[j]["terminal_observation"], obs[j])
            else:
                assert "terminal_observation" not in infos[j]
        assert dones.all() == ((t + 1) % horizon == 0)
    assert venv.get_attr("horizon") == [horizon] * k and venv.get_attr("max_age", [1]) == [inner.unwrapped.max_age]
    venv.set_attr("tag", "x")
    assert venv.get_attr("tag", 0) == ["x"]
    assert venv.env_method("single_env")[0].horizon == horizon
    assert venv.env_is_wrapped(gym.Wrapper) == [False] * k
    with pytest.raises(ValueError):
        SB3VecEnvAdapter(SyncVectorEnv([lambda: SchedulingEnv(network=NET)]))  # next-step autoreset
    venv.close()


def _ppo(venv, **kw):
    from stable_baselines3 import PPO

    return PPO(
        "MlpPolicy",
        venv,
        n_steps=64,
        batch_size=64,
        n_epochs=2,
        seed=0,
        device="cpu",
        verbose=0,
        policy_kwargs={"net_arch": [32, 32]},
        **kw,
    )


def test_tiny_ppo_and_sb3_scheduler_round_trip(sb3, tmp_path):
    import torch

    from matbp_envs.evaluation.harness import evaluate_scheduling
    from matbp_envs.integrations.artifacts import (
        make_env_from_artifact,
        network_from_dict,
        network_to_dict,
        write_artifact,
    )
    from matbp_envs.integrations.sb3 import make_scheduling_vec_env
    from matbp_envs.integrations.sb3_scheduler import load_sb3_scheduler

    torch.set_num_threads(1)
    venv, norm = make_scheduling_vec_env(num_envs=4, network=NET, horizon=40)
    assert norm is venv.venv.normalization
    model = _ppo(venv)
    model.learn(256)
    assert model.num_timesteps == 256
    path = tmp_path / "policy.zip"
    model.save(path)
    write_artifact(
        path, "scheduling", NET, {"horizon": 40, "max_age": venv.venv.unwrapped.max_age}, norm, training={"steps": 256}
    )

    sched = load_sb3_scheduler(path, NET)
    assert network_to_dict(network_from_dict(network_to_dict(NET))) == network_to_dict(NET)
    age = np.random.default_rng(0).integers(0, 30, size=(5, NET.n_agents))
    scores = sched.scores(age, None)
    env = SchedulingEnv(network=NET)
    obs = np.stack([env.reset(seed=0)[0]] * 5)  # the reset observation: age 0, type one-hot
    obs[:, :, 0] = age
    expected, _ = model.predict(norm.observation(obs), deterministic=True)
    assert scores.dtype == np.float32 and scores.shape == (5, NET.n_agents)
    np.testing.assert_array_equal(scores, np.clip(expected, -1, 1).astype(np.float32))
    o, _ = env.reset(seed=0)
    np.testing.assert_array_equal(sched.act(o), sched.scores(np.zeros((1, NET.n_agents), int))[0])
    _, rows = evaluate_scheduling(NET, [sched, "greedy-age"], [0, 1], 50)
    assert rows[0].policy == f"sb3:{path}" and np.isfinite(rows[0].cost.mean)
    # the training network by default; another one warns; wrong shapes are ValueErrors
    assert load_sb3_scheduler(path).network.describe() == NET.describe()
    with pytest.warns(UserWarning, match="trained on"):
        load_sb3_scheduler(path, make_network(n_agents=10, capacity=4))
    with pytest.raises(ValueError, match="shape mismatch"):
        load_sb3_scheduler(path, make_network(n_agents=12))
    with pytest.raises(ValueError, match="no SB3 model"):
        load_sb3_scheduler(tmp_path / "missing.zip", NET)
    rebuilt = make_env_from_artifact(path)
    assert isinstance(rebuilt, NormalizeScheduling)
    assert rebuilt.observation_space == gym.spaces.Box(0.0, 1.0, env.observation_space.shape, np.float32)
    assert make_env_from_artifact(path, num_envs=2).num_envs == 2

    from matbp_envs import cli

    assert (
        cli.main(
            [
                "evaluate",
                "--n-agents",
                "10",
                "--policies",
                f"sb3:{path},greedy-age",
                "--seeds",
                "2",
                "--horizon",
                "50",
                "--burn-in",
                "0",
                "--json",
            ]
        )
        == 0
    )


def test_make_scheduling_vec_env_takes_a_normalization_its_options_and_a_seed(sb3):
    from matbp_envs.integrations.sb3 import make_scheduling_vec_env

    venv, norm = make_scheduling_vec_env(3, seed=11, normalization={"knee": None}, network=NET, horizon=9)
    assert norm.knee is None and norm.cost_scale == pytest.approx(relaxed_solution(NET).lower_bound)
    ref = NormalizeSchedulingVector(
        SchedulingVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, num_envs=3, network=NET, horizon=9), norm
    )
    np.testing.assert_array_equal(venv.reset(), ref.reset(seed=11)[0])
    again, same = make_scheduling_vec_env(2, normalization=norm, network=NET)
    assert same is norm and again.num_envs == 2
    with pytest.raises(TypeError, match="normalization"):
        make_scheduling_vec_env(2, normalization="log", network=NET)


@pytest.fixture(scope="module")
def tiny_scheduler(sb3, tmp_path_factory):
    """A tiny PPO scheduling policy on NET saved with its artifact: (path, model)."""
    import torch

    from matbp_envs.integrations.artifacts import write_artifact
    from matbp_envs.integrations.sb3 import make_scheduling_vec_env

    torch.set_num_threads(1)
    venv, norm = make_scheduling_vec_env(num_envs=2, seed=3, network=NET, horizon=30)
    model = _ppo(venv)
    model.learn(128)
    path = tmp_path_factory.mktemp("sb3_scheduler") / "tiny.zip"
    model.save(path)
    write_artifact(path, "scheduling", NET, {"horizon": 30, "max_age": venv.venv.unwrapped.max_age}, norm)
    return path, model


def test_make_scheduler_resolves_sb3_names(tiny_scheduler):
    from matbp_envs.integrations.sb3_scheduler import SB3Scheduler, load_sb3_scheduler
    from matbp_envs.policies.controllers import make_controller
    from matbp_envs.policies.schedulers import as_scheduler, make_scheduler

    path, model = tiny_scheduler
    sched = make_scheduler(f"sb3:{path}", NET)
    assert isinstance(sched, SB3Scheduler) and sched.name == f"sb3:{path}"
    assert isinstance(as_scheduler(f"sb3:{path}", NET), SB3Scheduler)
    age = np.random.default_rng(1).integers(0, 40, size=(4, NET.n_agents))
    np.testing.assert_array_equal(sched.scores(age, None), load_sb3_scheduler(path, NET).scores(age, None))
    # the policy itself on the env's observation for these ages, normalised as in training
    obs = np.repeat(SchedulingEnv(network=NET).reset(seed=0)[0][None], 4, axis=0)
    obs[:, :, 0] = age
    expected, _ = model.predict(sched.normalization.observation(obs), deterministic=True)
    np.testing.assert_array_equal(sched.scores(age, None), np.clip(expected, -1, 1).astype(np.float32))
    with pytest.raises(ValueError, match="is a scheduling policy.*--policies sb3:"):
        make_controller(f"sb3:{path}", NET, 10)
    with pytest.raises(ValueError, match="names no model"):
        make_scheduler("sb3:", NET)


def test_sb3_names_in_the_harness_and_the_consensus_env(tiny_scheduler):
    from matbp_envs.envs import consensus_v0
    from matbp_envs.evaluation.harness import evaluate_scheduling
    from matbp_envs.integrations.sb3_scheduler import load_sb3_scheduler

    path, _ = tiny_scheduler
    name = f"sb3:{path}"
    _, by_name = evaluate_scheduling(NET, [name], [0, 1, 2], 40)
    _, by_object = evaluate_scheduling(NET, [load_sb3_scheduler(path, NET)], [0, 1, 2], 40)
    assert by_name[0].policy == name
    np.testing.assert_array_equal(by_name[0].runs.mean_cost, by_object[0].runs.mean_cost)
    # the BS of the consensus game driven by the trained policy, named or passed as an object
    env = consensus_v0.parallel_env(network=NET, scheduler=name, horizon=8)
    ref = consensus_v0.parallel_env(network=NET, scheduler=load_sb3_scheduler(path, NET), horizon=8)
    assert env.scheduler.name == name
    obs, _ = env.reset(seed=2)
    ref_obs, _ = ref.reset(seed=2)
    while env.agents:
        for a in env.agents:
            np.testing.assert_array_equal(obs[a], ref_obs[a])
        actions = {a: np.full(env.m, 0.5, np.float32) for a in env.agents}
        obs, _, _, _, infos = env.step(actions)
        ref_obs, _, _, _, ref_infos = ref.step(actions)
        assert [infos[a]["sent"] for a in env.possible_agents] == [ref_infos[a]["sent"] for a in env.possible_agents]


def test_train_script_end_to_end(sb3, tmp_path, run_script):
    out = tmp_path / "run" / "model"
    proc = run_script(
        "train/scheduling_ppo.py",
        "--policy",
        "mlp",
        "--n-agents",
        "10",
        "--capacity-ratio",
        "0.25",
        "--total-timesteps",
        "256",
        "--num-envs",
        "2",
        "--n-steps",
        "128",
        "--batch-size",
        "64",
        "--n-epochs",
        "1",
        "--horizon",
        "64",
        "--net-arch",
        "16",
        "--eval-seeds",
        "2",
        "--eval-horizon",
        "50",
        "--eval-burn-in",
        "0",
        "--eval-policies",
        "greedy-age,whittle",
        "--no-progress",
        "--checkpoint-dir",
        str(tmp_path / "ckpt"),
        "--checkpoint-freq",
        "128",
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    assert (tmp_path / "run" / "model.zip").is_file() and (tmp_path / "run" / "model.json").is_file()
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == [
        "ppo_scheduling_128_steps.json",
        "ppo_scheduling_128_steps.zip",
        "ppo_scheduling_256_steps.json",
        "ppo_scheduling_256_steps.zip",
    ]
    from matbp_envs.integrations.artifacts import read_artifact
    from matbp_envs.integrations.sb3_scheduler import load_sb3_scheduler

    meta = read_artifact(out, "scheduling")
    assert meta["evaluation"]["results"][0]["policy"] == "ppo" and meta["normalization"]["age_mode"] == "log"
    # the printed evaluation: LB, then per policy the mean over runs, its 95% t half-width and the
    # gap to LB; the greedy-age row is the harness' run of the same seeds (printed to .5g, .4g)
    from matbp_envs.evaluation.harness import simulate_scheduling

    evaluation = meta["evaluation"]
    assert evaluation["seeds"] == [10_000, 10_001]
    lb = float(re.search(r"lower bound LB = (\S+)", text).group(1))
    assert lb == pytest.approx(relaxed_solution(NET).lower_bound, rel=5e-5)
    rows = re.findall(r"^\s*(ppo|greedy-age|whittle)\s+(\S+)\s+(\S+)\s+(\S+)%(?:\s+\(.*\))?\s*$", text, re.M)
    assert [r[0] for r in rows] == ["ppo", "greedy-age", "whittle"]
    greedy = simulate_scheduling(NET, "greedy-age", [10_000, 10_001], 50, 0).mean_cost
    assert float(rows[1][1]) == pytest.approx(greedy.mean(), rel=5e-5)
    assert float(rows[1][2]) == pytest.approx(scipy.stats.t.ppf(0.975, 1) * greedy.std(ddof=1) / np.sqrt(2), rel=5e-4)
    assert evaluation["lower_bound"] == pytest.approx(lb, rel=5e-5)
    for (name, mean, ci, gap), r in zip(rows, evaluation["results"]):
        assert r["policy"] == name and float(mean) == pytest.approx(r["mean_cost"], rel=5e-5)
        expect = 100 * (r["mean_cost"] - evaluation["lower_bound"]) / evaluation["lower_bound"]
        # 2 decimals, or 3 significant digits for gaps beyond 1e6 % (an untrained policy starves)
        assert float(gap) == (
            pytest.approx(expect, abs=5.1e-3) if abs(expect) < 1e6 else pytest.approx(expect, rel=5e-3)
        )
    # the closing line: the policy's gap to LB with its half-width, the references' beside it
    line = re.search(
        r"^gap to LB: ppo (\S+)% \+- (\S+)% \(greedy-age (\S+)%, whittle (\S+)% on the same seeds\)$", text, re.M
    )
    assert line, text
    results = evaluation["results"]
    for printed, value in zip(
        line.groups(),
        (results[0]["gap_to_bound"], results[0]["gap_ci95"], results[1]["gap_to_bound"], results[2]["gap_to_bound"]),
    ):
        assert float(printed) == (
            pytest.approx(value, abs=5.1e-3) if abs(value) < 1e6 else pytest.approx(value, rel=5e-3)
        )
    assert not re.search(r"target|issue|\bmet\b|missed", text)
    load_sb3_scheduler(tmp_path / "ckpt" / "ppo_scheduling_128_steps.zip")


@pytest.mark.parametrize(
    "argv",
    [
        ["--n-agents", "0"],
        ["--capacity", "3", "--capacity-ratio", "0.3"],
        ["--erasure", "1"],
        ["--n-agents", "10", "--capacity", "10"],
        ["--total-timesteps", "x"],
        ["--age-norm", "sqrt"],
        ["--num-envs", "1", "--n-steps", "8", "--batch-size", "64"],
        ["--eval-policies", "greedy-age,nope"],
        ["--policy", "mlp", "--imitate", "whittle"],
        ["--policy", "mlp", "--eval-n-agents", "20"],
    ],
)
def test_train_script_rejects_bad_arguments(sb3, argv, run_script):
    proc = run_script("train/scheduling_ppo.py", *argv)
    assert proc.returncode == 2 and proc.stdout == ""
    err = proc.stderr
    assert err.count("\n") == 1 and "error:" in err, err


def test_agentwise_train_script_reports_its_prior_and_other_sizes(sb3, tmp_path, run_script):
    from matbp_envs import cli
    from matbp_envs.integrations.artifacts import read_artifact

    out = tmp_path / "aw"
    proc = run_script(
        "train/scheduling_ppo.py",
        "--n-agents",
        "10",
        "--total-timesteps",
        "512",
        "--num-envs",
        "2",
        "--n-steps",
        "128",
        "--batch-size",
        "128",
        "--n-epochs",
        "1",
        "--imitate-epochs",
        "50",
        "--critic-warmup",
        "256",
        "--eval-seeds",
        "2",
        "--eval-horizon",
        "40",
        "--eval-burn-in",
        "0",
        "--eval-policies",
        "whittle",
        "--eval-n-agents",
        "20",
        "--no-progress",
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    assert (tmp_path / "aw-prior.zip").is_file() and (tmp_path / "aw-prior.json").is_file()
    meta = read_artifact(out, "scheduling")
    assert meta["training"]["args"]["policy"] == "agentwise" and meta["training"]["num_timesteps"] == 512
    assert (meta["training"]["args"]["credit"], meta["training"]["args"]["imitate"]) == ("agent", "greedy-cost")
    sizes = [meta["evaluation"]["n_agents"]] + [e["n_agents"] for e in meta["evaluation"]["other_sizes"]]
    assert sizes == [10, 20] and meta["evaluation"]["other_sizes"][0]["capacity"] == 5
    for evaluation in [meta["evaluation"], *meta["evaluation"]["other_sizes"]]:
        assert [r["policy"] for r in evaluation["results"]] == ["ppo", "prior", "whittle"]
        assert all(r["saturated"] >= 0 for r in evaluation["results"])
    assert len(re.findall(r"^agent-slots at the AoI cap: ppo \d+, prior \d+, whittle \d+$", text, re.M)) == 2
    assert re.search(r"^gap to LB: ppo \S+% \+- \S+% \(prior \S+%, whittle \S+% on the same seeds\)$", text, re.M)
    assert not re.search(r"target|issue|\bmet\b|missed", text)
    # the same weights at another N through the CLI
    assert (
        cli.main(
            [
                "evaluate",
                "--n-agents",
                "30",
                "--policies",
                f"sb3:{out}.zip,whittle",
                "--seeds",
                "2",
                "--horizon",
                "30",
                "--burn-in",
                "0",
                "--json",
            ]
        )
        == 0
    )


def test_train_script_other_sizes_of_a_types_file_with_an_empty_type(sb3, tmp_path, run_script):
    """A types file's type with count 0: the evaluation at another N splits it by the file's
    counts (10 agents as 6 / 0 / 4 give 12 / 0 / 8 at N = 20), each type on its own link. (SB3's
    one return per slot here; the test above trains with the default per-agent credit.)"""
    from matbp_envs.integrations.artifacts import read_artifact

    types = tmp_path / "types.toml"
    types.write_text(
        '[[types]]\nname = "near"\nA = 0.5\ncount = 6\nerasure_prob = 0.1\n'
        '[[types]]\nname = "mid"\nA = 1.0\ncount = 0\nerasure_prob = 0.3\n'
        '[[types]]\nname = "far"\nA = 1.1\ncount = 4\nerasure_prob = 0.4\n'
    )
    out = tmp_path / "aw"
    proc = run_script(
        "train/scheduling_ppo.py",
        "--types",
        str(types),
        "--capacity-ratio",
        "0.25",
        "--total-timesteps",
        "256",
        "--num-envs",
        "2",
        "--n-steps",
        "128",
        "--batch-size",
        "128",
        "--n-epochs",
        "1",
        "--imitate-epochs",
        "5",
        "--credit",
        "population",
        "--eval-seeds",
        "2",
        "--eval-horizon",
        "30",
        "--eval-burn-in",
        "0",
        "--eval-policies",
        "whittle",
        "--eval-n-agents",
        "20",
        "--no-progress",
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    assert "evaluation at N=20 (12 x near, 0 x mid, 8 x far), C=5, p=(0.1, 0.3, 0.4)" in proc.stdout
    meta = read_artifact(out, "scheduling")
    assert meta["training"]["args"]["credit"] == "population"
    other = meta["evaluation"]["other_sizes"][0]
    assert other["n_agents"] == 20 and other["capacity"] == 5


# -- every autoreset mode, and Gymnasium's vector wrappers ----------------------------------------


@pytest.mark.parametrize("mode", list(AutoresetMode))
def test_each_autoreset_mode_matches_sync_vector_env_bit_for_bit(mode):
    """Across truncations (mid-way through the blocks of draws) and a masked reset that puts the
    sub-envs out of phase, so that some reset while others step."""
    k, horizon = 3, 11
    vec = SchedulingVectorEnv(num_envs=k, network=NET, horizon=horizon, autoreset_mode=mode)
    sync = SyncVectorEnv([lambda: SchedulingEnv(network=NET, horizon=horizon) for _ in range(k)], autoreset_mode=mode)
    assert vec.metadata["autoreset_mode"] is mode is sync.metadata["autoreset_mode"]
    _assert_same(vec.reset(seed=[4, 9, 2]), sync.reset(seed=[4, 9, 2]), "reset")
    rng = np.random.default_rng(3)
    ended = np.zeros(k, dtype=bool)
    for t in range(60):
        if t == 5 or (mode is AutoresetMode.DISABLED and ended.any()):
            mask = ended.copy() if ended.any() else np.array([True, False, False])
            _assert_same(
                vec.reset(options={"reset_mask": mask}),
                sync.reset(options={"reset_mask": mask.copy()}),
                f"masked reset at step {t}",
            )
        a = _actions(rng, k, NET.n_agents)
        out_vec, out_sync = vec.step(a), sync.step(a)
        for x, y, name in zip(out_vec, out_sync, ("obs", "reward", "term", "trunc", "info")):
            _assert_same(x, y, f"{mode}: {name} differs at step {t}")
        ended = out_vec[3].copy()


def test_autoreset_mode_is_refused_by_name_and_accepted_as_its_value():
    assert SchedulingVectorEnv(network=NET, autoreset_mode="SameStep").autoreset_mode is AutoresetMode.SAME_STEP
    assert SchedulingVectorEnv(network=NET).metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    assert SchedulingVectorEnv.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP  # the class is not changed
    with pytest.raises(ValueError, match="autoreset_mode must be one of .*NEXT_STEP.*got 'sometimes'"):
        SchedulingVectorEnv(network=NET, autoreset_mode="sometimes")


def test_disabled_autoreset_refuses_to_step_an_ended_sub_env_and_changes_nothing():
    vec = SchedulingVectorEnv(num_envs=2, network=NET, horizon=2, autoreset_mode=AutoresetMode.DISABLED)
    vec.reset(seed=0)
    a = np.zeros((2, NET.n_agents), dtype=np.float32)
    vec.step(a)
    *_, trunc, _ = vec.step(a)
    assert trunc.all()
    age = vec.age
    with pytest.raises(RuntimeError, match=r"sub-envs \[0, 1\] ended their episodes"):
        vec.step(a)
    assert np.array_equal(vec.age, age)
    vec.reset(options={"reset_mask": np.array([True, True])})
    vec.step(a)


def test_make_vec_takes_the_autoreset_mode():
    envs = gym.make_vec(
        VEC_ID, num_envs=2, vectorization_mode="vector_entry_point", network=NET, autoreset_mode=AutoresetMode.DISABLED
    )
    assert envs.metadata["autoreset_mode"] is AutoresetMode.DISABLED


def _vector_wrappers():
    """Every wrapper of gymnasium.wrappers.vector that applies to a Box observation and action
    (the dict, image and framework wrappers aside), built over the env."""
    import gymnasium.wrappers.vector as wv

    return {
        "FlattenObservation": wv.FlattenObservation,
        "NormalizeObservation": wv.NormalizeObservation,
        "RescaleObservation": lambda e: wv.RescaleObservation(e, np.float32(0.0), np.float32(1.0)),
        "DtypeObservation": lambda e: wv.DtypeObservation(e, np.float64),
        "TransformObservation": lambda e: wv.TransformObservation(e, lambda o: o / 2, e.observation_space),
        "VectorizeTransformObservation": lambda e: wv.VectorizeTransformObservation(
            e, gym.wrappers.TransformObservation, func=lambda o: o * 0.5, observation_space=e.single_observation_space
        ),
        "ClipAction": wv.ClipAction,
        "RescaleAction": lambda e: wv.RescaleAction(e, np.float32(0.0), np.float32(2.0)),
        "TransformAction": lambda e: wv.TransformAction(e, lambda a: a * 0.5, e.action_space),
        "NormalizeReward": wv.NormalizeReward,
        "ClipReward": lambda e: wv.ClipReward(e, -50.0, 0.0),
        "TransformReward": lambda e: wv.TransformReward(e, lambda r: r * 0.1),
        "RecordEpisodeStatistics": wv.RecordEpisodeStatistics,
        "DictInfoToList": wv.DictInfoToList,
    }


@pytest.mark.parametrize("name", sorted(_vector_wrappers()))
def test_every_gymnasium_vector_wrapper_runs_over_the_native_vector_env(name):
    env = _vector_wrappers()[name](
        gym.make_vec(VEC_ID, num_envs=3, vectorization_mode="vector_entry_point", network=NET, horizon=4)
    )
    space = env.observation_space
    if name == "NormalizeObservation" and space == env.env.observation_space:
        # Gymnasium before 1.3 keeps the raw observation's Box over the normalised values (a
        # wrapper's own space, not the env's): check the shape and finiteness only
        space = gym.spaces.Box(-np.inf, np.inf, space.shape, space.dtype)
    obs, _ = env.reset(seed=0)
    assert obs in space
    for _ in range(10):  # two truncations and their next-step resets
        obs, rew, term, trunc, info = env.step(env.action_space.sample())
        assert obs in space and np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
    env.close()


def test_record_episode_statistics_counts_whole_episodes():
    import gymnasium.wrappers.vector as wv

    env = wv.RecordEpisodeStatistics(
        gym.make_vec(VEC_ID, num_envs=2, vectorization_mode="vector_entry_point", network=NET, horizon=5)
    )
    env.reset(seed=1)
    rewards = np.zeros(2)
    for _ in range(5):
        _, rew, _, trunc, info = env.step(np.ones((2, NET.n_agents), np.float32))
        rewards += rew
    assert trunc.all() and info["episode"]["l"].tolist() == [5, 5]
    np.testing.assert_allclose(info["episode"]["r"], rewards, rtol=1e-6)
