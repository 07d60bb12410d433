"""RL on consensus_v0: the normalisation wrapper, the SuperSuit parameter-sharing route with PPO,
the sb3: controller loader and train/consensus_ppo.py (tiny budgets)."""

from __future__ import annotations

import importlib.util
import json
import pickle
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
from pettingzoo.test import parallel_api_test

from matbp_envs.envs import consensus_v0
from matbp_envs.envs.consensus_wrappers import ConsensusNormalization, NormalizeConsensus
from matbp_envs.model import AgentType, make_network

ROOT = Path(__file__).resolve().parents[2]
NET = make_network(n_agents=12, capacity_ratio=0.25, erasure_prob=0.2)
HORIZON = 24

needs_sb3 = pytest.mark.skipif(
    any(importlib.util.find_spec(m) is None for m in ("stable_baselines3", "supersuit", "torch")),
    reason="needs the train extra: pip install torch==2.13.0 && pip install 'matbp-envs[train]'",
)


def wrapped(horizon=HORIZON, network=NET, **norm):
    return NormalizeConsensus(consensus_v0.parallel_env(network=network, horizon=horizon), **norm)


# ----------------------------------------------------------------------------- the wrapper


def test_wrapper_passes_parallel_api_test():
    parallel_api_test(wrapped(horizon=15), num_cycles=40)


def test_wrapper_keeps_the_dynamics_and_transforms_as_documented():
    """Lockstep: raw env driven with U = a * scale equals the wrapped env driven with a."""
    scale = (2.0, 50.0, 100.0)
    env = wrapped(action_scale=scale)
    raw = consensus_v0.parallel_env(network=NET, horizon=HORIZON)
    norm = env.normalization
    obs, _ = env.reset(seed=3)
    robs, _ = raw.reset(seed=3)
    rng = np.random.default_rng(0)
    per_agent_scale = np.asarray(scale)[NET.type_index]
    space = env.observation_space(env.possible_agents[0])
    steps = 0
    while env.agents:
        for a in env.agents:
            assert space.contains(obs[a]), (a, obs[a])
        raw_batch = np.stack([robs[a] for a in raw.agents])
        got = np.stack([obs[a] for a in env.agents])
        expected = raw_batch.copy()
        expected[:, 0] = np.clip(raw_batch[:, 0] / np.float32(10.0), -10, 10)
        expected[:, 1] = np.log1p(raw_batch[:, 1]) / np.float32(np.log1p(raw.max_age))
        expected[:, 2] = np.exp(-raw.core_state.k / 10.0)
        np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-7)
        acts = rng.uniform(-1.3, 1.3, (len(env.agents), 1)).astype(np.float32)  # some outside [-1, 1]
        U = np.clip(acts.astype(np.float64), -1, 1) * per_agent_scale[:, None]
        obs, rew, term, trunc, info = env.step(dict(zip(env.agents, acts)))
        robs, rrew, rterm, rtrunc, rinfo = raw.step(dict(zip(raw.agents, U)))
        assert pickle.dumps(env.unwrapped.core_state) == pickle.dumps(raw.core_state)
        for a in rrew:
            assert info[a]["cost"] == -rrew[a]
            assert rew[a] == pytest.approx(norm.reward(rrew[a]))
            assert info[a].get("TimeLimit.truncated", False) == rtrunc[a]
        assert trunc == rtrunc and term == rterm
        steps += 1
    assert steps == HORIZON and raw.agents == []


def test_wrapper_spaces_and_cached_objects():
    env = wrapped()
    a0, a1 = env.possible_agents[:2]
    assert env.observation_space(a0) is env.observation_space(a1)
    assert env.action_space(a0) is env.action_space(a0)
    assert env.action_space(a0).low.tolist() == [-1.0] and env.action_space(a0).high.tolist() == [1.0]
    box = env.observation_space(a0)
    assert box.dtype == np.float32 and box.shape == (1 + 2 + NET.n_types,)
    assert box.low[0] == -10 and box.high[0] == 10 and box.high[1] == 1
    assert env.unwrapped.render_mode is None and env.render_mode is None


def test_decay_time_feature_does_not_depend_on_the_horizon():
    n1 = ConsensusNormalization.for_env(wrapped())
    raw = np.zeros((3, 6), dtype=np.float32)
    for h in (24, 200, 1000):
        raw[:, 2] = np.array([0, 7, 24]) / h
        np.testing.assert_allclose(n1.observation(raw, h)[:, 2], np.exp(-np.array([0, 7, 24]) / 10.0), rtol=1e-6)


def test_wrapper_rejects_bad_actions_and_keeps_the_state():
    env = wrapped()
    env.reset(seed=1)
    before = pickle.dumps(env.unwrapped.core_state)
    acts = {a: np.zeros(1, np.float32) for a in env.agents}
    with pytest.raises(ValueError, match="finite"):
        env.step({**acts, env.agents[0]: np.array([np.nan], np.float32)})
    with pytest.raises(ValueError, match="one entry per live agent"):
        env.step({a: v for a, v in list(acts.items())[1:]})
    with pytest.raises(ValueError, match="shape"):
        env.step({**acts, env.agents[0]: np.zeros(2, np.float32)})
    assert pickle.dumps(env.unwrapped.core_state) == before


def test_normalization_round_trip_and_validation():
    norm = ConsensusNormalization.for_env(
        wrapped(), action_scale=(1.0, 2.0, 3.0), knee=None, time_mode="horizon", age_mode="linear"
    )
    again = ConsensusNormalization.from_dict(json.loads(json.dumps(norm.as_dict())))
    assert again == norm
    for bad, match in [
        (dict(action_scale=(1.0, 2.0)), "one per type"),
        (dict(z_scale=0), "z_scale"),
        (dict(age_mode="sqrt"), "age_mode"),
        (dict(time_mode="x"), "time_mode"),
        (dict(knee=-1.0), "knee"),
        (dict(action_scale=float("nan")), "action_scale"),
    ]:
        with pytest.raises(ValueError, match=match):
            ConsensusNormalization.for_env(wrapped(), **bad)
    with pytest.raises(TypeError, match="consensus_v0"):
        NormalizeConsensus(consensus_v0.raw_env(network=NET))  # an AEC env is not a parallel env
    with pytest.raises(ValueError, match="not both"):
        NormalizeConsensus(consensus_v0.parallel_env(network=NET), norm, knee=1.0)


def test_reward_transform():
    norm = ConsensusNormalization.for_env(wrapped(), cost_scale=10.0, knee=5.0)
    cost = np.array([0.0, 10.0, 50.0, 50.0 + 1e-9, 500.0, 1e300])
    r = norm.reward(-cost)
    assert r[0] == 0.0 and r[1] == -1.0 and r[2] == pytest.approx(-5.0) and r[3] == pytest.approx(-5.0)
    assert np.all(np.diff(r) <= 0) and np.all(np.isfinite(r))
    exact = ConsensusNormalization.for_env(wrapped(), cost_scale=10.0, knee=None)
    np.testing.assert_array_equal(exact.reward(-cost[:5]), -cost[:5] / 10.0)
    assert isinstance(norm.reward(-3.0), float)


# ----------------------------------------------------------------------------- SuperSuit + PPO


@needs_sb3
def test_supersuit_vec_env_seeding_and_truncation_keys():
    from matbp_envs.integrations.sb3 import make_consensus_vec_env

    v1, _ = make_consensus_vec_env(2, seed=5, network=NET, horizon=6)
    v2, _ = make_consensus_vec_env(2, seed=5, network=NET, horizon=6)
    assert v1.num_envs == 2 * NET.n_agents
    o1, o2 = v1.reset(), v2.reset()  # unseeded resets continue the seeded streams
    np.testing.assert_array_equal(o1, o2)
    actions = np.zeros((v1.num_envs, 1), np.float32)
    for k in range(6):
        _, rewards, dones, infos = v1.step(actions)
        assert dones.all() == (k == 5) and not (dones.any() and k < 5)
    assert all(info["TimeLimit.truncated"] and "terminal_observation" in info for info in infos)
    assert np.all(np.isfinite(rewards))
    v1.close()
    v2.close()


@needs_sb3
def test_ppo_seed_on_the_consensus_vec_env_is_reproducible():
    import torch
    from stable_baselines3 import PPO

    from matbp_envs.integrations.sb3 import make_consensus_vec_env

    def train(seed):
        vec, _ = make_consensus_vec_env(2, network=NET, horizon=6)
        model = PPO("MlpPolicy", vec, seed=seed, n_steps=8, batch_size=16, n_epochs=1, device="cpu")
        model.learn(2 * 8 * vec.num_envs)
        vec.close()
        return [p.detach().clone() for p in model.policy.parameters()]

    a, b, c = train(0), train(0), train(1)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert not all(torch.equal(x, y) for x, y in zip(a, c))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # SB3 warns when it cannot read the wrapped env's render_mode
        vec, _ = make_consensus_vec_env(2, network=NET, horizon=6, render_mode="ansi")
    assert vec.seed(3) == list(range(3, 3 + vec.num_envs)) and vec.seed() == [None] * vec.num_envs
    assert vec.render_mode == "ansi" and vec.get_attr("render_mode", [0, 1]) == ["ansi", "ansi"]
    vec.close()


@needs_sb3
def test_make_consensus_vec_env_takes_a_normalization_or_its_options():
    from matbp_envs.integrations.sb3 import make_consensus_vec_env

    venv, norm = make_consensus_vec_env(1, normalization={"knee": None, "cost_scale": 5.0}, network=NET, horizon=3)
    assert norm.knee is None and norm.cost_scale == 5.0 and norm.state_dim == 1
    venv.close()
    again, same = make_consensus_vec_env(1, normalization=norm, network=NET, horizon=3)
    assert same is norm and again.num_envs == NET.n_agents
    again.close()
    with pytest.raises(TypeError, match="normalization"):
        make_consensus_vec_env(1, normalization="log", network=NET)


@needs_sb3
def test_both_vec_env_factories_take_num_envs_first_and_the_rest_by_keyword():
    import inspect

    from matbp_envs.integrations.sb3 import make_consensus_vec_env, make_scheduling_vec_env

    for factory in (make_scheduling_vec_env, make_consensus_vec_env):
        params = list(inspect.signature(factory).parameters.values())
        assert params[0].name == "num_envs" and params[0].kind is inspect.Parameter.POSITIONAL_OR_KEYWORD
        assert all(p.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.VAR_KEYWORD) for p in params[1:])
        assert [p.name for p in params[1:] if p.name in ("seed", "normalization")] == ["seed", "normalization"]
    with pytest.raises(TypeError):
        make_consensus_vec_env(2, 2, network=NET)  # num_cpus by keyword only
    venv, _ = make_consensus_vec_env(num_envs=3, network=NET, horizon=2)
    assert venv.num_envs == 3 * NET.n_agents  # num_envs copies of the game, one sub-env per agent
    venv.close()


@needs_sb3
def test_supersuit_with_two_worker_processes():
    from matbp_envs.integrations.sb3 import make_consensus_vec_env

    venv, _ = make_consensus_vec_env(num_envs=2, num_cpus=2, seed=0, network=NET, horizon=4)
    try:
        obs = venv.reset()
        assert obs.shape == (2 * NET.n_agents, 3 + NET.n_types)
        obs, rewards, dones, infos = venv.step(np.zeros((venv.num_envs, 1), np.float32))
        assert rewards.shape == (venv.num_envs,) and "cost" in infos[0]
    finally:
        venv.close()


def _train_tiny(tmp_path_factory, network=NET, horizon=HORIZON, steps=256):
    from stable_baselines3 import PPO

    from matbp_envs.integrations.artifacts import write_artifact
    from matbp_envs.integrations.sb3 import make_consensus_vec_env

    venv, norm = make_consensus_vec_env(2, seed=0, network=network, horizon=horizon)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=8,
        batch_size=64,
        n_epochs=2,
        device="cpu",
        policy_kwargs={"net_arch": [16, 16], "log_std_init": -2.0},
    )
    model.learn(total_timesteps=steps)
    venv.close()
    path = tmp_path_factory.mktemp("consensus_sb3") / "tiny.zip"
    model.save(path)
    base = consensus_v0.parallel_env(network=network, horizon=horizon)
    write_artifact(
        path,
        "consensus",
        network,
        {"horizon": horizon, "max_age": base.max_age, "z_max": base.z_max, "u_max": base.u_max, "scheduler": "matbp"},
        norm,
    )
    return path, model


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    if any(importlib.util.find_spec(m) is None for m in ("stable_baselines3", "supersuit", "torch")):
        pytest.skip("needs the train extra")
    return _train_tiny(tmp_path_factory)


@needs_sb3
def test_ppo_parameter_sharing_trains(tiny_model):
    path, model = tiny_model
    assert model.num_timesteps >= 256
    assert model.observation_space.shape == (3 + NET.n_types,) and model.action_space.shape == (1,)
    assert path.is_file() and path.with_suffix(".json").is_file()


# ----------------------------------------------------------------------------- the loader


def _step_env_with_policy(model, seed, horizon=HORIZON):
    """Cost per agent and slot (overall and per type) of the wrapped env driven by the policy."""
    env = wrapped(horizon=horizon)
    obs, _ = env.reset(seed=seed)
    total = np.zeros(NET.n_agents)
    while env.agents:
        agents = env.agents
        actions, _ = model.predict(np.stack([obs[a] for a in agents]), deterministic=True)
        obs, _, _, _, infos = env.step(dict(zip(agents, actions)))
        total += np.array([infos[a]["cost"] for a in agents])
    per_agent = total / horizon
    by_type = [per_agent[NET.type_index == t].mean() for t in range(NET.n_types)]
    return per_agent.mean(), np.array(by_type), env.unwrapped.core_state


@needs_sb3
def test_loaded_controller_equals_stepping_the_env(tiny_model):
    from matbp_envs.evaluation.harness import simulate_consensus
    from matbp_envs.integrations.sb3_controller import load_sb3_controller

    path, model = tiny_model
    controller = load_sb3_controller(path, NET, HORIZON)
    assert controller.name == f"sb3:{path}"
    for seed in (0, 7):
        runs = simulate_consensus(NET, "matbp", controller, [seed], HORIZON)
        cost, by_type, _ = _step_env_with_policy(model, seed)
        # one run: the same observation batch (N rows) reaches the network -> the same trajectory;
        # the sums differ only in their order (per slot vs per agent)
        assert runs.mean_cost[0] == pytest.approx(cost, rel=1e-12)
        np.testing.assert_allclose(runs.mean_cost_by_type[0], by_type, rtol=1e-12)
    # R runs batched: R x N rows in one forward pass (float32 round-off may differ in the last bit)
    batched = simulate_consensus(NET, "matbp", controller, [0, 7, 11], HORIZON)
    single = [simulate_consensus(NET, "matbp", controller, [s], HORIZON).mean_cost[0] for s in (0, 7, 11)]
    np.testing.assert_allclose(batched.mean_cost, single, rtol=1e-5)


@needs_sb3
def test_loaded_controller_in_evaluate_consensus(tiny_model):
    """What `matbp evaluate --env consensus --controller sb3:PATH` runs (burn-in: k beyond the horizon)."""
    from matbp_envs.evaluation.harness import evaluate_consensus
    from matbp_envs.integrations.sb3_controller import load_sb3_controller

    path, _ = tiny_model
    controller = load_sb3_controller(str(path), NET, 35)
    result = evaluate_consensus(NET, "matbp", controller, [0, 1], horizon=30, burn_in=5)
    assert result.controller == f"sb3:{path}" and result.cost.n_runs == 2
    assert np.isfinite(result.cost.mean) and result.cost.mean > 0
    by_name = evaluate_consensus(NET, "matbp", f"sb3:{path}", [0, 1], horizon=30, burn_in=5)
    assert by_name.controller == result.controller
    np.testing.assert_array_equal(by_name.run_costs, result.run_costs)


@needs_sb3
def test_make_controller_resolves_sb3_names(tiny_model):
    from matbp_envs.integrations.sb3_controller import SB3Controller, load_sb3_controller
    from matbp_envs.policies.controllers import make_controller
    from matbp_envs.policies.schedulers import make_scheduler

    path, model = tiny_model
    controller = make_controller(f"sb3:{path}", NET, 40)
    assert isinstance(controller, SB3Controller) and controller.name == f"sb3:{path}"
    assert controller.horizon == 40
    direct = load_sb3_controller(path, NET, 40)
    rng = np.random.default_rng(5)
    z = rng.normal(0.0, 20.0, (3, NET.n_agents, 1))
    age = rng.integers(0, 30, (3, NET.n_agents))
    np.testing.assert_array_equal(controller.control(z, age, 7), direct.control(z, age, 7))
    # the policy itself, row by row, on the observations the loader builds
    actions, _ = model.predict(controller.observation(z, age, 7).reshape(3 * NET.n_agents, -1), deterministic=True)
    scale = np.asarray(controller.normalization.action_scale)[0]
    np.testing.assert_allclose(controller.control(z, age, 7).reshape(-1), np.clip(actions.reshape(-1), -1, 1) * scale)
    with pytest.raises(ValueError, match="is a consensus controller.*--controller sb3:"):
        make_scheduler(f"sb3:{path}", NET)
    with pytest.raises(ValueError, match="names no model"):
        make_controller("sb3:", NET, 10)
    with pytest.raises(ValueError, match="no SB3 model"):
        make_controller(f"sb3:{path.parent / 'missing.zip'}", NET, 10)


@needs_sb3
def test_cli_evaluates_an_sb3_controller(tiny_model, capsys):
    from matbp_envs import cli
    from matbp_envs.evaluation.harness import evaluate_consensus

    path, _ = tiny_model
    assert (
        cli.main(
            [
                "evaluate",
                "--env",
                "consensus",
                "--n-agents",
                "12",
                "--capacity-ratio",
                "0.25",
                "--controller",
                f"sb3:{path}",
                "--runs",
                "2",
                "--horizon",
                "20",
                "--burn-in",
                "3",
                "--json",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)["results"][0]
    expected = evaluate_consensus(NET, "matbp", f"sb3:{path}", [0, 1], horizon=20, burn_in=3)
    assert out["controller"] == f"sb3:{path}" and out["mean_cost"] == expected.cost.mean
    assert (
        cli.main(
            [
                "evaluate",
                "--n-agents",
                "12",
                "--capacity-ratio",
                "0.25",
                "--policies",
                f"sb3:{path}",
                "--seeds",
                "2",
                "--horizon",
                "5",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert "is a consensus controller" in err and "--controller sb3:" in err and len(err.splitlines()) == 1


@needs_sb3
def test_loader_observation_matches_the_wrapped_env(tiny_model):
    from matbp_envs.integrations.sb3_controller import load_sb3_controller

    path, _ = tiny_model
    controller = load_sb3_controller(path)  # the training network and horizon from the sidecar
    env = wrapped()
    obs, _ = env.reset(seed=2)
    for k in range(5):
        s = env.unwrapped.core_state
        got = controller.observation(s.Z, s.age, s.k)[0]
        np.testing.assert_array_equal(got, np.stack([obs[a] for a in env.agents]))
        obs, *_ = env.step({a: np.full(1, 0.3 * (-1) ** k, np.float32) for a in env.agents})


@needs_sb3
def test_loader_errors_and_warnings(tiny_model, tmp_path):
    from matbp_envs.integrations.sb3_controller import load_sb3_controller

    path, _ = tiny_model
    with pytest.raises(ValueError, match="no SB3 model"):
        load_sb3_controller(tmp_path / "missing.zip")
    # the per-agent observation does not depend on N, C or p: any of them is accepted silently
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        bigger = load_sb3_controller(path, make_network(n_agents=20, capacity_ratio=0.5, erasure_prob=0.3))
    z, age = np.random.default_rng(0).normal(size=(2, 20, 1)), np.arange(40).reshape(2, 20) % 7
    u = bigger.control(z, age, 3)
    expected, _ = bigger.model.predict(bigger.observation(z, age, 3).reshape(40, -1), deterministic=True)
    assert u.shape == (2, 20, 1)
    np.testing.assert_array_equal(
        u,
        np.clip(
            bigger.normalization.action(expected.reshape(2, 20, 1), bigger.type_index), -bigger.u_max, bigger.u_max
        ),
    )
    with pytest.raises(ValueError, match="3 types"):
        load_sb3_controller(path, make_network(n_agents=12, agent_types=[AgentType(A=0.5)]))
    with pytest.warns(UserWarning, match="other agent types"):
        load_sb3_controller(
            path, make_network(n_agents=12, agent_types=[AgentType(A=a, share=1 / 3) for a in (0.5, 1.0, 1.1)])
        )
    alone = tmp_path / "alone.zip"
    alone.write_bytes(path.read_bytes())
    with pytest.raises(ValueError, match="no sidecar"):
        load_sb3_controller(alone)
    alone.with_suffix(".json").write_text(json.dumps({"format": "matbp-sb3-consensus/1"}))
    with pytest.raises(ValueError, match="format"):
        load_sb3_controller(alone)


# ----------------------------------------------------------------------------- train/consensus_ppo.py


@needs_sb3
def test_train_script_end_to_end(tmp_path, run_script):
    out = tmp_path / "model"
    proc = run_script(
        "train/consensus_ppo.py",
        "--n-agents",
        "12",
        "--capacity-ratio",
        "0.25",
        "--horizon",
        "16",
        "--total-timesteps",
        "384",
        "--num-envs",
        "2",
        "--n-steps",
        "8",
        "--net-arch",
        "16",
        "--eval-seeds",
        "2",
        "--no-progress",
        "--out",
        str(out),
        "--checkpoint-dir",
        str(tmp_path / "ckpt"),
        "--checkpoint-freq",
        "192",
    )
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    assert "note: --n-steps 8 < --horizon 16: each update sees part of an episode" in text.splitlines()
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["format"] == "matbp-sb3/1" and meta["problem"] == "consensus"
    assert meta["env"]["horizon"] == 16
    assert meta["normalization"]["action_scale"] == [100.0]
    results = meta["evaluation"]["results"]
    assert [r["controller"] for r in results] == ["ppo", "mfe", "zero"]
    assert meta["evaluation"]["seeds"] == [10_000, 10_001]
    # the references' runs are the harness' runs of the same seeds
    from matbp_envs.evaluation.harness import simulate_consensus

    net = make_network(n_agents=12, capacity_ratio=0.25, erasure_prob=0.2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for r in results[1:]:
            runs = simulate_consensus(net, "matbp", r["controller"], [10_000, 10_001], 16)
            np.testing.assert_allclose(r["per_run"], runs.mean_cost, rtol=1e-12)
    # the printed table: means, 95% t half-widths, gaps to the MFE controller and their paired
    # half-widths, recomputed from the per-run costs (printed to .6g, .4g and 2 decimals)
    rows = re.findall(r"^\s*(ppo|mfe|zero)\s+(\S+)\s+(\S+)\s+(\S+)%\s+(\S+)\s*$", text, re.M)
    assert [r[0] for r in rows] == ["ppo", "mfe", "zero"]
    mfe = np.array(results[1]["per_run"])
    t975 = scipy.stats.t.ppf(0.975, 1)
    for (name, mean, ci, gap, gap_ci), r in zip(rows, results):
        x = np.array(r["per_run"])
        assert float(mean) == pytest.approx(x.mean(), rel=5e-6)
        assert float(ci) == pytest.approx(t975 * x.std(ddof=1) / np.sqrt(2), rel=5e-4)
        d = 100 * (x - mfe) / mfe.mean()
        # 2 decimals below 1e6 %, else 3 (gap) and 2 (its half-width) significant digits
        for printed, value, digits in ((gap, d.mean(), 5e-3), (gap_ci, t975 * d.std(ddof=1) / np.sqrt(2), 5e-2)):
            assert float(printed) == (
                pytest.approx(value, abs=5.1e-3) if abs(value) < 1e6 else pytest.approx(value, rel=digits)
            )
    # the closing line: the policy's gap to the MFE controller, the zero controller's beside it
    line = re.search(r"^gap to MFE: ppo (\S+)% \+- (\S+)% \(zero (\S+)% on the same seeds\)$", text, re.M)
    assert line, text
    assert float(line.group(1)) == pytest.approx(float(rows[0][3]), rel=5e-3, abs=5.1e-3)
    assert float(line.group(2)) == pytest.approx(float(rows[0][4]), rel=5e-2, abs=5.1e-3)
    assert float(line.group(3)) == pytest.approx(float(rows[2][3]), rel=5e-3, abs=5.1e-3)
    assert not re.search(r"target|issue|\bmet\b|missed", text)
    assert sorted(p.name for p in (tmp_path / "ckpt").glob("*.zip"))  # checkpoints written
    from matbp_envs.integrations.sb3_controller import load_sb3_controller

    assert load_sb3_controller(out.with_suffix(".zip"), horizon=40).horizon == 40


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--capacity", "3", "--capacity-ratio", "0.5"], "not both"),
        (["--erasure", "1.0"], "erasure"),
        (["--action-scale", "1,2"], "one value or one per type"),
        (["--action-scale", "-1"], "positive"),
        (["--num-cpus", "3", "--num-envs", "2"], "exceeds"),
        (["--batch-size", "100000", "--n-agents", "10", "--n-steps", "8", "--num-envs", "1"], "exceeds"),
        (["--total-timesteps", "0"], ">= 1"),
    ],
)
def test_train_script_argument_errors(argv, match, run_script):
    proc = run_script("train/consensus_ppo.py", *argv)
    assert proc.returncode == 2 and proc.stdout == ""
    err = proc.stderr.strip()
    assert match in err and len(err.splitlines()) == 1, err


@needs_sb3
def test_train_script_starts_from_a_model_of_another_n(tmp_path, run_script):
    from stable_baselines3 import PPO

    tiny = ["--capacity-ratio", "0.25", "--horizon", "8", "--num-envs", "1", "--n-steps", "8", "--net-arch", "16"]
    tiny += ["--eval-seeds", "0", "--no-progress"]
    first = run_script(
        "train/consensus_ppo.py", "--n-agents", "6", "--total-timesteps", "96", *tiny, "--out", str(tmp_path / "a")
    )
    assert first.returncode == 0, first.stderr
    assert "note:" not in first.stdout  # rollouts of whole episodes (--n-steps = --horizon)
    # a learning rate of 1e-12 keeps the copied weights (Adam moves a weight by about the rate)
    again = ["--n-agents", "10", "--total-timesteps", "160", "--learning-rate", "1e-12", "--lr-schedule", "constant"]
    proc = run_script(
        "train/consensus_ppo.py", *again, *tiny, "--init", str(tmp_path / "a.zip"), "--out", str(tmp_path / "b")
    )
    assert proc.returncode == 0, proc.stderr
    a = PPO.load(tmp_path / "a.zip", device="cpu").policy.state_dict()
    b = PPO.load(tmp_path / "b.zip", device="cpu").policy.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(b[k].numpy(), a[k].numpy(), rtol=0, atol=1e-8, err_msg=k)
    for extra, message in (
        (["--z-scale", "5"], "normalisation differs"),
        (["--net-arch", "8"], "network sizes differ"),
    ):
        flags = [*tiny, *extra] if extra[0] != "--net-arch" else [*tiny[:-5], *extra, *tiny[-3:]]
        bad = run_script(
            "train/consensus_ppo.py", *again, *flags, "--init", str(tmp_path / "a.zip"), "--out", str(tmp_path / "c")
        )
        assert bad.returncode != 0 and message in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
