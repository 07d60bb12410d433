"""The two envs' normalisation wrappers are built alike: one naming scheme, one set of transforms."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from matbp_envs.envs import consensus_v0, consensus_wrappers, normalization, scheduling_wrappers
from matbp_envs.envs.consensus_wrappers import ConsensusNormalization
from matbp_envs.envs.scheduling_v0 import SchedulingEnv
from matbp_envs.envs.scheduling_wrappers import SchedulingNormalization
from matbp_envs.model import make_network

SHARED = ("max_age", "age_mode", "reward_mode", "cost_scale", "knee")
NET = make_network(n_agents=9, capacity=3, erasure_prob=0.2)


def field_names(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def test_the_shared_ideas_have_the_same_field_names():
    sched, cons = field_names(SchedulingNormalization), field_names(ConsensusNormalization)
    assert sched == list(SHARED)  # every field of the scheduling transforms is a shared idea
    assert [f for f in cons if f in SHARED] == list(SHARED)  # ... present, in the same order
    for name in SHARED[1:]:
        assert (
            dataclasses.fields(SchedulingNormalization)[sched.index(name)].type
            == dataclasses.fields(ConsensusNormalization)[cons.index(name)].type
        ), name


def test_the_same_constructor_and_dict_io():
    for cls in (SchedulingNormalization, ConsensusNormalization):
        assert issubclass(cls, normalization.Normalization)
        assert list(inspect.signature(cls.for_env).parameters) == ["env", "options"]
        for old in ("for_network", "obs_mode", "scale"):
            assert not hasattr(cls, old), (cls.__name__, old)
    assert scheduling_wrappers.AGE_MODES is consensus_wrappers.AGE_MODES is normalization.AGE_MODES
    assert scheduling_wrappers.REWARD_MODES is consensus_wrappers.REWARD_MODES is normalization.REWARD_MODES
    for module in (scheduling_wrappers, consensus_wrappers):
        assert not hasattr(module, "make_consensus_vec_env") and not hasattr(module, "OBS_MODES")


def test_the_same_file_shape():
    """Docstring sections in the same order, then the transforms, then the wrappers."""
    for module in (scheduling_wrappers, consensus_wrappers):
        doc = module.__doc__
        marks = [doc.index(w) for w in ("\nObservation", "\nAction", "\nReward")]
        assert marks == sorted(marks), module.__name__
        source = inspect.getsource(module)
        assert source.index("# -- the transforms") < source.index("# -- the wrappers"), module.__name__


def scheduling_norm(**options):
    return SchedulingNormalization.for_env(SchedulingEnv(network=NET), **options)


def consensus_norm(**options):
    return ConsensusNormalization.for_env(consensus_v0.parallel_env(network=NET), **options)


def g_direct(x: float, knee: float | None) -> float:
    """The soft knee written out for one number."""
    if knee is None or x <= knee:
        return x
    return knee * (1.0 + math.log(x / knee))


@settings(max_examples=60, deadline=None)
@given(
    mode=st.sampled_from(normalization.REWARD_MODES),
    cost_scale=st.floats(1e-3, 1e4),
    knee=st.one_of(st.none(), st.floats(1e-2, 1e3)),
    costs=st.lists(st.floats(0.0, 1e12), min_size=1, max_size=8),
)
def test_both_rewards_are_one_transform(mode, cost_scale, knee, costs):
    options = dict(reward_mode=mode, cost_scale=cost_scale, knee=knee)
    rewards = -np.array(costs)
    a = scheduling_norm(**options).reward(rewards)
    b = consensus_norm(**options).reward(rewards)
    np.testing.assert_array_equal(a, b)
    for c, r in zip(costs, a):
        x = c / cost_scale
        expected = {"linear": -g_direct(x, knee), "log": -math.log1p(x), "none": -c}[mode]
        assert r == pytest.approx(expected, rel=1e-12, abs=1e-300)
    assert isinstance(scheduling_norm(**options).reward(-costs[0]), float)


@settings(max_examples=60, deadline=None)
@given(knee=st.floats(1e-2, 1e3), x=st.floats(0.0, 1e6), dx=st.floats(1e-6, 1e3))
def test_soft_knee_is_continuous_increasing_and_exact_below_the_knee(knee, x, dx):
    g = normalization.soft_knee
    assert g(x + dx, knee) > g(x, knee) or g(x + dx, knee) == pytest.approx(g(x, knee), rel=1e-15)
    assert g(x, knee) <= x * (1 + 1e-15)
    if x <= knee:
        assert g(x, knee) == x
    assert g(knee * (1 + 1e-9), knee) == pytest.approx(knee, rel=1e-8)  # continuous at the knee


@settings(max_examples=40, deadline=None)
@given(
    age_mode=st.sampled_from(normalization.AGE_MODES),
    ages=st.lists(st.integers(0, 2000), min_size=1, max_size=8),
    max_age=st.integers(1, 1000),
)
def test_both_ages_are_one_transform(age_mode, ages, max_age):
    tau = np.array(ages, dtype=np.float32)
    sched = SchedulingNormalization(max_age=max_age, age_mode=age_mode)
    obs = np.zeros((len(ages), 1 + 1), np.float32)
    obs[:, 0] = tau
    got = sched.observation(obs)[:, 0]
    cons = ConsensusNormalization(state_dim=1, control_dim=1, n_types=1, max_age=max_age, age_mode=age_mode)
    raw = np.zeros((len(ages), 1 + 2 + 1), np.float32)
    raw[:, 1] = tau
    np.testing.assert_array_equal(cons.observation(raw, horizon=10)[:, 1], got)
    capped = np.minimum(np.array(ages, dtype=float), max_age)
    expected = {
        "log": np.log1p(capped) / np.log1p(max_age),
        "linear": capped / max_age,
        "none": np.array(ages, dtype=float),
    }[age_mode]
    np.testing.assert_allclose(got, expected, rtol=1e-6)


@settings(max_examples=40, deadline=None)
@given(
    age_mode=st.sampled_from(normalization.AGE_MODES),
    reward_mode=st.sampled_from(normalization.REWARD_MODES),
    cost_scale=st.floats(1e-3, 1e6),
    knee=st.one_of(st.none(), st.floats(1e-2, 1e3)),
    action_scale=st.one_of(st.floats(1e-2, 1e4), st.tuples(st.floats(1e-2, 1e4), st.floats(1e-2, 1e4))),
    z_clip=st.one_of(st.none(), st.floats(1e-2, 1e3)),
)
def test_as_dict_from_dict_round_trip_through_json(age_mode, reward_mode, cost_scale, knee, action_scale, z_clip):
    shared = dict(max_age=37, age_mode=age_mode, reward_mode=reward_mode, cost_scale=cost_scale, knee=knee)
    objects = [
        SchedulingNormalization(**shared),
        ConsensusNormalization(
            state_dim=2, control_dim=1, n_types=2, **shared, action_scale=action_scale, z_clip=z_clip
        ),
    ]
    for obj in objects:
        again = type(obj).from_dict(json.loads(json.dumps(obj.as_dict())))
        assert again == obj
        assert {k: again.as_dict()[k] for k in SHARED} == shared


def test_from_dict_rejects_unknown_fields_and_validates():
    for cls, data in [
        (SchedulingNormalization, {"max_age": 5, "obs_mode": "log"}),
        (SchedulingNormalization, {"max_age": 5, "scale": 2.0}),
        (ConsensusNormalization, {"state_dim": 1, "control_dim": 1, "n_types": 1, "max_age": 5, "age_norm": "log"}),
    ]:
        with pytest.raises(ValueError, match="unknown fields"):
            cls.from_dict(data)
    for make in (scheduling_norm, consensus_norm):
        for bad, match, exc in [
            (dict(reward_mode="bound"), "reward_mode", ValueError),
            (dict(age_mode="sqrt"), "age_mode", ValueError),
            (dict(cost_scale=0.0), "cost_scale", ValueError),
            (dict(cost_scale=float("inf")), "cost_scale", ValueError),
            (dict(cost_scale="1"), "cost_scale", TypeError),
            (dict(knee=-1.0), "knee", ValueError),
            (dict(max_age=0), "max_age", ValueError),
            (dict(max_age=True), "max_age", TypeError),
        ]:
            with pytest.raises(exc, match=match):
                type(make()).from_dict({**make().as_dict(), **bad})


def test_the_wrappers_take_a_normalization_or_its_options():
    from matbp_envs.envs.consensus_wrappers import NormalizeConsensus
    from matbp_envs.envs.scheduling_wrappers import NormalizeScheduling

    for wrap, env, norm, other in [
        (NormalizeScheduling, SchedulingEnv(network=NET), scheduling_norm(), consensus_norm()),
        (NormalizeConsensus, consensus_v0.parallel_env(network=NET), consensus_norm(), scheduling_norm()),
    ]:
        assert wrap(env, norm).normalization is norm
        assert wrap(env, knee=3.0).normalization.knee == 3.0
        with pytest.raises(ValueError, match="not both"):
            wrap(env, norm, knee=3.0)
        with pytest.raises(TypeError, match="normalization must be a"):
            wrap(env, other)


def test_consensus_v0_has_one_import_path():
    other = "matbp_envs" + ".consensus_v0"  # spelt in two pieces so that this file does not match
    assert consensus_v0.__name__ == "matbp_envs.envs.consensus_v0"
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(other)
    import matbp_envs

    # ``from matbp_envs import consensus_v0`` is the same module, not a second copy
    assert getattr(matbp_envs, "consensus_v0") is consensus_v0  # noqa: B009 (not spelt out: see above)
    root = Path(__file__).resolve().parents[2]
    files = [
        p
        for d in ("matbp_envs", "tests", "train", "baselines", "benchmarks", "docs")
        for p in (root / d).rglob("*")
        if p.suffix in (".py", ".md")
    ] + [root / "README.md"]
    assert [str(p) for p in files if other in p.read_text()] == []


@pytest.mark.parametrize("mode", normalization.AGE_MODES)
def test_normalize_age_gives_float32_for_integer_ages(mode):
    tau = np.array([0, 3, 10, 40], dtype=np.int64)
    out = normalization.normalize_age(tau, mode, 10)
    assert out.dtype == np.float32, mode
    expected = {"log": np.log1p([0, 3, 10, 10]) / np.log1p(10), "linear": [0, 0.3, 1, 1], "none": [0, 3, 10, 40]}[mode]
    np.testing.assert_allclose(out, expected, rtol=1e-6)


@pytest.mark.parametrize("mode", ["log", "linear"])
def test_normalized_ages_stay_in_the_unit_interval(mode):
    out = normalization.normalize_age(np.array([-3.0, 0.0, 5.0, 1e9], np.float32), mode, 5)
    assert out.tolist() == [0.0, 0.0, 1.0, 1.0]


def test_a_normalization_of_the_other_env_is_named_in_the_error():
    from matbp_envs.envs.consensus_wrappers import NormalizeConsensus
    from matbp_envs.envs.scheduling_wrappers import NormalizeScheduling

    with pytest.raises(
        TypeError, match="must be a SchedulingNormalization or its as_dict.., got ConsensusNormalization"
    ):
        NormalizeScheduling(SchedulingEnv(network=NET), consensus_norm())
    with pytest.raises(
        TypeError, match="must be a ConsensusNormalization or its as_dict.., got SchedulingNormalization"
    ):
        NormalizeConsensus(consensus_v0.parallel_env(network=NET), scheduling_norm())


@pytest.mark.parametrize("mode", normalization.REWARD_MODES)
def test_rewards_of_any_real_dtype_come_back_as_float64(mode):
    for rewards in (np.array([-3, 0, -40]), np.array([-3.5, 0.0, -1e6], np.float32)):
        out = normalization.normalize_reward(rewards, mode, 2.0, 10.0)
        assert out.dtype == np.float64, (mode, rewards.dtype)
        x = -rewards.astype(np.float64) / 2.0
        expected = {"linear": [-g_direct(v, 10.0) for v in x], "log": -np.log1p(x), "none": rewards}[mode]
        np.testing.assert_allclose(out, expected, rtol=1e-12)


def test_soft_knee_is_float64():
    for x in (np.array([1, 20]), np.array([1.5, 20.5], np.float32)):
        for knee in (None, 4.0):
            out = normalization.soft_knee(x, knee)
            assert out.dtype == np.float64, (x.dtype, knee)
            np.testing.assert_allclose(out, [g_direct(float(v), knee) for v in x], rtol=1e-12)


@pytest.mark.parametrize("cls", [SchedulingNormalization, ConsensusNormalization])
def test_numpy_field_values_are_stored_as_python_numbers(cls):
    """So that ``as_dict()`` is JSON-able whatever numbers the caller gave."""
    extra = {} if cls is SchedulingNormalization else dict(state_dim=1, control_dim=1, n_types=3)
    norm = cls(max_age=np.int64(7), cost_scale=np.float32(2.5), knee=np.int32(3), **extra)
    assert type(norm.max_age) is int and type(norm.cost_scale) is float and type(norm.knee) is float
    assert json.loads(json.dumps(norm.as_dict()))["knee"] == 3.0


@pytest.mark.parametrize(
    "bad, message",
    [
        (dict(max_age=0), "max_age must be >= 1, got 0"),
        (dict(age_mode="x"), "age_mode must be one of"),
        (dict(reward_mode="x"), "reward_mode must be one of"),
        (dict(cost_scale=0.0), r"cost_scale must be in \(0, "),
        (dict(knee=-1.0), r"knee must be in \(0, "),
        (dict(knee=0.0), r"knee must be in \(0, "),
    ],
)
def test_the_shared_fields_errors_name_the_field(bad, message):
    with pytest.raises(ValueError, match=f"^{message}"):
        SchedulingNormalization(**{"max_age": 5, **bad})
