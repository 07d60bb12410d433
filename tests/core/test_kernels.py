"""The compiled kernels' Python wrappers: which loop runs, the arguments they accept, the
scratch they keep and the notices they silence (bits against the numpy reference)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("numba")

import numba  # noqa: E402

from matbp_envs.core import kernels  # noqa: E402
from matbp_envs.core.consensus import ConsensusModel  # noqa: E402
from matbp_envs.core.scheduling import SchedulingModel, select_attempts  # noqa: E402
from matbp_envs.core.streams import channel_rng, scheduler_rng  # noqa: E402
from matbp_envs.model import make_network  # noqa: E402
from matbp_envs.policies.controllers import make_controller  # noqa: E402
from matbp_envs.policies.schedulers import make_scheduler  # noqa: E402


def record_calls(monkeypatch, *names):
    """Wrap the module's kernels ``names`` so that each call is recorded (then runs as before)."""
    seen = []
    for name in names:
        kernel = getattr(kernels, name)

        def wrapper(*args, _kernel=kernel, _name=name):
            seen.append(_name)
            return _kernel(*args)

        monkeypatch.setattr(kernels, name, wrapper)
    return seen


def slot_inputs(n_runs, n_agents, capacity, seed=0):
    rng = np.random.default_rng(seed)
    model = SchedulingModel(make_network(n_agents=n_agents, capacity=capacity, erasure_prob=0.3), backend="numpy")
    age = rng.integers(0, 12, (n_runs, n_agents))
    scores = rng.uniform(-1, 1, (n_runs, n_agents)).astype(np.float32)
    raw = rng.integers(0, 2**64 - 1, (n_runs, n_agents), dtype=np.uint64, endpoint=True)
    return model, age, scores, raw


def compiled_slot(model, age, scores, raw, with_cost=True, scratch=None, threshold=None, capacity="model"):
    return kernels.scheduling_slot(
        age,
        scores,
        raw,
        model.capacity if capacity == "model" else capacity,
        model.age_bits,
        model.erasure_thresholds if threshold is None else threshold,
        model.max_age,
        model.cost_table.reshape(-1),
        model.type_index * (model.max_age + 1),
        with_cost,
        scratch,
    )


@pytest.mark.parametrize("offset, expected", [(0, "_schedule_parallel"), (1, "_schedule_serial")])
def test_scheduling_slot_threads_from_parallel_min_agent_slots(monkeypatch, offset, expected):
    model, age, scores, raw = slot_inputs(3, 50, 7)
    monkeypatch.setattr(kernels, "PARALLEL_MIN", 3 * 50 + offset)  # R * N agent-slots at the boundary
    seen = record_calls(monkeypatch, "_schedule_serial", "_schedule_parallel")
    next_age, sent, delivered, costs, counts = compiled_slot(model, age, scores, raw)
    assert seen == [expected]
    sel = select_attempts(scores, age, model.capacity, None, model.age_bits, raw)
    assert np.array_equal(sent, sel)
    erased = (raw & np.uint64(0xFFFFFFFF)) < model.erasure_thresholds
    assert np.array_equal(delivered, sel & ~erased)
    assert np.array_equal(next_age, np.where(delivered, 0, np.minimum(age + 1, model.max_age)))
    assert np.array_equal(costs, model.slot_cost(age).mean(axis=1))
    assert np.array_equal(counts[:, 1], sel.sum(axis=1))


GAME_KERNELS = ("_observe_serial", "_observe_parallel", "_apply_serial", "_apply_parallel", "_fill_normal_runs")


@pytest.mark.parametrize(
    "n_runs, parallel_min, expected",
    [
        # 20 agents, 1 state dimension: R * 20 agent-slots a slot, R * 32 * 20 noise draws a block
        (2, 40, ["_observe_parallel", "_fill_normal_runs", "_apply_parallel"]),
        (2, 41, ["_observe_serial", "_fill_normal_runs", "_apply_serial"]),
        (2, 1280, ["_observe_serial", "_fill_normal_runs", "_apply_serial"]),
        (2, 1281, ["_observe_serial", "_apply_serial"]),
        (1, 1, ["_observe_parallel", "_apply_parallel"]),  # one run draws its noise in place
    ],
)
def test_game_slot_threads_from_parallel_min(monkeypatch, n_runs, parallel_min, expected):
    net = make_network(n_agents=20, capacity=4, erasure_prob=0.3)
    ctl = make_controller("zero", net, 5)
    seeds = list(range(n_runs))
    ref = ConsensusModel(net, make_scheduler("greedy-age", net), backend="numpy")
    ref_state = ref.reset(seeds)
    monkeypatch.setattr(kernels, "PARALLEL_MIN", parallel_min)
    seen = record_calls(monkeypatch, *GAME_KERNELS)
    model = ConsensusModel(net, make_scheduler("greedy-age", net), backend="numba")
    state = model.reset(seeds)
    for k in range(2):  # the noise block is drawn at slot 0 only
        cost, _ = model.step(state, ctl)
        ref_cost, _ = ref.step(ref_state, ctl)
        assert np.array_equal(cost, ref_cost)
        assert np.array_equal(state.X, ref_state.X)
        assert np.array_equal(state.Z, ref_state.Z)
    assert seen == expected + [name for name in expected if name != "_fill_normal_runs"]
