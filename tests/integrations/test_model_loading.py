"""Loading saved models (``sb3:PATH``): a damaged, edited or mismatched artifact is a one-line
``ValueError`` naming the file, and in the CLI one line on stderr with exit status 2.

Tiny PPO models of both problems are trained once (module fixtures); every case works on a copy.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import io
import json
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from matbp_envs.envs import consensus_v0
from matbp_envs.envs.consensus_wrappers import ConsensusNormalization
from matbp_envs.envs.scheduling_v0 import SchedulingEnv
from matbp_envs.envs.scheduling_wrappers import SchedulingNormalization
from matbp_envs.integrations.artifacts import PROBLEMS as ARTIFACT_PROBLEMS
from matbp_envs.integrations.artifacts import SIDECAR_KEYS, fingerprint, read_artifact, sidecar_path, write_artifact
from matbp_envs.model import make_network

ROOT = Path(__file__).resolve().parents[2]
SCHED_NET = make_network(n_agents=10, capacity_ratio=0.25, erasure_prob=0.2)
CONS_NET = make_network(n_agents=12, capacity_ratio=0.25, erasure_prob=0.2)
CONS_HORIZON = 24
PROBLEMS = ("scheduling", "consensus")
HAS_SB3 = all(importlib.util.find_spec(m) is not None for m in ("stable_baselines3", "supersuit", "torch"))
needs_sb3 = pytest.mark.skipif(
    not HAS_SB3, reason="needs the train extra: pip install torch==2.13.0 && pip install 'matbp-envs[train]'"
)


# -- artifacts ------------------------------------------------------------------------------------


def scheduling_config(horizon=30):
    return {"horizon": horizon, "max_age": SchedulingEnv(network=SCHED_NET).max_age}


def consensus_config():
    base = consensus_v0.parallel_env(network=CONS_NET, horizon=CONS_HORIZON)
    return {
        "horizon": CONS_HORIZON,
        "max_age": base.max_age,
        "z_max": base.z_max,
        "u_max": base.u_max,
        "scheduler": "matbp",
    }


@pytest.fixture(scope="module")
def sidecars(tmp_path_factory):
    """Valid sidecars of both problems, without a model: {problem: zip path}."""
    root = tmp_path_factory.mktemp("sidecars")
    sched_env = SchedulingEnv(network=SCHED_NET)
    write_artifact(
        root / "sched", "scheduling", SCHED_NET, scheduling_config(), SchedulingNormalization.for_env(sched_env)
    )
    cons_env = consensus_v0.parallel_env(network=CONS_NET, horizon=CONS_HORIZON)
    write_artifact(root / "cons", "consensus", CONS_NET, consensus_config(), ConsensusNormalization.for_env(cons_env))
    return {"scheduling": root / "sched.zip", "consensus": root / "cons.zip"}


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Tiny PPO models of both problems with their sidecars, trained once: {problem: zip path}."""
    if not HAS_SB3:
        pytest.skip("needs the train extra")
    import torch
    from stable_baselines3 import PPO

    from matbp_envs.integrations.sb3 import make_consensus_vec_env, make_scheduling_vec_env

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("models")
    venv, norm = make_scheduling_vec_env(num_envs=2, seed=3, network=SCHED_NET, horizon=30)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=64,
        batch_size=64,
        n_epochs=2,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [16, 16]},
    )
    model.learn(128)
    model.save(root / "sched.zip")
    write_artifact(root / "sched.zip", "scheduling", SCHED_NET, scheduling_config(), norm)
    venv, norm = make_consensus_vec_env(2, seed=0, network=CONS_NET, horizon=CONS_HORIZON)
    model = PPO(
        "MlpPolicy", venv, n_steps=8, batch_size=64, n_epochs=2, device="cpu", policy_kwargs={"net_arch": [16, 16]}
    )
    model.learn(192)
    venv.close()
    model.save(root / "cons.zip")
    write_artifact(root / "cons.zip", "consensus", CONS_NET, consensus_config(), norm)
    return {"scheduling": root / "sched.zip", "consensus": root / "cons.zip"}


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    """A directory for the damaged copies (module-scoped, so hypothesis examples can share it)."""
    return tmp_path_factory.mktemp("cases")


def load(problem: str, path):
    from matbp_envs.integrations.sb3_controller import load_sb3_controller
    from matbp_envs.integrations.sb3_scheduler import load_sb3_scheduler

    return load_sb3_scheduler(path) if problem == "scheduling" else load_sb3_controller(path)


def actions(problem: str, loaded) -> np.ndarray:
    """The loaded policy's actions on fixed inputs (to compare two loads)."""
    rng = np.random.default_rng(0)
    if problem == "scheduling":
        return loaded.scores(rng.integers(0, 40, (3, SCHED_NET.n_agents)))
    z = rng.normal(0.0, 20.0, (3, CONS_NET.n_agents, 1))
    return loaded.control(z, rng.integers(0, 30, (3, CONS_NET.n_agents)), 5)


def copy_artifact(src: Path, dst: Path, zip_bytes: bytes | None = None) -> Path:
    """``src``'s zip (or ``zip_bytes``) and sidecar copied to ``dst`` (a .zip path)."""
    dst.write_bytes(src.read_bytes() if zip_bytes is None else zip_bytes)
    sidecar_path(dst).write_text(sidecar_path(src).read_text())
    return dst


def write_sidecar(path: Path, data, refingerprint: bool = False) -> None:
    """Write ``data`` as the sidecar of ``path``; ``refingerprint``: as a writer that records the
    fingerprint of what it writes (the edit then is deliberate, not an accident)."""
    if refingerprint:
        data["fingerprint"] = fingerprint(data)
    sidecar_path(path).write_text(json.dumps(data))


def one_line_error(call, *fragments: str) -> str:
    with pytest.raises(ValueError) as exc:
        call()
    message = str(exc.value)
    assert "\n" not in message, message
    for fragment in fragments:
        assert fragment in message, message
    return message


def rewrite_member(raw: bytes, name: str, content: bytes | None) -> bytes:
    """The zip ``raw`` with member ``name`` replaced by ``content`` (None: left out), CRCs valid."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(raw)) as src, zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            if info.filename != name:
                dst.writestr(info, src.read(info))
            elif content is not None:
                dst.writestr(info, content)
    return out.getvalue()


def member_offset(raw: bytes, name: str) -> tuple[int, int]:
    """(offset, size) of member ``name``'s stored bytes in the zip ``raw``."""
    with zipfile.ZipFile(io.BytesIO(raw)) as archive:
        info = archive.getinfo(name)
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26 : info.header_offset + 30])
    return info.header_offset + 30 + name_len + extra_len, info.compress_size


# -- the cases: (id, how the sidecar or zip is changed, what the error says) ---------------------


def drop(*keys):
    def change(data):
        entry = data
        for k in keys[:-1]:
            entry = entry[k]
        del entry[keys[-1]]
        return data

    return change


def put(keys, value):
    keys = (keys,) if isinstance(keys, str) else keys

    def change(data):
        entry = data
        for k in keys[:-1]:
            entry = entry[k]
        entry[keys[-1]] = value
        return data

    return change


# (id, change of the parsed sidecar, refingerprint, fragments of the error); the sidecar is named.
SIDECAR_CASES = [
    ("no network", drop("network"), False, "lacks the key 'network'"),
    ("no env", drop("env"), False, "lacks the key 'env'"),
    ("no env.max_age", drop("env", "max_age"), False, "env lacks the key 'max_age'"),
    ("no normalization.max_age", drop("normalization", "max_age"), False, "normalization lacks the key 'max_age'"),
    ("no fingerprint", drop("fingerprint"), False, "lacks the key 'fingerprint'"),
    ("a JSON list", lambda d: [d], False, "holds a list, not an object"),
    ("a JSON string", lambda d: "PPO", False, "holds a string, not an object"),
    ("DQN", put("algorithm", "DQN"), False, "names the algorithm 'DQN'; the loaders take A2C, DDPG, PPO"),
    ("__class__", put("algorithm", "__class__"), False, "names the algorithm '__class__'"),
    ("lower-case ppo", put("algorithm", "ppo"), False, "names the algorithm 'ppo'"),
    ("algorithm null", put("algorithm", None), False, "names the algorithm None"),
    ("SAC written over PPO", put("algorithm", "SAC"), False, "'algorithm' no longer matches the fingerprint"),
    ("another env id", put("env_id", "CartPole-v1"), False, "has env_id 'CartPole-v1'"),
    (
        "edited age_mode",
        put(("normalization", "age_mode"), "linear"),
        False,
        "'normalization' no longer matches the fingerprint",
    ),
    (
        "edited normalization.max_age",
        put(("normalization", "max_age"), 50),
        False,
        "'normalization' no longer matches the fingerprint",
    ),
    ("edited env.max_age", put(("env", "max_age"), 60), False, "'env' no longer matches the fingerprint"),
    ("edited capacity", put(("network", "capacity"), 4), False, "'network' no longer matches the fingerprint"),
    ("fingerprint a string", put("fingerprint", "0" * 64), False, "fingerprint must be an object"),
    # fingerprinted anew: values checked all the same
    ("env.max_age 0", put(("env", "max_age"), 0), True, "env.max_age must be >= 1, got 0"),
    ("age_mode cubic", put(("normalization", "age_mode"), "cubic"), True, "normalization: age_mode must be one of"),
    ("capacity 0", put(("network", "capacity"), 0), True, "network: capacity must satisfy"),
]
CONSENSUS_SIDECAR_CASES = [
    ("no env.z_max", drop("env", "z_max"), False, "env lacks the key 'z_max'"),
    ("normalization null", put("normalization", None), False, "normalization is null"),
    ("n_types 4", put(("normalization", "n_types"), 4), True, "the normalization is for (n, m, n_types)"),
]
# fingerprinted anew and valid, but not the zip's: the zip is named.
MISMATCH_CASES = {
    "scheduling": [
        ("age_mode none", put(("normalization", "age_mode"), "none"), "observation space has high[0, 0]"),
        ("no normalization", put("normalization", None), "observation space has high[0, 0]"),
        ("another N", put(("network", "counts"), [5, 3, 3]), "observation space has shape (10, 4), expected (11, 4)"),
        ("SAC for a PPO zip", put("algorithm", "SAC"), "holds a ActorCriticPolicy, which SAC"),
    ],
    "consensus": [
        ("z_clip 3", put(("normalization", "z_clip"), 3.0), "observation space has low[0] = -10"),
        ("age_mode none", put(("normalization", "age_mode"), "none"), "observation space has high[1]"),
        ("TD3 for a PPO zip", put("algorithm", "TD3"), "holds a ActorCriticPolicy, which TD3"),
    ],
}


def sidecar_cases(problem):
    cases = SIDECAR_CASES + (CONSENSUS_SIDECAR_CASES if problem == "consensus" else [])
    return [pytest.param(problem, *case[1:], id=f"{problem}-{case[0]}") for case in cases]


def mismatch_cases():
    return [
        pytest.param(problem, change, fragment, id=f"{problem}-{case}")
        for problem, cases in MISMATCH_CASES.items()
        for case, change, fragment in cases
    ]


def nan_weights(problem: str, raw: bytes, other: bytes) -> bytes:
    import torch

    with zipfile.ZipFile(io.BytesIO(raw)) as archive:
        state = torch.load(io.BytesIO(archive.read("policy.pth")), weights_only=True)
    name = next(iter(state))
    state[name] = torch.full_like(state[name], float("nan"))
    buf = io.BytesIO()
    torch.save(state, buf)
    return rewrite_member(raw, "policy.pth", buf.getvalue())


def flipped_weights(problem: str, raw: bytes, other: bytes) -> bytes:
    offset, size = member_offset(raw, "policy.pth")
    out = bytearray(raw)
    out[offset + size // 2] ^= 0xFF
    return bytes(out)


# (id, damaged zip from (problem, zip bytes, the other problem's zip bytes), error fragments)
ZIP_CASES = [
    ("empty", lambda p, raw, other: b"", ("is empty",)),
    ("text", lambda p, raw, other: b"PPO weights\n", ("is not a zip archive",)),
    ("cut to half", lambda p, raw, other: raw[: len(raw) // 2], ()),
    ("last byte cut", lambda p, raw, other: raw[:-1], ("is not a zip archive",)),
    ("no data member", lambda p, raw, other: rewrite_member(raw, "data", None), ("lacks data",)),
    ("no policy.pth", lambda p, raw, other: rewrite_member(raw, "policy.pth", None), ("lacks policy.pth",)),
    ("data not JSON", lambda p, raw, other: rewrite_member(raw, "data", b"{"), ("data entry is not valid JSON",)),
    (
        "garbage weights",
        lambda p, raw, other: rewrite_member(raw, "policy.pth", b"\x80\x04garbage"),
        ("cannot load the PPO model", "corrupt weights?"),
    ),
    (
        "weights of another net",
        lambda p, raw, other: rewrite_member(raw, "policy.pth", zipfile.ZipFile(io.BytesIO(other)).read("policy.pth")),
        ("cannot load the PPO model", "size mismatch"),
    ),
    ("NaN weights", nan_weights, ("weights hold NaN or inf",)),
    ("a flipped byte in the weights", flipped_weights, ("member 'policy.pth' fails the CRC or header check",)),
]


def zip_cases():
    return [
        pytest.param(problem, make, fragments, id=f"{problem}-{case}")
        for problem in PROBLEMS
        for case, make, fragments in ZIP_CASES
    ]


def other(problem: str) -> str:
    return PROBLEMS[1 - PROBLEMS.index(problem)]


def damaged_sidecar(models, scratch, problem, change, refingerprint) -> Path:
    path = copy_artifact(models[problem], scratch / f"{problem}-sidecar.zip")
    write_sidecar(path, change(json.loads(sidecar_path(path).read_text())), refingerprint)
    return path


def damaged_zip(models, scratch, problem, make) -> Path:
    raw = models[problem].read_bytes()
    return copy_artifact(
        models[problem], scratch / f"{problem}-zip.zip", make(problem, raw, models[other(problem)].read_bytes())
    )


# -- the loaders ----------------------------------------------------------------------------------


@needs_sb3
@pytest.mark.parametrize("problem", PROBLEMS)
def test_valid_artifacts_load_and_act_as_the_model(models, problem):
    from stable_baselines3 import PPO

    loaded = load(problem, models[problem])
    model = PPO.load(models[problem], device="cpu")
    if problem == "scheduling":
        age = np.random.default_rng(0).integers(0, 40, (3, SCHED_NET.n_agents))
        expected, _ = model.predict(loaded.observation(age), deterministic=True)
        np.testing.assert_array_equal(actions(problem, loaded), np.clip(expected, -1, 1))
    else:
        rng = np.random.default_rng(0)
        z, age = rng.normal(0.0, 20.0, (3, CONS_NET.n_agents, 1)), rng.integers(0, 30, (3, CONS_NET.n_agents))
        obs = loaded.observation(z, age, 5).reshape(3 * CONS_NET.n_agents, -1)
        expected, _ = model.predict(obs, deterministic=True)
        scale = loaded.normalization.action_scale[0]
        np.testing.assert_allclose(actions(problem, loaded).reshape(-1), np.clip(expected.reshape(-1), -1, 1) * scale)


@needs_sb3
@pytest.mark.parametrize("problem", PROBLEMS)
@pytest.mark.parametrize("algorithm", ["PPO", "TD3"])
def test_a_nan_action_is_a_value_error_naming_the_policy(models, problem, algorithm):
    import torch

    loaded = load(problem, models[problem])
    assert np.isfinite(actions(problem, loaded)).all()
    if algorithm == "TD3":  # a deterministic actor: NaN comes out of predict
        loaded.model = _td3_like(loaded.model)
        net = loaded.model.policy.actor.mu
    else:  # a distribution: torch refuses the NaN mean inside predict
        net = loaded.model.policy.action_net
    with torch.no_grad():  # the output layer gives NaN for every input
        for p in net.parameters():
            p.fill_(float("nan"))
    with pytest.raises(ValueError) as info:
        actions(problem, loaded)
    prefix = f"the trained policy sb3:{models[problem]} "
    if algorithm == "TD3":
        assert str(info.value) == prefix + "produced NaN actions"
    else:
        assert str(info.value).startswith(prefix + "could not act: ValueError: Expected parameter loc")
        assert "\n" not in str(info.value)


def _td3_like(model):
    """A TD3 model of ``model``'s spaces."""
    import gymnasium as gym
    from stable_baselines3 import TD3

    class Spaces(gym.Env):
        observation_space, action_space = model.observation_space, model.action_space

    return TD3("MlpPolicy", Spaces(), device="cpu")


@needs_sb3
def test_the_trained_controller_is_a_core_controller(models):
    from matbp_envs.core.consensus import Controller
    from matbp_envs.integrations.sb3_controller import SB3Controller, load_sb3_controller
    from matbp_envs.integrations.sb3_scheduler import SB3Scheduler
    from matbp_envs.policies.schedulers import Scheduler

    # Controller is a typing.Protocol that is not runtime-checkable: isinstance is not available
    assert Controller in SB3Controller.__mro__ and issubclass(SB3Scheduler, Scheduler)
    for method in ("reset", "control"):
        assert getattr(SB3Controller, method) is not getattr(Controller, method)
    loaded = load_sb3_controller(models["consensus"])
    loaded.reset(3)
    assert loaded.n_runs == 3


@needs_sb3
@pytest.mark.parametrize(
    "horizon, error, message",
    [
        (9.5, TypeError, "horizon must be an integer, got 9.5"),
        (True, TypeError, "horizon must be an integer, got True"),
        ("10", TypeError, "horizon must be an integer, got '10'"),
        (0, ValueError, "horizon must be >= 1, got 0"),
    ],
)
def test_the_controller_horizon_is_a_positive_integer(models, horizon, error, message):
    from matbp_envs.integrations.sb3_controller import load_sb3_controller

    with pytest.raises(error) as info:
        load_sb3_controller(models["consensus"], horizon=horizon)
    assert str(info.value) == message
    assert load_sb3_controller(models["consensus"], horizon=12.0).horizon == 12


@needs_sb3
@pytest.mark.parametrize(
    "problem, change, refingerprint, fragment", sidecar_cases("scheduling") + sidecar_cases("consensus")
)
def test_damaged_sidecar_is_a_one_line_error_naming_it(models, scratch, problem, change, refingerprint, fragment):
    path = damaged_sidecar(models, scratch, problem, change, refingerprint)
    one_line_error(lambda: load(problem, path), f"sidecar {sidecar_path(path)}", fragment)


@needs_sb3
@pytest.mark.parametrize("problem, change, fragment", mismatch_cases())
def test_sidecar_of_another_model_is_refused_naming_the_zip(models, scratch, problem, change, fragment):
    """Consistent sidecars (fingerprinted anew) whose network, normalisation or algorithm is not the
    zip's: the observation space, action space or policy class recorded in the zip says so."""
    path = damaged_sidecar(models, scratch, problem, change, refingerprint=True)
    read_artifact(path, problem)  # the sidecar alone is valid
    one_line_error(lambda: load(problem, path), f"{path}:" if "space" in fragment else f"{path} ", fragment)


@needs_sb3
@pytest.mark.parametrize("problem, make, fragments", zip_cases())
def test_damaged_zip_is_a_one_line_error_naming_it(models, scratch, problem, make, fragments):
    path = damaged_zip(models, scratch, problem, make)
    one_line_error(lambda: load(problem, path), str(path), *fragments)


@needs_sb3
@pytest.mark.parametrize("problem", PROBLEMS)
def test_reformatted_sidecar_still_loads(models, scratch, problem):
    """The fingerprint is over the values: indentation and key order do not count."""
    path = copy_artifact(models[problem], scratch / f"{problem}-reformatted.zip")
    data = json.loads(sidecar_path(path).read_text())
    sidecar_path(path).write_text(json.dumps(dict(reversed(list(data.items()))), indent=7, sort_keys=True))
    np.testing.assert_array_equal(
        actions(problem, load(problem, path)), actions(problem, load(problem, models[problem]))
    )


@needs_sb3
def test_other_supported_algorithm_loads_and_a_mismatched_one_is_refused(scratch):
    """A SAC artifact loads as SAC; the same zip under a sidecar saying PPO is refused."""
    import torch
    from stable_baselines3 import SAC

    from matbp_envs.integrations.sb3 import make_scheduling_vec_env
    from matbp_envs.integrations.sb3_scheduler import load_sb3_scheduler

    torch.set_num_threads(1)
    venv, norm = make_scheduling_vec_env(num_envs=1, seed=0, network=SCHED_NET, horizon=30)
    model = SAC(
        "MlpPolicy",
        venv,
        learning_starts=16,
        batch_size=16,
        buffer_size=64,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [16]},
    )
    model.learn(32)
    path = scratch / "sac.zip"
    model.save(path)
    write_artifact(path, "scheduling", SCHED_NET, scheduling_config(), norm, algorithm="SAC")
    sched = load_sb3_scheduler(path)
    age = np.random.default_rng(2).integers(0, 40, (3, SCHED_NET.n_agents))
    expected, _ = model.predict(sched.observation(age), deterministic=True)
    np.testing.assert_array_equal(sched.scores(age), np.clip(expected, -1, 1))
    write_artifact(path, "scheduling", SCHED_NET, scheduling_config(), norm, algorithm="PPO")
    one_line_error(lambda: load_sb3_scheduler(path), str(path), "holds a SACPolicy, which PPO")


@pytest.mark.parametrize("algorithm", ["DQN", "__class__", "ppo", None, 3])
def test_write_artifact_takes_only_supported_algorithms(tmp_path, algorithm):
    norm = SchedulingNormalization.for_env(SchedulingEnv(network=SCHED_NET))
    one_line_error(
        lambda: write_artifact(tmp_path / "m", "scheduling", SCHED_NET, scheduling_config(), norm, algorithm=algorithm),
        "algorithm must be one of ['A2C', 'DDPG', 'PPO', 'SAC', 'TD3']",
        repr(algorithm),
    )
    assert not list(tmp_path.iterdir())


def test_write_artifact_refuses_a_normalization_of_another_game(tmp_path):
    env = consensus_v0.parallel_env(network=CONS_NET, horizon=5)
    two_types = make_network(n_agents=12, counts=(6, 6), agent_types=CONS_NET.types[:2])
    norm = ConsensusNormalization.for_env(env)  # three types
    config = {"horizon": 5, "max_age": env.max_age, "z_max": env.z_max, "u_max": env.u_max}
    one_line_error(
        lambda: write_artifact(tmp_path / "m", "consensus", two_types, config, norm),
        "the normalization is for (n, m, n_types) = (1, 1, 3), the network has (1, 1, 2)",
    )
    assert not list(tmp_path.iterdir())


def test_unreadable_sidecar_is_a_one_line_error(tmp_path):
    path = tmp_path / "m.zip"
    sidecar_path(path).write_bytes(b"\xff\xfe{}")
    one_line_error(lambda: read_artifact(path), f"sidecar {sidecar_path(path)} cannot be read")
    sidecar_path(path).write_text("[" * 100_000)
    one_line_error(lambda: read_artifact(path), f"sidecar {sidecar_path(path)}")


# -- properties of the sidecar (no model needed) --------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(problem=st.sampled_from(PROBLEMS), removed=st.sets(st.sampled_from(SIDECAR_KEYS), min_size=1))
def test_any_keys_removed_are_named(sidecars, scratch, problem, removed):
    path = copy_artifact(sidecars[problem], scratch / "keys.zip", b"")
    data = json.loads(sidecar_path(path).read_text())
    write_sidecar(path, {k: v for k, v in data.items() if k not in removed})
    message = one_line_error(lambda: read_artifact(path), f"sidecar {sidecar_path(path)}")
    for key in removed:
        assert repr(key) in message, message


def nested_keys(problem):
    norm_cls = SchedulingNormalization if problem == "scheduling" else ConsensusNormalization
    return {
        "env": ARTIFACT_PROBLEMS[problem][1],
        "network": ("types", "counts", "capacity", "erasure_prob"),
        "network.types[1]": ("A", "B", "C_W", "Q", "R", "x0_mean", "x0_cov", "share", "name"),
        "normalization": tuple(f.name for f in dataclasses.fields(norm_cls)),
    }


@settings(max_examples=80, deadline=None)
@given(problem=st.sampled_from(PROBLEMS), data=st.data())
def test_any_nested_keys_removed_are_named(sidecars, scratch, problem, data):
    where = data.draw(st.sampled_from(sorted(nested_keys(problem))), label="entry")
    removed = data.draw(st.sets(st.sampled_from(nested_keys(problem)[where]), min_size=1), label="removed")
    path = copy_artifact(sidecars[problem], scratch / "nested.zip", b"")
    meta = json.loads(sidecar_path(path).read_text())
    entry = meta["network"]["types"][1] if where == "network.types[1]" else meta[where]
    for key in removed:
        del entry[key]
    write_sidecar(path, meta)
    message = one_line_error(lambda: read_artifact(path), f"sidecar {sidecar_path(path)}: {where} lacks")
    for key in removed:
        assert repr(key) in message, message


def leaves(value, path=()):
    """(path, scalar) of every scalar inside a parsed JSON value."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from leaves(v, path + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from leaves(v, path + (i,))
    else:
        yield path, value


JSON_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=False, allow_infinity=False),
    st.text(max_size=6),
)


@settings(max_examples=100, deadline=None)
@given(problem=st.sampled_from(PROBLEMS), entry=st.sampled_from(["network", "env", "normalization"]), data=st.data())
def test_any_edited_value_is_named_by_the_fingerprint(sidecars, scratch, problem, entry, data):
    """Any one value of the network, the env or the normalisation changed (a different JSON text):
    refused, naming the entry, before the value is used."""
    path = copy_artifact(sidecars[problem], scratch / "edited.zip", b"")
    meta = json.loads(sidecar_path(path).read_text())
    where, old = data.draw(st.sampled_from(list(leaves(meta[entry]))), label="leaf")
    new = data.draw(JSON_SCALARS.filter(lambda v: json.dumps(v) != json.dumps(old)), label="new value")
    put((entry,) + where, new)(meta)
    write_sidecar(path, meta)
    one_line_error(
        lambda: read_artifact(path), f"sidecar {sidecar_path(path)}: '{entry}' no longer matches the fingerprint"
    )


@settings(max_examples=30, deadline=None)
@given(problem=st.sampled_from(PROBLEMS), indent=st.sampled_from([None, 0, 1, 4]), sort_keys=st.booleans())
def test_any_layout_of_a_sidecar_reads_the_same(sidecars, scratch, problem, indent, sort_keys):
    path = copy_artifact(sidecars[problem], scratch / "layout.zip", b"")
    meta = read_artifact(path)
    sidecar_path(path).write_text(json.dumps(meta, indent=indent, sort_keys=sort_keys))
    assert read_artifact(path) == meta


# -- properties of the zip ------------------------------------------------------------------------


@needs_sb3
@settings(max_examples=40, deadline=None)
@given(problem=st.sampled_from(PROBLEMS), fraction=st.floats(0.0, 1.0, exclude_max=True))
def test_any_truncation_of_the_zip_is_a_one_line_error(models, scratch, problem, fraction):
    raw = models[problem].read_bytes()
    path = copy_artifact(models[problem], scratch / "cut.zip", raw[: int(fraction * len(raw))])
    one_line_error(lambda: load(problem, path), str(path))


@pytest.fixture(scope="module")
def reference_actions(models):
    return {p: actions(p, load(p, models[p])) for p in PROBLEMS}


def header_positions(raw: bytes) -> list[int]:
    """Offsets of the zip's bookkeeping bytes: local headers, central directory, end record (a
    uniform position would almost always land in a member's data, which the CRC covers)."""
    positions = []
    with zipfile.ZipFile(io.BytesIO(raw)) as archive:
        for info in archive.infolist():
            start = member_offset(raw, info.filename)[0]
            positions += range(info.header_offset, start)
    directory = struct.unpack("<I", raw[-6:-2])[0]  # the end record's offset of the central directory
    return positions + list(range(directory, len(raw)))


@needs_sb3
@settings(max_examples=60, deadline=None)
@given(problem=st.sampled_from(PROBLEMS), data=st.data(), mask=st.integers(1, 255))
def test_any_changed_byte_is_refused_or_harmless(models, scratch, reference_actions, problem, data, mask):
    """One byte of the zip changed: a one-line error naming the zip, or (a byte no reader uses,
    e.g. a timestamp) a model that acts exactly as the original."""
    raw = bytearray(models[problem].read_bytes())
    position = data.draw(
        st.one_of(st.integers(0, len(raw) - 1), st.sampled_from(header_positions(raw))), label="position"
    )
    raw[position] ^= mask
    path = copy_artifact(models[problem], scratch / "byte.zip", bytes(raw))
    try:
        loaded = load(problem, path)
    except ValueError as exc:
        assert str(path) in str(exc) and "\n" not in str(exc), str(exc)
    else:
        np.testing.assert_array_equal(actions(problem, loaded), reference_actions[problem])


# -- the CLI --------------------------------------------------------------------------------------


def cli_args(problem: str, path) -> list[str]:
    if problem == "scheduling":
        return [
            "evaluate",
            "--n-agents",
            "10",
            "--capacity-ratio",
            "0.25",
            "--policies",
            f"sb3:{path}",
            "--seeds",
            "1",
            "--horizon",
            "5",
            "--burn-in",
            "0",
        ]
    return [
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
        "1",
        "--horizon",
        "5",
    ]


def cli_cases():
    params = []
    for problem in PROBLEMS:
        for case in sidecar_cases(problem):
            _, change, refingerprint, fragment = case.values
            params.append(pytest.param(problem, "sidecar", (change, refingerprint), fragment, id=f"sidecar-{case.id}"))
        for case, change, fragment in MISMATCH_CASES[problem]:
            if case == "another N":  # the CLI's network (N = 10) is checked against the sidecar's first
                fragment = "the policy was trained on N=11 (5 x A=0.5, 3 x A=1, 3 x A=1.15), C=3, p=0.2"
            params.append(pytest.param(problem, "mismatch", (change, True), fragment, id=f"mismatch-{problem}-{case}"))
        for case, make, fragments in ZIP_CASES:
            params.append(
                pytest.param(problem, "zip", make, fragments[0] if fragments else "", id=f"zip-{problem}-{case}")
            )
    return params


@needs_sb3
@pytest.mark.parametrize("problem, kind, how, fragment", cli_cases())
def test_cli_reports_a_bad_model_in_one_line_with_status_2(models, scratch, capsys, problem, kind, how, fragment):
    from matbp_envs import cli

    if kind == "zip":
        path = damaged_zip(models, scratch, problem, how)
    else:
        path = damaged_sidecar(models, scratch, problem, *how)
    named = sidecar_path(path) if kind == "sidecar" else path
    assert cli.main(cli_args(problem, path)) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.startswith("matbp: error: ") and err.endswith("\n") and err.count("\n") == 1, err
    assert str(named) in err and fragment in err, err


@needs_sb3
def test_cli_process_prints_no_traceback(models, tmp_path):
    """The installed entry point, end to end: damaged weights, one line on stderr, exit status 2."""
    raw = models["scheduling"].read_bytes()
    path = copy_artifact(
        models["scheduling"], tmp_path / "bad.zip", rewrite_member(raw, "policy.pth", b"\x80\x04garbage")
    )
    proc = subprocess.run(
        [sys.executable, "-m", "matbp_envs.cli", *cli_args("scheduling", path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.startswith(f"matbp: error: {path}: stable-baselines3 cannot load the PPO model")
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
