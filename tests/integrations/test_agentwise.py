"""The agent-wise actor-critic: equivariance, one set of weights at any N, imitation, PPO end to end."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from matbp_envs.model import AgentType, make_network

pytest.importorskip("stable_baselines3", reason="stable-baselines3 not installed (train extra)")

import torch  # noqa: E402
from gymnasium import spaces  # noqa: E402

from matbp_envs.integrations.agentwise import AgentwisePolicy, imitate, whittle_logits  # noqa: E402

torch.set_num_threads(1)
NET = make_network(n_agents=10, capacity_ratio=0.25)


def _policy(n: int = 10, seed: int = 0, **kwargs) -> AgentwisePolicy:
    torch.manual_seed(seed)
    obs = spaces.Box(0.0, 1.0, (n, 1 + NET.n_types), np.float32)
    return AgentwisePolicy(obs, spaces.Box(-1.0, 1.0, (n,), np.float32), lambda _: 1e-3, **kwargs)


def _observations(rng, batch: int, n: int) -> np.ndarray:
    obs = np.zeros((batch, n, 1 + NET.n_types), np.float32)
    obs[:, :, 0] = rng.random((batch, n))
    obs[:, np.arange(n), 1 + rng.integers(0, NET.n_types, n)] = 1.0
    return obs


POLICY = _policy()


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 30), seed=st.integers(0, 2**31 - 1))
def test_permuting_the_agents_permutes_the_scores_and_keeps_the_value(n, seed):
    rng = np.random.default_rng(seed)
    obs = _observations(rng, 3, n)
    perm = rng.permutation(n)
    scores, permuted = POLICY.scores(obs), POLICY.scores(obs[:, perm])
    # float32 sums in another order: equal to round-off
    np.testing.assert_allclose(permuted, scores[:, perm], rtol=0, atol=1e-6)
    with torch.no_grad():
        v = POLICY.predict_values(torch.as_tensor(obs))
        vp = POLICY.predict_values(torch.as_tensor(obs[:, perm]))
    np.testing.assert_allclose(vp.numpy(), v.numpy(), rtol=0, atol=1e-5)
    assert scores.shape == (3, n) and np.all((scores > 0) & (scores < 1))


@settings(max_examples=20, deadline=None)
@given(n=st.integers(1, 20), copies=st.integers(2, 5), seed=st.integers(0, 2**31 - 1))
def test_one_set_of_weights_scores_any_population_size(n, copies, seed):
    # Mean pooling: k copies of a population have the same summary, so each copy of an agent gets
    # the agent's score in the population of N; a population of other rows changes them.
    obs = _observations(np.random.default_rng(seed), 2, n)
    big = np.concatenate([obs] * copies, axis=1)
    small_scores, big_scores = POLICY.scores(obs), POLICY.scores(big)
    assert big_scores.shape == (2, n * copies)
    np.testing.assert_allclose(big_scores, np.tile(small_scores, (1, copies)), rtol=0, atol=1e-6)


def test_the_population_summary_reaches_every_score():
    obs = _observations(np.random.default_rng(0), 1, 6)
    other = obs.copy()
    other[0, 1:, 0] = 1.0 - other[0, 1:, 0]  # agent 0 unchanged, the others not
    assert abs(POLICY.scores(obs)[0, 0] - POLICY.scores(other)[0, 0]) > 1e-6


def test_log_prob_and_entropy_are_per_agent_means_of_the_gaussian():
    policy = _policy(log_std_init=-1.0)
    obs = torch.as_tensor(_observations(np.random.default_rng(1), 4, 10))
    actions = torch.as_tensor(np.random.default_rng(2).uniform(-1, 1, (4, 10)).astype(np.float32))
    values, log_prob, entropy = policy.evaluate_actions(obs, actions)
    mu = policy.scores(obs.numpy())
    sigma = np.exp(-1.0)
    # independent computation of the normal log-density and entropy
    lp = -0.5 * ((actions.numpy() - mu) / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)
    np.testing.assert_allclose(log_prob.detach().numpy(), lp.mean(axis=1), rtol=1e-5)
    np.testing.assert_allclose(entropy.detach().numpy(), 0.5 + 0.5 * np.log(2 * np.pi) + np.log(sigma), rtol=1e-5)
    assert values.shape == (4, 1)
    summed = _policy(log_std_init=-1.0, per_agent=False)
    np.testing.assert_allclose(summed.evaluate_actions(obs, actions)[1].detach().numpy(), lp.sum(axis=1), rtol=1e-5)


def test_bad_spaces_and_options_are_refused():
    box = spaces.Box(0.0, 1.0, (10, 4), np.float32)
    with pytest.raises(ValueError, match="observation_space"):
        AgentwisePolicy(spaces.Box(0.0, 1.0, (40,), np.float32), spaces.Box(-1, 1, (10,)), lambda _: 1e-3)
    with pytest.raises(ValueError, match="action_space"):
        AgentwisePolicy(box, spaces.Box(-1, 1, (9,)), lambda _: 1e-3)
    with pytest.raises(ValueError, match="net_arch"):
        AgentwisePolicy(box, spaces.Box(-1, 1, (10,)), lambda _: 1e-3, net_arch=[64])
    with pytest.raises(ValueError, match=r"\(batch, N, 4\)"):
        POLICY.scores(np.zeros((2, 10, 5), np.float32))


def test_frozen_actor_keeps_the_scores_under_an_optimizer_step():
    policy = _policy(seed=3)
    obs = torch.as_tensor(_observations(np.random.default_rng(3), 4, 10))
    before = policy.scores(obs.numpy())
    policy.set_actor_trainable(False)
    values, log_prob, _ = policy.evaluate_actions(obs, torch.zeros(4, 10))
    (values.sum() - log_prob.sum()).backward()
    policy.optimizer.step()
    np.testing.assert_array_equal(policy.scores(obs.numpy()), before)
    policy.set_actor_trainable(True)
    assert all(p.requires_grad for p in policy.actor_parameters())


@pytest.mark.parametrize("reference", ["whittle", "greedy-cost"])
def test_whittle_logits_order_agents_as_the_reference_index(reference):
    from matbp_envs.policies.schedulers import Whittle
    from matbp_envs.theory.aoi import cost

    index = (
        Whittle(NET, 200).index if reference == "whittle" else np.stack([cost(t, np.arange(201)) for t in NET.types])
    )
    logits = whittle_logits(NET, 200, reference=reference)
    inside = np.abs(logits) < 4.0  # the clip keeps the order only inside [-4, 4]
    assert inside.sum() > 20
    a, b = index[inside], logits[inside]
    # float32 logits resolve relative differences of about 1e-7, not the last bits of two types'
    # costs that are equal in exact arithmetic (5 * 6^2 = 180 against 179.99999999999997)
    diff = a[:, None] - a[None, :]
    order = np.sign(diff) * (np.abs(diff) > 1e-6 * np.maximum(np.abs(a[:, None]), np.abs(a[None, :])))
    assert np.all(np.sign(b[:, None] - b[None, :])[order != 0] == order[order != 0])
    with pytest.raises(ValueError, match="scale"):
        whittle_logits(NET, 200, scale=0.0)
    with pytest.raises(ValueError, match="reference must be one of"):
        whittle_logits(NET, 200, reference="matbp")


def test_imitation_sends_the_agents_whittle_sends():
    from matbp_envs.envs.scheduling_wrappers import SchedulingNormalization
    from matbp_envs.integrations.sb3_scheduler import SB3Scheduler
    from matbp_envs.policies.schedulers import Whittle
    from matbp_envs.theory.aoi import default_max_age

    max_age = default_max_age(NET.types)
    norm = SchedulingNormalization(max_age=max_age)
    policy = _policy(seed=4)
    fit = imitate(policy, NET, norm, max_age, runs=4, slots=300, epochs=400, seed=1)
    assert fit["pair_agreement"] > 0.95

    class Model:  # what SB3Scheduler reads off an SB3 model
        observation_space = policy.observation_space

    model = Model()
    model.policy = policy
    sched = SB3Scheduler(model, NET, {"env": {"max_age": max_age}, "normalization": norm.as_dict()})
    age = np.random.default_rng(5).integers(0, 15, size=(200, NET.n_agents))
    top = np.argsort(-sched.scores(age), axis=1)[:, : NET.capacity]
    ref = np.argsort(-Whittle(NET, max_age).scores(age, None), axis=1, kind="stable")[:, : NET.capacity]
    same = np.mean([len(set(x) & set(y)) / NET.capacity for x, y in zip(top, ref)])
    assert same > 0.9


def test_ppo_trains_and_the_saved_model_evaluates_at_another_n(tmp_path):
    from stable_baselines3 import PPO

    from matbp_envs import cli
    from matbp_envs.integrations.artifacts import write_artifact
    from matbp_envs.integrations.sb3 import make_scheduling_vec_env
    from matbp_envs.integrations.sb3_scheduler import load_sb3_scheduler

    venv, norm = make_scheduling_vec_env(num_envs=4, seed=0, network=NET, horizon=40)
    model = PPO(AgentwisePolicy, venv, n_steps=32, batch_size=64, n_epochs=2, seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps == 256
    path = tmp_path / "agentwise.zip"
    model.save(path)
    write_artifact(path, "scheduling", NET, {"horizon": 40, "max_age": venv.venv.unwrapped.max_age}, norm)

    big = make_network(n_agents=37, capacity=9, erasure_prob=0.3)
    sched = load_sb3_scheduler(path, big)
    age = np.random.default_rng(0).integers(0, 30, size=(3, 37))
    scores = sched.scores(age)
    assert scores.shape == (3, 37) and scores.dtype == np.float32
    # the loader's scores are the policy's mean scores on the normalised observation
    np.testing.assert_allclose(scores, model.policy.scores(sched.observation(age)), rtol=0, atol=0)
    with pytest.raises(ValueError, match="types"):
        load_sb3_scheduler(path, make_network(n_agents=12, agent_types=[AgentType(A=0.5)]))
    assert (
        cli.main(
            [
                "evaluate",
                "--n-agents",
                "40",
                "--capacity-ratio",
                "0.25",
                "--policies",
                f"sb3:{path},whittle",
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


def test_learned_scores_figure_of_an_imitated_policy(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    from stable_baselines3 import PPO

    from matbp_envs.integrations.artifacts import write_artifact
    from matbp_envs.integrations.sb3 import make_scheduling_vec_env

    root = Path(__file__).resolve().parents[2]
    venv, norm = make_scheduling_vec_env(num_envs=2, seed=0, network=NET, horizon=40)
    model = PPO(AgentwisePolicy, venv, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu")
    max_age = venv.venv.unwrapped.max_age
    imitate(model.policy, NET, norm, max_age, runs=4, slots=300, epochs=300, seed=0)
    path = tmp_path / "aw.zip"
    model.save(path)
    write_artifact(path, "scheduling", NET, {"horizon": 40, "max_age": max_age}, norm)
    env = {**os.environ, "PYTHONPATH": str(root), "MPLBACKEND": "Agg"}
    run = [sys.executable, str(root / "baselines" / "learned_scores.py")]
    proc = subprocess.run(
        [*run, str(path), "--out", str(tmp_path / "s.png")], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "s.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    flat = tmp_path / "flat.zip"
    PPO("MlpPolicy", venv, n_steps=32, batch_size=64, seed=0, device="cpu").save(flat)
    write_artifact(flat, "scheduling", NET, {"horizon": 40, "max_age": max_age}, norm)
    proc = subprocess.run(
        [*run, str(flat), "--out", str(tmp_path / "f.png")], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode != 0 and "not an agent-wise policy" in proc.stderr


def test_the_committed_model_loads_at_another_n_and_ranks_as_the_whittle_index():
    from pathlib import Path

    from matbp_envs.integrations.sb3_scheduler import load_sb3_scheduler
    from matbp_envs.policies.schedulers import Whittle

    path = Path(__file__).resolve().parents[2] / "docs" / "models" / "agentwise_N100.zip"
    net = make_network(n_agents=40, capacity_ratio=0.25)
    sched = load_sb3_scheduler(path, net)
    age = np.random.default_rng(7).integers(0, 12, size=(100, 40))
    top = np.argsort(-sched.scores(age), axis=1)[:, : net.capacity]
    ref = np.argsort(-Whittle(net, sched.max_age).scores(age, None), axis=1, kind="stable")[:, : net.capacity]
    same = np.mean([len(set(x) & set(y)) / net.capacity for x, y in zip(top, ref)])
    assert same > 0.95  # ties of equal Whittle index may go either way
