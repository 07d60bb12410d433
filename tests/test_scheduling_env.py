"""``matbp/Scheduling-v0``: API conformance, dynamics, determinism, robustness."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings, strategies as st

import matbp_envs  # noqa: F401  (registers the env)
from matbp_envs.core.scheduling import SchedulingModel
from matbp_envs.core.streams import channel_rng
from matbp_envs.envs.scheduling_v0 import SchedulingEnv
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


MATRIX_TYPE = AgentType(A=[[1.0, 0.3], [0.0, 0.8]], B=[[0.1], [0.2]], C_W=[[1.0, 0.2], [0.2, 1.0]],
                        Q=np.eye(2), x0_cov=np.eye(2), share=0.5, name="2x2")


@pytest.mark.parametrize("kwargs", [
    dict(),
    dict(n_agents=7, capacity=2, erasure_prob=0.0),
    dict(n_agents=9, capacity=4, agent_types=[MATRIX_TYPE, AgentType(A=1.15, share=0.5)]),
], ids=["paper", "small p=0", "matrix"])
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
        gym.make(ENV_ID, n_agents=10, capacity=2, render_mode="human")


def test_registration_on_import_in_fresh_process():
    import subprocess
    import sys
    code = ("import gymnasium as gym; assert 'matbp/Scheduling-v0' not in gym.registry; "
            "import matbp_envs; e = gym.make('matbp/Scheduling-v0', n_agents=5, capacity=2); "
            "print(e.unwrapped.network.n_agents); "
            "v = gym.make_vec('matbp/Scheduling-v0', num_envs=2, vectorization_mode='vector_entry_point', "
            "n_agents=5, capacity=2); print(type(v).__name__, v.num_envs)")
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
        c = [tables.setdefault((i, tau), direct_cost(u.network.types[i], tau))
             for i, tau in zip(u.network.type_index, before)]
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
@given(seed=st.integers(0, 2 ** 31 - 1), action_seed=st.integers(0, 2 ** 31 - 1),
       kind=st.sampled_from(["uniform", "sparse", "ties", "all", "never"]),
       n=st.integers(2, 40), data=st.data())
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
@given(seed=st.integers(0, 2 ** 31 - 1), action_seed=st.integers(0, 2 ** 31 - 1),
       kind=st.sampled_from(["uniform", "sparse", "ties", "all"]),
       max_age=st.sampled_from([None, 3, 20]))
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
        assert zero.sum() == info["deliveries"]          # zero AoI <=> delivered this slot
        assert np.all(a[zero] > 0)                        # only requesters can be delivered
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


@pytest.mark.parametrize("bad", [
    np.zeros(19, np.float32), np.zeros(21, np.float32), np.zeros((20, 1), np.float32),
    np.zeros((), np.float32), "nan", "inf", "-inf", "text",
], ids=["short", "long", "column", "scalar", "nan", "inf", "-inf", "text"])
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
    if isinstance(bad, str) and bad != "text":
        value = float(bad)
        bad = next(action_stream(2, n)).copy()
        bad[3] = value
    before = _state(env.unwrapped)
    with pytest.raises(ValueError):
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
    env = make(n_agents=n, capacity=5, horizon=10 ** 6)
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
    env = make(n_agents=6, capacity=2, erasure_prob=0.5, agent_types=[t], horizon=10 ** 6)
    u = env.unwrapped
    env.reset(seed=0)
    assert direct_cost(t, u.max_age) <= 1e100 < direct_cost(t, u.max_age + 1)
    for _ in range(u.max_age + 50):
        obs, r, *_ , info = env.step(-np.ones(6, np.float32))
        assert np.all(np.isfinite(obs)) and np.isfinite(r)
    assert info["saturated"] == 6 and np.isfinite(r) and r < -1e90


def test_rewards_sum_finite_over_long_worst_episode():
    env = make(n_agents=1000, capacity=10, horizon=10 ** 6)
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
        check_env(MultiBinaryRequests(make(n_agents=15, capacity=4).unwrapped),
                  skip_render_check=True)
