"""Saved-model artifacts (matbp_envs.integrations.artifacts): one format for both problems."""

from __future__ import annotations

import json

import numpy as np
import pytest
from two_d_types import two_d_types

from matbp_envs.envs import consensus_v0
from matbp_envs.envs.consensus_wrappers import ConsensusNormalization, NormalizeConsensus
from matbp_envs.envs.scheduling_v0 import SchedulingEnv
from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
from matbp_envs.envs.scheduling_wrappers import NormalizeScheduling, NormalizeSchedulingVector, SchedulingNormalization
from matbp_envs.integrations.artifacts import (
    ARTIFACT_FORMAT,
    make_env_from_artifact,
    network_from_dict,
    read_artifact,
    sidecar_path,
    write_artifact,
)
from matbp_envs.model import make_network

TYPE_FIELDS = ("A", "B", "C_W", "Q", "R", "x0_mean", "x0_cov")


def vector_network():
    """Two 2-dimensional types with unequal shares: every field of the network is non-trivial."""
    v1, v2 = two_d_types()
    return make_network(
        n_agents=10, capacity=3, erasure_prob=0.35, agent_types=(v1.replace(share=0.6), v2.replace(share=0.4))
    )


def assert_same_network(got, expected):
    assert got.counts == expected.counts and got.capacity == expected.capacity
    assert got.erasure_prob == expected.erasure_prob
    assert [t.name for t in got.types] == [t.name for t in expected.types]
    for tg, te in zip(got.types, expected.types):
        for f in TYPE_FIELDS:
            np.testing.assert_array_equal(getattr(tg, f), getattr(te, f), err_msg=f)


def scheduling_artifact(tmp_path, network=None, name="policy"):
    network = vector_network() if network is None else network
    env = SchedulingEnv(network=network, horizon=40)
    norm = SchedulingNormalization.for_env(env, age_mode="linear", reward_mode="log", knee=None)
    path = tmp_path / f"{name}.zip"
    write_artifact(
        path,
        "scheduling",
        network,
        {"horizon": 40, "max_age": env.max_age},
        norm,
        training={"num_timesteps": 128},
        evaluation={"seeds": [1, 2]},
    )
    return path, network, env, norm


def consensus_artifact(tmp_path, network=None, name="controller"):
    network = vector_network() if network is None else network
    env = consensus_v0.parallel_env(network=network, horizon=30, scheduler="whittle", z_max=50.0)
    norm = ConsensusNormalization.for_env(
        env, action_scale=(20.0, 40.0), z_clip=None, time_mode="horizon", reward_mode="log", cost_scale=7.0
    )
    config = {
        "horizon": 30,
        "max_age": env.max_age,
        "z_max": env.z_max,
        "u_max": env.u_max,
        "scheduler": "whittle",
        "z_prior": "mean",
    }
    path = tmp_path / f"{name}.zip"
    write_artifact(path, "consensus", network, config, norm, training={"num_timesteps": 64})
    return path, network, config, norm


def test_scheduling_round_trip(tmp_path):
    path, network, env, norm = scheduling_artifact(tmp_path)
    assert sidecar_path(path) == tmp_path / "policy.json" == sidecar_path(tmp_path / "policy")
    meta = read_artifact(path, "scheduling")
    assert meta == read_artifact(tmp_path / "policy")  # with or without .zip, with or without problem
    assert meta["format"] == ARTIFACT_FORMAT and meta["problem"] == "scheduling"
    assert meta["env_id"] == "matbp/Scheduling-v0" and meta["algorithm"] == "PPO"
    assert meta["env"] == {"horizon": 40, "max_age": env.max_age}
    assert meta["training"] == {"num_timesteps": 128} and meta["evaluation"] == {"seeds": [1, 2]}
    assert "numpy" in meta["versions"] and "gymnasium" in meta["versions"]
    assert_same_network(network_from_dict(meta["network"]), network)
    assert SchedulingNormalization.from_dict(meta["normalization"]) == norm
    rebuilt = make_env_from_artifact(path)
    assert isinstance(rebuilt, NormalizeScheduling) and rebuilt.normalization == norm
    assert rebuilt.unwrapped.horizon == 40 and rebuilt.unwrapped.max_age == env.max_age
    vec = make_env_from_artifact(path, num_envs=3, horizon=7)
    assert isinstance(vec, NormalizeSchedulingVector) and vec.num_envs == 3
    assert isinstance(vec.unwrapped, SchedulingVectorEnv) and vec.unwrapped.horizon == 7
    # the rebuilt env steps as the original one behind the same normalisation
    ref = NormalizeScheduling(SchedulingEnv(network=network, horizon=40), norm)
    a, b = rebuilt.reset(seed=4)[0], ref.reset(seed=4)[0]
    action = np.linspace(-1, 1, network.n_agents, dtype=np.float32)
    for _ in range(5):
        np.testing.assert_array_equal(a, b)
        (a, ra, *_), (b, rb, *_) = rebuilt.step(action), ref.step(action)
        assert ra == rb


def test_scheduling_round_trip_without_normalization(tmp_path):
    network = make_network(n_agents=6, capacity=2)
    write_artifact(tmp_path / "raw", "scheduling", network, {"horizon": 10, "max_age": 50}, None)
    meta = read_artifact(tmp_path / "raw.zip", "scheduling")
    assert meta["normalization"] is None and "training" not in meta and "evaluation" not in meta
    env = make_env_from_artifact(tmp_path / "raw")
    assert isinstance(env, SchedulingEnv) and env.max_age == 50


def test_consensus_round_trip(tmp_path):
    path, network, config, norm = consensus_artifact(tmp_path)
    meta = read_artifact(path, "consensus")
    assert meta["format"] == ARTIFACT_FORMAT and meta["problem"] == "consensus"
    assert meta["env_id"] == "consensus_v0" and meta["env"] == config
    assert meta["training"] == {"num_timesteps": 64} and "evaluation" not in meta
    assert_same_network(network_from_dict(meta["network"]), network)
    again = ConsensusNormalization.from_dict(meta["normalization"])
    assert again == norm and again.action_scale == (20.0, 40.0) and again.z_clip is None
    env = make_env_from_artifact(path)
    assert isinstance(env, NormalizeConsensus) and env.normalization == norm
    base = env.unwrapped
    assert (base.horizon, base.max_age, base.z_max, base.u_max) == (30, config["max_age"], 50.0, config["u_max"])
    assert base.scheduler.name == "whittle"
    assert make_env_from_artifact(path, horizon=12).unwrapped.horizon == 12
    with pytest.raises(ValueError, match="num_envs"):
        make_env_from_artifact(path, num_envs=2)


@pytest.mark.parametrize(
    "written, asked, what, hint",
    [
        ("scheduling", "consensus", "is a scheduling policy", "use --policies sb3:"),
        ("consensus", "scheduling", "is a consensus controller", "use --env consensus --controller sb3:"),
    ],
)
def test_wrong_problem_says_so_in_one_line(tmp_path, written, asked, what, hint):
    make = scheduling_artifact if written == "scheduling" else consensus_artifact
    path = make(tmp_path)[0]
    with pytest.raises(ValueError) as exc:
        read_artifact(path, asked)
    message = str(exc.value)
    assert what in message and hint + str(path) in message and "\n" not in message


def test_wrong_problem_through_the_loaders(tmp_path):
    """The loaders read the artifact before they need stable-baselines3 (the zip is never opened)."""
    from matbp_envs.integrations.sb3_controller import load_sb3_controller
    from matbp_envs.integrations.sb3_scheduler import load_sb3_scheduler

    sched, network, _, _ = scheduling_artifact(tmp_path)
    cons = consensus_artifact(tmp_path)[0]
    sched.write_bytes(b"not read")
    cons.write_bytes(b"not read")
    with pytest.raises(ValueError, match=f"is a scheduling policy.*--policies sb3:{sched}"):
        load_sb3_controller(sched, network, 10)
    with pytest.raises(ValueError, match=f"is a consensus controller.*--controller sb3:{cons}"):
        load_sb3_scheduler(cons, network)


def test_write_artifact_rejects_bad_input(tmp_path):
    network = make_network(n_agents=6, capacity=2)
    norm = SchedulingNormalization(max_age=50)
    with pytest.raises(ValueError, match="problem must be one of"):
        write_artifact(tmp_path / "m", "routing", network, {"horizon": 1, "max_age": 50}, norm)
    with pytest.raises(ValueError, match=r"lacks \['max_age'\]"):
        write_artifact(tmp_path / "m", "scheduling", network, {"horizon": 1}, norm)
    with pytest.raises(ValueError, match=r"lacks \['z_max', 'u_max'\]"):
        write_artifact(tmp_path / "m", "consensus", network, {"horizon": 1, "max_age": 50}, norm)
    config = {"horizon": 1, "max_age": 50, "z_max": 1.0, "u_max": 1.0}
    with pytest.raises(TypeError, match="ConsensusNormalization"):
        write_artifact(tmp_path / "m", "consensus", network, config, norm)
    with pytest.raises(TypeError, match="ConsensusNormalization"):
        write_artifact(tmp_path / "m", "consensus", network, config, None)
    with pytest.raises(TypeError, match="network"):
        write_artifact(tmp_path / "m", "scheduling", "net", {"horizon": 1, "max_age": 50}, norm)
    assert not list(tmp_path.iterdir())  # nothing written


def test_read_artifact_rejects_bad_files(tmp_path):
    path = scheduling_artifact(tmp_path)[0]
    with pytest.raises(ValueError, match="problem must be one of"):
        read_artifact(path, "routing")
    with pytest.raises(ValueError, match="no sidecar"):
        read_artifact(tmp_path / "missing.zip")
    side = sidecar_path(path)
    meta = json.loads(side.read_text())
    for change, match in [
        ({"format": "matbp-sb3-scheduling/1"}, "format"),
        ({"problem": "routing"}, "problem"),
        ({"problem": None}, "problem"),
    ]:
        side.write_text(json.dumps({**meta, **change}))
        with pytest.raises(ValueError, match=match):
            read_artifact(path)
    side.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_artifact(path)
    side.write_text("[1, 2]")
    with pytest.raises(ValueError, match="holds a list, not an object"):
        read_artifact(path)
