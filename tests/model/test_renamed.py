"""Old names of renamed settings keep working for one version, with a DeprecationWarning, and mean
what the new names mean: ``backend=`` (the simulation core) is ``core=``, and the joblib backend
of ``ReproduceConfig`` is ``parallel_backend``."""

from __future__ import annotations

import numpy as np
import pytest

from matbp_envs.core.consensus import ConsensusModel
from matbp_envs.core.scheduling import SchedulingModel
from matbp_envs.envs import consensus_v0
from matbp_envs.envs.scheduling_v0 import SchedulingEnv
from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
from matbp_envs.evaluation.harness import evaluate_scheduling, simulate_scheduling
from matbp_envs.evaluation.reproduce import ReproduceConfig
from matbp_envs.model import make_network, renamed_keyword
from matbp_envs.policies.schedulers import make_scheduler

NET = make_network(n_agents=8, capacity=2)


@pytest.mark.parametrize(
    "make",
    [
        lambda **kw: SchedulingEnv(network=NET, **kw).model,
        lambda **kw: SchedulingVectorEnv(2, network=NET, **kw).model,
        lambda **kw: consensus_v0.parallel_env(network=NET, **kw).model,
        lambda **kw: SchedulingModel(NET, **kw),
        lambda **kw: ConsensusModel(NET, make_scheduler("matbp", NET), **kw),
    ],
)
def test_backend_is_the_old_name_of_core(make):
    with pytest.warns(DeprecationWarning, match=r"backend= is now core="):
        model = make(backend="numpy")
    assert model.core == "numpy"
    with pytest.warns(DeprecationWarning, match=r"\.backend is now \.core"):
        assert model.backend == "numpy"
    with pytest.raises(TypeError, match="got both backend= and core="):
        make(backend="numpy", core="numpy")


def test_the_harness_reads_the_old_name_and_gives_the_same_runs():
    with pytest.warns(DeprecationWarning, match="backend= is now core="):
        old = simulate_scheduling(NET, "whittle", [0, 1], 40, backend="numpy")
    new = simulate_scheduling(NET, "whittle", [0, 1], 40, core="numpy")
    assert np.array_equal(old.mean_cost, new.mean_cost)
    with pytest.warns(DeprecationWarning, match="backend= is now core="):
        evaluate_scheduling(NET, ["greedy-age"], [0], 10, backend="numpy")


def test_reproduce_config_names_joblibs_backend_parallel_backend():
    with pytest.warns(DeprecationWarning, match="backend= is now parallel_backend="):
        cfg = ReproduceConfig(backend="threading")
    assert cfg.parallel_backend == "threading"
    with pytest.warns(DeprecationWarning, match=r"\.backend is now \.parallel_backend"):
        assert cfg.backend == "threading"
    with pytest.raises(ValueError, match="parallel_backend must be loky, ray, threading or multiprocessing"):
        ReproduceConfig(parallel_backend="dask")


def test_the_warning_points_at_the_caller():
    @renamed_keyword("old", "new")
    def f(new=None):
        return new

    with pytest.warns(DeprecationWarning) as caught:
        assert f(old=3) == 3
    assert caught[0].filename == __file__
