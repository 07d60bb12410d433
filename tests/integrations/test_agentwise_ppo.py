"""PPO with per-agent credit: the sent mask, per-agent GAE, the priced rewards against the env's
objective, the per-agent critic, and a short run end to end at another N."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from matbp_envs.model import make_network

pytest.importorskip("stable_baselines3", reason="stable-baselines3 not installed (train extra)")

import torch  # noqa: E402
from gymnasium import spaces  # noqa: E402

from matbp_envs.core.scheduling import select_attempts  # noqa: E402
from matbp_envs.integrations.agentwise import AgentwisePolicy  # noqa: E402
from matbp_envs.integrations.agentwise_ppo import AgentwisePPO, agent_gae, sent_mask  # noqa: E402

torch.set_num_threads(1)
NET = make_network(n_agents=10, capacity_ratio=0.25, erasure_prob=0.2)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 40), seed=st.integers(0, 2**31 - 1), data=st.data())
def test_sent_mask_is_the_cores_selection_for_distinct_scores(n, seed, data):
    capacity = data.draw(st.integers(1, n))
    rng = np.random.default_rng(seed)
    scores = rng.uniform(-0.5, 1.0, (3, n)).astype(np.float32)  # distinct with probability 1
    age = rng.integers(0, 50, (3, n))
    expect = select_attempts(scores, age, capacity, None, tie_raw=np.zeros((3, n), np.uint64))
    np.testing.assert_array_equal(sent_mask(scores, capacity), expect)
    assert (sent_mask(scores, capacity).sum(axis=1) <= capacity).all()


def test_agent_gae_is_the_discounted_series_of_td_errors():
    rng = np.random.default_rng(1)
    T, E, N, gamma, lam = 7, 2, 3, 0.9, 0.8
    rewards = rng.normal(size=(T, E, N)).astype(np.float32)
    values = rng.normal(size=(T, E, N)).astype(np.float32)
    last = rng.normal(size=(E, N)).astype(np.float32)
    starts = np.zeros((T, E), bool)
    starts[4, 1] = True  # env 1 starts an episode at step 4: no bootstrap across it
    adv, ret = agent_gae(rewards, values, starts, last, np.zeros(E, bool), gamma, lam)
    for e in range(E):
        nxt = np.concatenate([values[1:, e], last[None, e]])
        cont = np.ones(T)
        if e == 1:
            cont[3] = 0.0
        delta = rewards[:, e] + gamma * nxt * cont[:, None] - values[:, e]
        for t in range(T):
            want, w = np.zeros(N), 1.0
            for k in range(t, T):
                want += w * delta[k]
                if cont[k] == 0.0:
                    break
                w *= gamma * lam
            np.testing.assert_allclose(adv[t, e], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, adv + values)


def _model(n_envs=4, horizon=40, knee=10.0, **kwargs):
    from matbp_envs.integrations.sb3 import make_scheduling_vec_env

    venv, norm = make_scheduling_vec_env(
        num_envs=n_envs, seed=0, network=NET, horizon=horizon, normalization={"knee": knee}
    )
    kwargs = {"n_steps": 16, "batch_size": 32, "n_epochs": 1, "seed": 0, "device": "cpu", **kwargs}
    return AgentwisePPO(AgentwisePolicy, venv, **kwargs), venv, norm


def test_priced_agent_rewards_sum_to_the_envs_reward_up_to_the_price_of_c_attempts():
    """Below the knee the agents' priced rewards add up to N times the env's normalised reward
    minus lambda C / LB: the per-agent credit keeps the objective."""
    from matbp_envs.theory.relaxed import relaxed_solution

    model, venv, _ = _model(knee=None)
    relaxed = relaxed_solution(NET)
    assert model.price == pytest.approx(relaxed.multiplier) and model.knee is None
    venv.reset()
    rng = np.random.default_rng(2)
    for _ in range(30):
        age = np.array(venv.get_attr("age")[0])
        actions = rng.uniform(0.01, 1.0, (4, NET.n_agents)).astype(np.float32)
        _, reward, _, _ = venv.step(actions)
        r = model.agent_rewards(age, sent_mask(actions, NET.capacity))
        lhs = r.sum(axis=1) + model.price * NET.capacity / relaxed.lower_bound
        np.testing.assert_allclose(lhs, NET.n_agents * reward, rtol=1e-5)


def test_the_per_agent_critic_is_equivariant_and_any_n():
    torch.manual_seed(0)
    obs_space = spaces.Box(0.0, 1.0, (10, 1 + NET.n_types), np.float32)
    policy = AgentwisePolicy(obs_space, spaces.Box(-1, 1, (10,), np.float32), lambda _: 1e-3, critic="agent")
    rng = np.random.default_rng(3)
    obs = np.zeros((2, 23, 1 + NET.n_types), np.float32)
    obs[:, :, 0] = rng.random((2, 23))
    obs[:, np.arange(23), 1 + rng.integers(0, NET.n_types, 23)] = 1.0
    perm = rng.permutation(23)
    with torch.no_grad():
        v = policy.agent_values(torch.as_tensor(obs))
        vp = policy.agent_values(torch.as_tensor(obs[:, perm]))
        pooled = policy.predict_values(torch.as_tensor(obs))
    assert v.shape == (2, 23)
    torch.testing.assert_close(vp, v[:, perm])
    torch.testing.assert_close(pooled[:, 0], v.mean(dim=1))
    with pytest.raises(ValueError, match="critic"):
        AgentwisePolicy(obs_space, spaces.Box(-1, 1, (10,), np.float32), lambda _: 1e-3, critic="both")
    with pytest.raises(ValueError, match="critic='agent'"):
        AgentwisePolicy(obs_space, spaces.Box(-1, 1, (10,), np.float32), lambda _: 1e-3).agent_values(obs)


def test_agentwise_ppo_trains_and_the_saved_model_evaluates_at_another_n(tmp_path):
    from stable_baselines3 import PPO

    from matbp_envs.integrations.artifacts import write_artifact
    from matbp_envs.integrations.sb3_scheduler import load_sb3_scheduler

    model, venv, norm = _model(horizon=24)
    before = [p.detach().clone() for p in model.policy.actor_parameters()]
    model.learn(128)
    assert model.num_timesteps == 128
    buf = model.agent_rollout
    assert buf["advantages"].shape == (16, 4, NET.n_agents) and np.isfinite(buf["returns"]).all()
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.actor_parameters()))
    path = tmp_path / "credit.zip"
    model.save(path)
    write_artifact(path, "scheduling", NET, {"horizon": 24, "max_age": venv.venv.unwrapped.max_age}, norm)
    assert "agent_rollout" not in PPO.load(path, device="cpu").__dict__
    big = make_network(n_agents=41, capacity=10, erasure_prob=0.2)
    sched = load_sb3_scheduler(path, big)
    age = np.random.default_rng(4).integers(0, 30, size=(2, 41))
    np.testing.assert_array_equal(sched.scores(age), np.clip(model.policy.scores(sched.observation(age)), -1, 1))
    with pytest.raises(ValueError, match="AgentwisePolicy"):
        AgentwisePPO("MlpPolicy", venv)
