"""The scheduler 'optimal': registered, refused beyond the sizes it solves, and its simulated cost
(the package's harness, fixed seeds) equal to the RVI gain within the standard error."""

from __future__ import annotations

import numpy as np
import pytest

from matbp_envs import SCHEDULERS, make_network, make_scheduler
from matbp_envs.evaluation.harness import evaluate_scheduling, simulate_scheduling
from matbp_envs.policies.schedulers import OptimalScheduler
from matbp_envs.theory.optimal import optimal_solution


def test_registered_and_exactly_c():
    net = make_network(3, capacity=1)
    assert SCHEDULERS["optimal"] is OptimalScheduler
    sched = make_scheduler("optimal", net)
    rng = np.random.default_rng(0)
    ages = rng.integers(0, 30, size=(50, 3))
    scores = sched.scores(ages, None)
    assert scores.dtype == np.float32
    assert np.all((scores > 0).sum(axis=1) == net.capacity)


def test_refuses_large_networks():
    with pytest.raises(ValueError, match="solves small networks only: .* reduced states, more than max_states"):
        make_scheduler("optimal", make_network(40, capacity=10))


def test_solution_must_match_network():
    sol = optimal_solution(make_network(3, capacity=1), max_age=8)
    with pytest.raises(ValueError, match="solution is for counts"):
        OptimalScheduler(make_network(3, capacity=2), solution=sol)
    with pytest.raises(TypeError, match="OptimalSolution"):
        OptimalScheduler(make_network(3, capacity=1), solution="x")


@pytest.mark.parametrize("erasure_prob", [0.2, (0.1, 0.2, 0.4)])
def test_simulated_cost_matches_gain(erasure_prob):
    net = make_network(3, capacity=1, erasure_prob=erasure_prob)
    sol = optimal_solution(net)
    runs = simulate_scheduling(net, OptimalScheduler(net, solution=sol), seeds=range(32), horizon=4000, burn_in=200)
    assert runs.max_attempts <= net.capacity
    se = runs.mean_cost.std(ddof=1) / np.sqrt(runs.mean_cost.size)
    lo, hi = sol.bounds[0], sol.upper_bound
    assert lo - 4 * se <= runs.mean_cost.mean() <= hi + 4 * se
    assert 4 * se < 0.05 * sol.average_cost  # a test that can fail


def test_evaluate_by_name_beats_the_references():
    net = make_network(3, capacity=1)
    _, rows = evaluate_scheduling(net, ["optimal", "whittle", "matbp"], seeds=range(8), horizon=3000, burn_in=200)
    cost = {r.policy: r.cost.mean for r in rows}
    half = {r.policy: r.cost.ci95 for r in rows}
    for name in ("whittle", "matbp"):
        assert cost["optimal"] <= cost[name] + half["optimal"] + half[name]
