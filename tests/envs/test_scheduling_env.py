"""``matbp/Scheduling-v0``: API conformance, dynamics, determinism, robustness."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

import matbp_envs  # noqa: F401  (registers the env)
from matbp_envs.core.scheduling import SchedulingModel
from matbp_envs.core.streams import channel_rng
from matbp_envs.envs.rendering import INK, draw_text, text_width, type_colours
from matbp_envs.envs.scheduling_v0 import SchedulingEnv, SchedulingFrame
from matbp_envs.envs.scheduling_wrappers import MultiBinaryRequests
from matbp_envs.model import AgentType, make_network

# .ci/run also runs the `envs` tests in the ray[rllib] venv (another gymnasium version).
pytestmark = pytest.mark.envs

ENV_ID = "matbp/Scheduling-v0"


def make(**kw):
    kw.setdefault("n_agents", 20)
    kw.setdefault("capacity", 5)
    return gym.make(ENV_ID, **kw)


def direct_cost(t, tau):
    """c(tau) = tau w(tau), w from its defining sum (scalar or matrix)."""
    w, P = 0.0, np.eye(t.A.shape[0])
    for _ in range(int(tau)):
        w += np.trace(P.T @ P @ t.C_W)
        P = t.A @ P
    return tau * w


def action_stream(seed, n, kind="uniform"):
    rng = np.random.default_rng(seed)
    while True:
        if kind == "uniform":
            yield rng.uniform(-1, 1, n).astype(np.float32)
        elif kind == "sparse":
            yield np.where(rng.random(n) < 0.15, 1.0, -1.0).astype(np.float32)
        elif kind == "ties":
            yield rng.choice(np.array([-1.0, 0.0, 0.5, 1.0], np.float32), n)
        elif kind == "all":
            yield np.ones(n, np.float32)
        else:
            yield -np.ones(n, np.float32)


def rollout(env, seed, steps, action_seed=0, kind="uniform"):
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, False, False, info)]
    acts = action_stream(action_seed, env.action_space.shape[0], kind)
    for _ in range(steps):
        out.append(env.step(next(acts)))
    return out


def assert_same(tr1, tr2):
    assert len(tr1) == len(tr2)
    for a, b in zip(tr1, tr2):
        assert np.array_equal(a[0], b[0])
        assert a[1:4] == b[1:4]
        assert a[4] == b[4]


# --------------------------------------------------------------------------- API


MATRIX_TYPE = AgentType(
    A=[[1.0, 0.3], [0.0, 0.8]],
    B=[[0.1], [0.2]],
    C_W=[[1.0, 0.2], [0.2, 1.0]],
    Q=np.eye(2),
    x0_cov=np.eye(2),
    share=0.5,
    name="2x2",
)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(),
        dict(n_agents=7, capacity=2, erasure_prob=0.0),
        dict(n_agents=9, capacity=4, agent_types=[MATRIX_TYPE, AgentType(A=1.15, share=0.5)]),
    ],
    ids=["paper", "small p=0", "matrix"],
)
def test_check_env_warnings_as_errors(kwargs):
    env = make(horizon=30, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=True)
    ansi = make(horizon=30, render_mode="ansi", **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(ansi.unwrapped)
    ansi.reset(seed=0)
    ansi.step(ansi.action_space.sample())
    text = ansi.render()
    assert isinstance(text, str) and "slot 1/30" in text
    rgb = make(horizon=30, render_mode="rgb_array", **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(rgb.unwrapped)  # renders after reset and checks the frame's type, dtype and shape


def test_registration_and_kwargs():
    assert ENV_ID in gym.registry
    env = gym.make(ENV_ID, n_agents=40, capacity=7, erasure_prob=0.3, preset="paper", horizon=11)
    u = env.unwrapped
    assert isinstance(u, SchedulingEnv)
    assert u.network.n_agents == 40 and u.network.capacity == 7
    assert u.network.erasure_prob == 0.3 and u.horizon == 11
    assert [t.A[0, 0] for t in u.network.types] == [0.5, 1.0, 1.15]
    assert u.action_space == spaces.Box(-1, 1, (40,), np.float32)
    assert u.observation_space.shape == (40, 4) and u.observation_space.dtype == np.float32
    env = gym.make(ENV_ID, n_agents=40, capacity_ratio=0.45)
    assert env.unwrapped.network.capacity == 18
    types = [AgentType(A=0.9, share=0.25), AgentType(A=1.1, share=0.75)]
    env = gym.make(ENV_ID, n_agents=8, capacity=3, agent_types=types)
    assert env.unwrapped.network.counts == (2, 6)
    assert env.unwrapped.observation_space.shape == (8, 3)
    net = make_network(12, capacity=4)
    assert gym.make(ENV_ID, network=net).unwrapped.network is net
    with pytest.raises(ValueError):
        gym.make(ENV_ID, n_agents=10, capacity=10)
    with pytest.raises(ValueError):
        gym.make(ENV_ID, n_agents=10, capacity=2, horizon=0)
    with pytest.raises(TypeError):
        gym.make(ENV_ID, n_agents=10, capacity=2, horizon=2.5)
    with warnings.catch_warnings(), pytest.raises(ValueError, match="render_mode"):
        warnings.simplefilter("ignore")  # gym.make warns before the env refuses
        gym.make(ENV_ID, n_agents=10, capacity=2, render_mode="depth_array")
    with pytest.raises(ValueError, match="render_mode"):
        SchedulingEnv(n_agents=10, capacity=2, render_mode="human")
    # "human" through gym.make: Gymnasium shows the rgb_array frames in a window
    with pytest.warns(UserWarning, match="HumanRendering"):
        human = gym.make(ENV_ID, n_agents=10, capacity=2, render_mode="human")
    assert human.render_mode == "human" and human.unwrapped.render_mode == "rgb_array"
    assert any(isinstance(w, gym.wrappers.HumanRendering) for w in _wrapper_chain(human))


def _wrapper_chain(env):
    while isinstance(env, gym.Wrapper):
        yield env
        env = env.env


def test_registration_on_import_in_fresh_process():
    import subprocess
    import sys

    code = (
        "import gymnasium as gym; assert 'matbp/Scheduling-v0' not in gym.registry; "
        "import matbp_envs; e = gym.make('matbp/Scheduling-v0', n_agents=5, capacity=2); "
        "print(e.unwrapped.network.n_agents); "
        "v = gym.make_vec('matbp/Scheduling-v0', num_envs=2, vectorization_mode='vector_entry_point', "
        "n_agents=5, capacity=2); print(type(v).__name__, v.num_envs)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["5", "SchedulingVectorEnv 2"], out.stdout


def test_reset_and_observation_layout():
    env = make(n_agents=9, capacity=3)
    obs, info = env.reset(seed=3)
    u = env.unwrapped
    assert info["slot"] == 0
    assert np.all(obs[:, 0] == 0) and np.all(u.age == 0)
    onehot = obs[:, 1:]
    assert np.array_equal(onehot.argmax(1), u.network.type_index)
    assert np.all(onehot.sum(1) == 1)
    assert np.all(u.observation_space.high[:, 0] == u.max_age)
    assert np.all(u.observation_space.high[:, 1:] == 1) and np.all(u.observation_space.low == 0)
    for _ in range(5):
        obs, *_ = env.step(env.action_space.sample())
        assert np.array_equal(obs[:, 0], u.age) and np.array_equal(obs[:, 1:], onehot)


def test_reward_and_info_are_the_slot_cost():
    env = make(n_agents=12, capacity=3)
    u = env.unwrapped
    env.reset(seed=1)
    acts = action_stream(4, 12, "sparse")
    tables = {}
    for _ in range(60):
        before = u.age
        a = next(acts)
        obs, r, term, trunc, info = env.step(a)
        c = [
            tables.setdefault((i, tau), direct_cost(u.network.types[i], tau))
            for i, tau in zip(u.network.type_index, before)
        ]
        assert info["cost"] == pytest.approx(np.mean(c), rel=1e-12, abs=1e-12)
        assert r == -info["cost"]
        assert info["requests"] == int(np.sum(a > 0))
        assert info["attempts"] == min(info["requests"], 3)
        assert 0 <= info["deliveries"] <= info["attempts"]
        assert info["saturated"] == int(np.sum(u.age == u.max_age))
        assert not term


# --------------------------------------------------------------------------- determinism


def test_multistep_determinism():
    for kind in ("uniform", "ties", "all"):
        a = rollout(make(n_agents=30, capacity=7), seed=123, steps=250, action_seed=9, kind=kind)
        b = rollout(make(n_agents=30, capacity=7), seed=123, steps=250, action_seed=9, kind=kind)
        assert_same(a, b)
    # a different seed gives a different trajectory
    c = rollout(make(n_agents=30, capacity=7), seed=124, steps=250, action_seed=9)
    a = rollout(make(n_agents=30, capacity=7), seed=123, steps=250, action_seed=9)
    assert any(not np.array_equal(x[0], y[0]) for x, y in zip(a, c))
    # reset(seed) on a used env restarts the same trajectory
    env = make(n_agents=30, capacity=7)
    rollout(env, seed=5, steps=40)
    assert_same(rollout(env, seed=123, steps=250, action_seed=9), a)


def test_pickle_mid_episode_continues_identically():
    for wrapped in (False, True):
        env = make(n_agents=25, capacity=6, horizon=500)
        target = env if wrapped else env.unwrapped
        target.reset(seed=77)
        acts = action_stream(3, 25, "ties")
        for _ in range(60):
            target.step(next(acts))
        clone = pickle.loads(pickle.dumps(target))
        assert np.array_equal(clone.unwrapped.age, target.unwrapped.age)
        for _ in range(150):
            a = next(acts)
            x, y = target.step(a), clone.step(a)
            assert np.array_equal(x[0], y[0]) and x[1:] == y[1:]


def test_same_seed_channel_stream():
    """The env's RNG after reset(seed) is channel_rng(seed), and the env is the batched core."""
    seed = 2025
    env = make(n_agents=30, capacity=6)
    env.reset(seed=seed)
    u = env.unwrapped
    assert u.np_random.bit_generator.state == channel_rng(seed).bit_generator.state
    model = SchedulingModel(u.network)
    rng = channel_rng(seed)
    age = model.initial_age()
    acts = action_stream(8, 30, "ties")
    for _ in range(200):
        a = next(acts)
        _, _, _, _, info = env.step(a)
        age, out = model.step(age, a[None], [rng])
        assert np.array_equal(age[0], u.age)
        assert info["deliveries"] == int(out.deliveries[0])


# --------------------------------------------------------------------------- properties


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    action_seed=st.integers(0, 2**31 - 1),
    kind=st.sampled_from(["uniform", "sparse", "ties", "all", "never"]),
    n=st.integers(2, 40),
    data=st.data(),
)
def test_observation_in_space_and_capacity(seed, action_seed, kind, n, data):
    c = data.draw(st.integers(1, n - 1))
    p = data.draw(st.sampled_from([0.0, 0.2, 0.7]))
    env = make(n_agents=n, capacity=c, erasure_prob=p, max_age=data.draw(st.sampled_from([None, 15])))
    u = env.unwrapped
    obs, _ = env.reset(seed=seed)
    assert u.observation_space.contains(obs)
    acts = action_stream(action_seed, n, kind)
    for _ in range(80):
        a = next(acts)
        obs, r, term, trunc, info = env.step(a)
        assert u.observation_space.contains(obs)
        assert np.isfinite(r)
        assert info["attempts"] <= c
        assert info["attempts"] == min(info["requests"], c)
        assert info["deliveries"] <= info["attempts"]
        if p == 0.0:
            assert info["deliveries"] == info["attempts"]


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    action_seed=st.integers(0, 2**31 - 1),
    kind=st.sampled_from(["uniform", "sparse", "ties", "all"]),
    max_age=st.sampled_from([None, 3, 20]),
)
def test_aoi_resets_only_on_delivery(seed, action_seed, kind, max_age):
    env = make(n_agents=15, capacity=4, erasure_prob=0.3, max_age=max_age)
    u = env.unwrapped
    env.reset(seed=seed)
    acts = action_stream(action_seed, 15, kind)
    for _ in range(120):
        before = u.age
        a = next(acts)
        _, _, _, _, info = env.step(a)
        after = u.age
        zero = after == 0
        assert zero.sum() == info["deliveries"]  # zero AoI <=> delivered this slot
        assert np.all(a[zero] > 0)  # only requesters can be delivered
        assert np.array_equal(after[~zero], np.minimum(before[~zero] + 1, u.max_age))


def test_erasure_rate_statistics():
    p, T = 0.3, 3000
    env = make(n_agents=20, capacity=5, erasure_prob=p, horizon=T)
    env.reset(seed=0)
    att = dl = 0
    for _ in range(T):
        _, _, _, _, info = env.step(np.ones(20, np.float32))
        att += info["attempts"]
        dl += info["deliveries"]
    assert att == 5 * T
    se = np.sqrt(p * (1 - p) / att)
    assert abs(dl / att - (1 - p)) <= 4 * se


def test_requesters_below_capacity_are_all_sent():
    env = make(n_agents=20, capacity=5, erasure_prob=0.0)
    env.reset(seed=0)
    for _ in range(5):  # age everybody a bit
        env.step(-np.ones(20, np.float32))
    a = -np.ones(20, np.float32)
    a[[1, 4, 9]] = 0.3
    _, _, _, _, info = env.step(a)
    assert info["attempts"] == 3 and set(np.flatnonzero(env.unwrapped.age == 0)) == {1, 4, 9}


def test_highest_scores_win_then_largest_age():
    env = make(n_agents=10, capacity=3, erasure_prob=0.0)
    u = env.unwrapped
    env.reset(seed=0)
    a = -np.ones(10, np.float32)
    a[[0, 1]] = 1.0
    env.step(a)  # agents 0, 1 at age 0, the rest at 1
    env.step(a)  # again: 0, 1 at 0; others at 2
    a = np.full(10, 0.5, np.float32)
    a[7] = 0.9
    env.step(a)  # 7 has the top score; then two of the age-2 agents (0 and 1 are at age 0)
    sent = np.flatnonzero(u.age == 0)
    assert 7 in sent and len(sent) == 3 and not {0, 1} & set(sent)


# --------------------------------------------------------------------------- bad actions


def _state(u):
    return u.age.copy(), u._slot, u.np_random.bit_generator.state


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros(19, np.float32),
        np.zeros(21, np.float32),
        np.zeros((20, 1), np.float32),
        np.zeros((), np.float32),
        "nan",
        "inf",
        "-inf",
        "text",
    ],
    ids=["short", "long", "column", "scalar", "nan", "inf", "-inf", "text"],
)
@pytest.mark.parametrize("wrapped", [False, True])
def test_bad_action_raises_and_leaves_state(bad, wrapped):
    n = 20
    env, ref = make(n_agents=n), make(n_agents=n)
    target, ref_target = (env, ref) if wrapped else (env.unwrapped, ref.unwrapped)
    target.reset(seed=11)
    ref_target.reset(seed=11)
    acts = action_stream(1, n, "ties")
    for _ in range(30):
        a = next(acts)
        target.step(a)
        ref_target.step(a)
    error = TypeError if isinstance(bad, str) and bad == "text" else ValueError
    if isinstance(bad, str) and bad != "text":
        value = float(bad)
        bad = next(action_stream(2, n)).copy()
        bad[3] = value
    before = _state(env.unwrapped)
    with pytest.raises(error):
        target.step(bad)
    after = _state(env.unwrapped)
    assert np.array_equal(before[0], after[0]) and before[1] == after[1] and before[2] == after[2]
    for _ in range(100):
        a = next(acts)
        x, y = target.step(a), ref_target.step(a)
        assert np.array_equal(x[0], y[0]) and x[1:] == y[1:]


def test_out_of_range_finite_scores_are_clipped():
    a_env, b_env = make(), make()
    a_env.reset(seed=4)
    b_env.reset(seed=4)
    acts = action_stream(5, 20, "uniform")
    for _ in range(50):
        a = next(acts)
        big = a * 7.0  # finite scores beyond +-1 act as their clipped values
        x = a_env.step(np.clip(big, -1, 1))
        y = b_env.step(big)
        assert np.array_equal(x[0], y[0]) and x[1:] == y[1:]


# --------------------------------------------------------------------------- worst policy


def test_never_send_saturates_without_overflow():
    n, steps = 30, 3000
    env = make(n_agents=n, capacity=5, horizon=10**6)
    u = env.unwrapped
    env.reset(seed=0)
    never = -np.ones(n, np.float32)
    worst_cost = np.mean([direct_cost(u.network.types[i], u.max_age) for i in u.network.type_index])
    assert u.max_age < steps
    for k in range(1, steps + 1):
        obs, r, term, trunc, info = env.step(never)
        assert np.all(np.isfinite(obs)) and np.isfinite(r)
        assert u.observation_space.contains(obs)
        assert info["attempts"] == 0 and info["deliveries"] == 0
        assert np.all(u.age == min(k, u.max_age))
        assert info["saturated"] == (n if k >= u.max_age else 0)
    assert obs[:, 0].max() == u.max_age
    assert r == pytest.approx(-worst_cost, rel=1e-9)


def test_never_send_unstable_type_is_finite():
    # p rho^2 >= 1: the relaxed cost is infinite, but the env still runs and stays finite.
    t = AgentType(A=3.0, C_W=1.0, name="unstable")
    env = make(n_agents=6, capacity=2, erasure_prob=0.5, agent_types=[t], horizon=10**6)
    u = env.unwrapped
    env.reset(seed=0)
    assert direct_cost(t, u.max_age) <= 1e100 < direct_cost(t, u.max_age + 1)
    for _ in range(u.max_age + 50):
        obs, r, *_, info = env.step(-np.ones(6, np.float32))
        assert np.all(np.isfinite(obs)) and np.isfinite(r)
    assert info["saturated"] == 6 and np.isfinite(r) and r < -1e90


def test_rewards_sum_finite_over_long_worst_episode():
    env = make(n_agents=1000, capacity=10, horizon=10**6)
    env.reset(seed=0)
    total = 0.0
    never = -np.ones(1000, np.float32)
    for _ in range(env.unwrapped.max_age + 200):
        total += env.step(never)[1]
    assert np.isfinite(total)


# --------------------------------------------------------------------------- episode end


def test_truncation_exactly_at_horizon():
    for wrapped in (False, True):
        env = make(horizon=7)
        target = env if wrapped else env.unwrapped
        for episode in range(2):
            target.reset(seed=episode)
            for k in range(1, 8):
                _, _, term, trunc, info = target.step(target.action_space.sample())
                assert term is False
                assert trunc is (k == 7)
                assert info["slot"] == k
    env = make(horizon=1)
    env.reset(seed=0)
    assert env.step(env.action_space.sample())[3] is True


# --------------------------------------------------------------------------- MultiBinary wrapper


def test_multibinary_wrapper():
    n, c = 12, 4
    env = MultiBinaryRequests(make(n_agents=n, capacity=c, erasure_prob=0.0))
    assert env.action_space == spaces.MultiBinary(n)
    u = env.unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(300):
        before = u.age
        a = (rng.random(n) < rng.uniform(0.1, 0.8)).astype(np.int8)
        _, _, _, _, info = env.step(a)
        sent = u.age == 0  # p = 0: sent == delivered
        req = a == 1
        assert info["requests"] == req.sum()
        assert sent.sum() == min(req.sum(), c) and not np.any(sent & ~req)
        if (req & ~sent).any():
            assert before[sent].min() >= before[req & ~sent].max()  # largest AoI first
    for bad in (np.full(n, 2), np.zeros(n + 1, int), np.full(n, 0.5)):
        with pytest.raises(ValueError):
            env.step(bad)


def test_multibinary_equals_score_action():
    n = 15
    wrapped = MultiBinaryRequests(make(n_agents=n, capacity=4))
    raw = make(n_agents=n, capacity=4)
    wrapped.reset(seed=3)
    raw.reset(seed=3)
    rng = np.random.default_rng(1)
    for _ in range(200):
        a = rng.integers(0, 2, n)
        x = wrapped.step(a)
        y = raw.step(np.where(a == 1, 1.0, -1.0).astype(np.float32))
        assert np.array_equal(x[0], y[0]) and x[1:] == y[1:]


def test_multibinary_wrapper_recreatable_from_spec():
    """Gymnasium's checker re-makes a wrapped env from its spec: gym.make(wrapped.spec) must work.

    Wrappers that do not inherit gymnasium.utils.RecordConstructorArgs cannot be recreated.
    """
    wrapped = MultiBinaryRequests(make(n_agents=15, capacity=4))
    again = gym.make(wrapped.spec)
    assert again.action_space == spaces.MultiBinary(15)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*different from the unwrapped version")
        check_env(MultiBinaryRequests(make(n_agents=15, capacity=4).unwrapped), skip_render_check=True)


# --------------------------------------------------------------------------- rgb_array rendering

SENT = SchedulingFrame.SENT_COLOUR
DELIVERED = SchedulingFrame.DELIVERED_COLOUR


def rgb(**kw):
    return make(render_mode="rgb_array", **kw)


def layout(env):
    """The frame layout of an env (it depends only on the network, AoI cap and horizon)."""
    u = env.unwrapped
    return SchedulingFrame(u.network, u.max_age, u.horizon)


def pixel_is(img, colour):
    return np.all(img == np.array(colour, np.uint8), axis=-1)


def bar_height(frame, img, i, colour):
    """Pixels of agent i's type colour in the AoI panel, counted in each of its bar's columns."""
    top, bottom = frame.panel_rows
    cols = slice(frame.agent_x[i], frame.agent_x[i] + frame.bar_width)
    heights = pixel_is(img[top:bottom, cols], colour).sum(axis=0)
    assert np.all(heights == heights[0]), "a bar is a rectangle"
    return int(heights[0])


def expected_height(tau, max_age, panel=150):
    """The documented bar height: log(1 + tau) / log(1 + max_age) of the 150-pixel panel."""
    return panel * np.log1p(min(tau, max_age)) / np.log1p(max_age)


@pytest.mark.parametrize("n, width", [(2, 640), (20, 640), (100, 640), (500, 640)])
def test_rgb_frame_shape_and_dtype(n, width):
    env = rgb(n_agents=n, capacity=max(1, n // 4), horizon=5)
    env.reset(seed=0)
    frames = [env.render()]
    for _ in range(5):
        env.step(env.action_space.sample())
        frames.append(env.render())
    for f in frames:
        assert isinstance(f, np.ndarray) and f.dtype == np.uint8 and f.shape == (256, width, 3)
        assert f.flags.c_contiguous
    assert env.unwrapped.metadata["render_fps"] == 4
    assert "rgb_array" in env.unwrapped.metadata["render_modes"]


@pytest.mark.parametrize("n", [900, 2000])
def test_rgb_frame_widens_past_one_pixel_per_agent(n):
    env = rgb(n_agents=n, capacity=n // 4, horizon=5)
    env.reset(seed=0)
    f = env.render()
    assert f.shape[0] == 256 and f.shape[1] > n and f.shape[1] % 16 == 0  # even: what encoders need
    frame = layout(env)
    assert frame.shape == f.shape and frame.bar_width == 1 and len(set(frame.agent_x.tolist())) == n


def test_rgb_layout_bars_in_type_order_inside_the_frame():
    types = [AgentType(A=0.5, share=0.3), AgentType(A=1.0, share=0.2), AgentType(A=1.15, share=0.5)]
    for n in (5, 17, 100, 700):
        env = rgb(n_agents=n, capacity=1, agent_types=types)
        frame = layout(env)
        x, w = frame.agent_x, frame.bar_width
        assert np.all(np.diff(x) >= w)  # disjoint, left to right
        assert x[0] > 0 and x[-1] + w <= frame.shape[1]
        change = np.diff(env.unwrapped.network.type_index) != 0
        assert change.sum() == 2 and (~change).any()
        assert np.diff(x)[change].min() > np.diff(x)[~change].max()  # a gap where the type changes


def test_rgb_render_is_pure_and_deterministic():
    a, b = rgb(n_agents=30, capacity=7), rgb(n_agents=30, capacity=7)
    a.reset(seed=3)
    b.reset(seed=3)
    acts = action_stream(2, 30, "ties")
    for _ in range(40):
        act = next(acts)
        fa = a.render()
        fa[:] = 0  # the caller owns the frame
        assert not np.array_equal(a.render(), fa)
        a.step(act)
        b.step(act)
        assert np.array_equal(a.render(), b.render())
    # rendering leaves the trajectory alone
    for _ in range(40):
        act = next(acts)
        x, y = a.step(act), b.step(act)
        a.render()
        assert np.array_equal(x[0], y[0]) and x[1:] == y[1:]


def test_rgb_frame_changes_with_the_state():
    env = rgb(n_agents=20, capacity=5, horizon=50)
    env.reset(seed=0)
    first = env.render()
    frames = [first]
    acts = action_stream(0, 20, "uniform")
    for _ in range(10):
        env.step(next(acts))
        frames.append(env.render())
    assert all(not np.array_equal(x, y) for x, y in zip(frames, frames[1:]))
    env.reset(seed=0)
    assert np.array_equal(env.render(), first)  # reset: slot 0, every AoI 0, no marks


def test_rgb_slot_counter_is_the_only_change_in_a_steady_state():
    # every agent saturated and nobody sent: only the slot differs between two slots
    env = rgb(n_agents=12, capacity=3, max_age=4, horizon=100)
    env.reset(seed=0)
    never = -np.ones(12, np.float32)
    for _ in range(6):
        env.step(never)
    f6 = env.render()
    env.step(never)
    f7 = env.render()
    rows = np.flatnonzero(np.any(f6 != f7, axis=(1, 2)))
    assert rows.size > 0 and rows.max() < layout(env).panel_rows[0]


def test_rgb_bar_heights_are_the_log_scaled_ages():
    # p = 0 and one request per slot: agent i is delivered in slot i, so the ages end up distinct
    n, max_age = 16, 40
    env = rgb(n_agents=n, capacity=2, erasure_prob=0.0, max_age=max_age, horizon=1000)
    u = env.unwrapped
    env.reset(seed=0)
    for i in list(range(n)) + [None] * 30:
        a = -np.ones(n, np.float32)
        if i is not None:
            a[i] = 1.0
        env.step(a)
    img, frame = env.render(), layout(env)
    colours = type_colours(u.network.n_types)[u.network.type_index]
    assert len(set(u.age.tolist())) > 2 and u.age.max() == max_age
    for i, tau in enumerate(u.age):
        assert abs(bar_height(frame, img, i, colours[i]) - expected_height(tau, max_age)) <= 0.5 + 1e-9
    # nothing of a type colour outside the bars in the panel
    top, bottom = frame.panel_rows
    coloured = np.zeros(img.shape[1], bool)
    for colour in type_colours(u.network.n_types):
        coloured |= pixel_is(img[top:bottom], colour).any(axis=0)
    bars = np.zeros(img.shape[1], bool)
    for x in frame.agent_x:
        bars[x : x + frame.bar_width] = True
    assert not np.any(coloured & ~bars)


def test_rgb_marks_at_the_sent_and_delivered_agents():
    """Requests below C are all sent; the delivered ones are those whose AoI is 0 afterwards."""
    n, c = 20, 6
    requesters = [1, 4, 9, 13, 18]
    for seed in range(50):
        env = rgb(n_agents=n, capacity=c, erasure_prob=0.5, horizon=100)
        env.reset(seed=seed)
        for _ in range(3):
            env.step(-np.ones(n, np.float32))
        a = -np.ones(n, np.float32)
        a[requesters] = 0.7
        obs, *_, info = env.step(a)
        delivered = set(np.flatnonzero(obs[:, 0] == 0).tolist())
        if 0 < len(delivered) < len(requesters):
            break
    else:
        pytest.fail("no seed with both delivered and erased packets")
    assert delivered <= set(requesters) and info["attempts"] == len(requesters)
    img, frame = env.render(), layout(env)
    for i in range(n):
        cols = slice(frame.agent_x[i], frame.agent_x[i] + frame.bar_width)
        sent_mark = pixel_is(img[slice(*frame.sent_rows), cols], SENT)
        got_mark = pixel_is(img[slice(*frame.delivered_rows), cols], DELIVERED)
        assert sent_mark.all() == (i in requesters) and sent_mark.any() == (i in requesters), i
        assert got_mark.all() == (i in delivered) and got_mark.any() == (i in delivered), i
    # no mark outside the agents' columns
    for rows, colour, agents in (
        (frame.sent_rows, SENT, requesters),
        (frame.delivered_rows, DELIVERED, sorted(delivered)),
    ):
        marked = np.flatnonzero(pixel_is(img[slice(*rows)], colour).any(axis=0))
        expected = np.concatenate([np.arange(frame.agent_x[i], frame.agent_x[i] + frame.bar_width) for i in agents])
        assert np.array_equal(marked, expected)
    # the next frame after a slot without requests has no marks
    env.step(-np.ones(n, np.float32))
    img = env.render()
    assert not pixel_is(img[slice(*frame.sent_rows)], SENT).any()
    assert not pixel_is(img[slice(*frame.delivered_rows)], DELIVERED).any()


@pytest.mark.parametrize("requests", [0, 1, 3, 7, 12])
def test_rgb_capacity_bar_is_attempts_over_c(requests):
    n, c = 30, 7
    env = rgb(n_agents=n, capacity=c, erasure_prob=0.3)
    env.reset(seed=5)
    a = -np.ones(n, np.float32)
    a[:requests] = 1.0
    _, _, _, _, info = env.step(a)
    img, frame = env.render(), layout(env)
    r0, r1 = frame.capacity_rows
    row = img[(r0 + r1) // 2]
    outline = np.flatnonzero(pixel_is(img[r0 - 1], INK))  # the bar's top border
    x0, x1 = outline.min() + 1, outline.max()
    grey = np.flatnonzero(pixel_is(row, SENT))
    green = np.flatnonzero(pixel_is(row, DELIVERED))
    filled = np.concatenate([grey, green])
    attempts, deliveries = min(requests, c), info["deliveries"]
    assert info["attempts"] == attempts
    # the filled length, from the bar's left end, is attempts / C of it (a pixel for the rounding)
    end = filled.max() + 1 if filled.size else x0
    assert abs((end - x0) - (x1 - x0) * attempts / c) <= 1
    green_end = green.max() + 1 if green.size else x0
    assert abs((green_end - x0) - (x1 - x0) * deliveries / c) <= 1
    if green.size and grey.size:
        assert green.max() < grey.min()  # deliveries first, the erased attempts after them


def test_render_mode_none_draws_nothing():
    env = make(n_agents=10, capacity=2)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    assert env.unwrapped.render() is None


def test_frame_rejects_bad_inputs():
    frame = SchedulingFrame(make_network(10, capacity=2), max_age=50, horizon=9)
    with pytest.raises(ValueError, match="age"):
        frame.draw(0, np.zeros(9, np.int64))
    with pytest.raises(ValueError, match="sent"):
        frame.draw(0, np.zeros(10, np.int64), sent=np.zeros(10, np.int64))
    with pytest.raises(ValueError, match="delivered"):
        frame.draw(0, np.zeros(10, np.int64), delivered=np.zeros(11, bool))


def test_rgb_episode_collected_by_render_collection():
    """Without moviepy, what RecordVideo would encode: a frame after reset and after each step."""
    horizon = 6
    env = gym.wrappers.RenderCollection(rgb(n_agents=20, capacity=5, horizon=horizon))
    ref = rgb(n_agents=20, capacity=5, horizon=horizon)
    assert env.render_mode == "rgb_array_list"
    env.reset(seed=1)
    ref.reset(seed=1)
    expected = [ref.render()]
    acts = action_stream(3, 20, "sparse")
    done = False
    while not done:
        a = next(acts)
        *_, term, trunc, _ = env.step(a)
        ref.step(a)
        expected.append(ref.render())
        done = term or trunc
    frames = env.render()
    assert len(frames) == horizon + 1
    assert all(np.array_equal(f, e) for f, e in zip(frames, expected))
    assert all(f.shape == frames[0].shape and f.dtype == np.uint8 for f in frames)


def test_rgb_episode_recorded_by_record_video(tmp_path):
    moviepy = pytest.importorskip("moviepy")
    try:
        VideoFileClip = moviepy.VideoFileClip  # moviepy >= 2
    except AttributeError:
        from moviepy.editor import VideoFileClip
    horizon = 12
    env = gym.wrappers.RecordVideo(
        rgb(n_agents=20, capacity=5, horizon=horizon), str(tmp_path / "videos"), episode_trigger=lambda episode: True
    )
    ref = rgb(n_agents=20, capacity=5, horizon=horizon)
    env.reset(seed=2)
    ref.reset(seed=2)
    expected = [ref.render()]
    acts = action_stream(4, 20, "sparse")
    for _ in range(horizon):
        a = next(acts)
        env.step(a)
        ref.step(a)
        expected.append(ref.render())
    env.close()
    videos = sorted((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0
    clip = VideoFileClip(str(videos[0]))
    try:
        assert tuple(clip.size) == (640, 256) and clip.fps == 4
        decoded = list(clip.iter_frames())
    finally:
        clip.close()
    assert len(decoded) == horizon + 1
    # lossy encoding: each decoded frame is close to the frame rendered at that slot, and closer
    # to it than to the other slots' frames
    for k, f in enumerate(decoded):
        err = [np.abs(f.astype(int) - e.astype(int)).mean() for e in expected]
        assert err[k] < 3 and err[k] == min(err), (k, err)


def test_text_font():
    img = np.zeros((20, 200, 3), np.uint8)
    draw_text(img, 2, 2, "slot 12/90", (255, 255, 255), 2)
    upper = np.zeros_like(img)
    draw_text(upper, 2, 2, "SLOT 12/90", (255, 255, 255), 2)
    assert np.array_equal(img, upper) and img.any()
    drawn = np.flatnonzero(img.any(axis=(0, 2)))
    assert drawn.min() >= 2 and drawn.max() < 2 + text_width("SLOT 12/90", 2)
    glyphs = {}
    for ch in "0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZ./:=-%()":
        g = np.zeros((5, 3, 3), np.uint8)
        draw_text(g, 0, 0, ch, (1, 1, 1))
        glyphs[ch] = g.tobytes()
        assert g.any(), ch
    assert len(set(glyphs.values())) == len(glyphs)  # every character is told apart
    draw_text(img, -5, -3, "CLIPPED", (9, 9, 9), 2)  # partly outside: drawn where it fits
    draw_text(img, 500, 500, "GONE", (9, 9, 9), 2)
    with pytest.raises(ValueError, match="lacks"):
        draw_text(img, 0, 0, "AOI#", (0, 0, 0))
