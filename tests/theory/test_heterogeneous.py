"""One erasure probability per type: the relaxed problem, the Whittle index, the channel, the envs.

Every check is against a computation that does not go through the per-type code: the defining
series, an independent Monte Carlo of one agent's chain, or the homogeneous code path.
"""

from __future__ import annotations

import hashlib

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import matbp_envs  # noqa: F401  (registers the envs)
from matbp_envs import make_network, relaxed_solution
from matbp_envs.core.backend import numba_available
from matbp_envs.core.scheduling import SchedulingModel
from matbp_envs.core.streams import channel_rng
from matbp_envs.evaluation.harness import simulate_scheduling
from matbp_envs.model import AgentType, Network, paper_types
from matbp_envs.policies.schedulers import make_scheduler
from matbp_envs.theory.nash import exploitability, relaxed_delivery_moments
from matbp_envs.theory.whittle import whittle_index

PS = (0.1, 0.2, 0.4)

# the compiled core where it is installed (the same bits), the numpy reference everywhere
BACKENDS = ("numpy", "numba") if numba_available() else ("numpy",)


def direct_c(A, C_W, n):
    """c(0..n-1) of a scalar type from w(tau) = sum_{l<tau} A^(2l) C_W."""
    out, w = np.zeros(n), 0.0
    for tau in range(1, n):
        w += C_W * A ** (2 * (tau - 1))
        out[tau] = tau * w
    return out


def direct_S(A, C_W, p, K, terms=400):
    """S(k) = sum_{t<k} c(t) + sum_{j<terms} p^j c(k+j), k = 0..K, from the series."""
    c = direct_c(A, C_W, K + terms + 1)
    prefix = np.concatenate(([0.0], np.cumsum(c)))
    pw = p ** np.arange(terms)
    return np.array([prefix[k] + pw @ c[k : k + terms] for k in range(K + 1)])


def mean_se(x):
    x = np.asarray(x, float)
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(x.size))


# --------------------------------------------------------------------------- the homogeneous case


def test_homogeneous_values_are_unchanged():
    """Values recorded from the single-p code (re-recorded when the arithmetic became the same on
    every CPU; tests/test_determinism.py checks them across CPUs)."""
    net = make_network(96, capacity=24, erasure_prob=0.2)
    sol = relaxed_solution(net)
    assert sol.lower_bound == 24.806845074421158
    assert sol.multiplier == 171.00084565363161
    assert sol.thresholds.tolist() == [7, 3, 2]
    assert sol.boundary_prob.tolist() == [1.0, 1.0, 0.14311859443631114]
    assert sol.attempt_rates.tolist() == [0.1515151515151515, 0.2941176470588235, 0.30436720142602497]
    recorded = {
        "matbp": [28.179477827363918, 28.175635079193114, 28.170154432357837],
        "whittle": [25.159663604693762, 25.819271986924637, 25.516721518200974],
        "greedy-cost": [25.455642927308816, 25.45098630704281, 25.668228990081005],
    }
    for name, costs in recorded.items():
        for backend in BACKENDS:
            runs = simulate_scheduling(net, name, [0, 1, 2], 300, 50, core=backend)
            assert runs.mean_cost.tolist() == costs, (name, backend)
    W = whittle_index(net.types[2], 0.2, 50)
    assert hashlib.sha256(W.tobytes()).hexdigest() == "0b86cfd9da5b5e8e2e14c747e845a162dafe344c7616c29dda8e6253ee5ca433"


def scheduling_env_digest(erasure_prob) -> str:
    env = gym.make("matbp/Scheduling-v0", n_agents=12, capacity=3, erasure_prob=erasure_prob)
    env.reset(seed=5)
    h = hashlib.sha256()
    rng = np.random.default_rng(1)
    for _ in range(200):
        obs, r, *_ = env.step(rng.uniform(-1, 1, 12).astype(np.float32))
        h.update(np.ascontiguousarray(obs).tobytes())
        h.update(np.float64(r).tobytes())
    return h.hexdigest()


def test_homogeneous_env_trajectory_is_unchanged():
    recorded = "48040961b375d781e4f1ee2b738dbc5f76c5af29644ff2eeae348999f2703792"  # single-p code
    assert scheduling_env_digest(0.3) == recorded
    assert scheduling_env_digest((0.3, 0.3, 0.3)) == recorded


@pytest.mark.parametrize("p", [0.0, 0.2, 0.55])
def test_equal_per_type_p_is_the_scalar_bit_for_bit(p):
    one = make_network(60, capacity=14, erasure_prob=p)
    per = make_network(60, capacity=14, erasure_prob=(p, p, p))
    a, b = relaxed_solution(one), relaxed_solution(per)
    for f in ("multiplier", "lower_bound", "thresholds", "boundary_prob", "attempt_rates", "type_costs"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    for name in ("matbp", "matbp-wc", "whittle", "greedy-cost", "relaxed"):
        for backend in BACKENDS:
            x = simulate_scheduling(one, name, [3, 4], 150, 10, core=backend)
            y = simulate_scheduling(per, name, [3, 4], 150, 10, core=backend)
            assert np.array_equal(x.mean_cost, y.mean_cost) and np.array_equal(
                x.attempts_per_slot, y.attempts_per_slot
            ), (name, backend)


# --------------------------------------------------------------------------- the relaxed problem


@pytest.fixture(scope="module")
def het_net():
    return make_network(96, capacity=24, erasure_prob=PS)


def test_network_per_type_views(het_net):
    assert het_net.erasure_probs == PS
    assert het_net.agent_erasure_probs.shape == (96,)
    assert het_net.agent_erasure_probs.tolist() == [0.1] * 32 + [0.2] * 32 + [0.4] * 32
    assert het_net.describe().endswith("p=(0.1, 0.2, 0.4)")
    assert make_network(10, capacity=2, erasure_prob=0.3).erasure_probs == (0.3, 0.3, 0.3)


def test_relaxed_per_type_against_series(het_net):
    """Each type's rate R = 1/(1 + kappa(1 - p_phi)) and the multiplier where the switching type's
    thresholds tie, with S from the series and a = 1/(1 - p_phi) of that type."""
    sol = relaxed_solution(het_net)
    assert sol.expected_attempts == pytest.approx(24, rel=1e-12)
    assert sol.relaxed_cost == pytest.approx(sol.lower_bound, rel=1e-12)
    assert sol.erasure_probs.tolist() == list(PS)
    lam = sol.multiplier
    for i, (t, p) in enumerate(zip(paper_types(), PS)):
        a = 1 / (1 - p)
        S = direct_S(t.A[0, 0], 5.0, p, 60)
        J = (S + lam * a) / (np.arange(61) + a)
        k = int(sol.thresholds[i])
        assert J[k] <= J.min() * (1 + 1e-10)  # optimal at lam*
        if sol.boundary_prob[i] < 1:  # the mixing type is indifferent between k and k + 1
            assert J[k + 1] == pytest.approx(J[k], rel=1e-10)
        else:
            assert sol.attempt_rates[i] == pytest.approx(1 / (1 + k * (1 - p)), rel=1e-14)
    assert np.sum(sol.boundary_prob < 1) == 1


def test_lower_bound_is_the_brute_force_dual_maximum(het_net):
    """LB = max_lam (1/N)[sum_i N_i min_k J_i(k; lam) - lam C] over a fine grid around lam*."""
    sol = relaxed_solution(het_net)
    tables = [(direct_S(t.A[0, 0], 5.0, p, 80), 1 / (1 - p)) for t, p in zip(paper_types(), PS)]
    lams = sol.multiplier * np.linspace(0.5, 1.5, 2001)
    g = -lams * 24
    for (S, a), n in zip(tables, het_net.counts):
        g = g + n * ((S[None, :] + lams[:, None] * a) / (np.arange(S.size)[None, :] + a)).min(axis=1)
    g /= 96
    assert g.max() <= sol.lower_bound * (1 + 1e-12)
    assert g.max() >= sol.lower_bound * (1 - 1e-6)  # the grid comes within 5e-4 lam* of lam*


def chain_per_agent(A, C_W, p, kappa, eta, n_agents, burn_in, slots, seed):
    """One type's agents on the randomised threshold, simulated alone (no solver, no core)."""
    rng = np.random.default_rng(seed)
    c = direct_c(A, C_W, kappa + 400)
    tau = np.zeros(n_agents, dtype=np.int64)
    cost = np.zeros(n_agents)
    att = np.zeros(n_agents)
    for k in range(burn_in + slots):
        attempt = (tau > kappa) | ((tau == kappa) & (rng.random(n_agents) < eta))
        delivered = attempt & (rng.random(n_agents) >= p)
        if k >= burn_in:
            cost += c[tau]
            att += attempt
        tau = np.where(delivered, 0, tau + 1)
    return cost / slots, att / slots


def test_type_rates_and_costs_monte_carlo(het_net):
    """Per type: the chain with the type's own p gives the solver's rate and cost (4 standard
    errors over 400 independent agents: a false alarm has probability ~ 6e-5 per check)."""
    sol = relaxed_solution(het_net)
    for i, (t, p) in enumerate(zip(paper_types(), PS)):
        cost, att = chain_per_agent(
            t.A[0, 0], 5.0, p, int(sol.thresholds[i]), float(sol.boundary_prob[i]), 400, 200, 3000, 100 + i
        )
        m, se = mean_se(att)
        assert abs(m - sol.attempt_rates[i]) <= 4 * se, (i, m, se, sol.attempt_rates[i])
        m, se = mean_se(cost)
        assert abs(m - sol.type_costs[i]) <= 4 * se, (i, m, se, sol.type_costs[i])


def test_relaxed_policy_in_the_core_costs_the_bound(het_net):
    """The relaxed scheduler on the core's per-agent channel: cost LB and C attempts per slot,
    per type the solver's rates (4 standard errors over 40 independent runs)."""
    sol = relaxed_solution(het_net)
    model = SchedulingModel(het_net, enforce_capacity=False)
    sched = make_scheduler("relaxed", het_net)
    runs = 40
    ch = model.channel_stream([channel_rng(500 + r) for r in range(runs)])
    sc = [np.random.default_rng(900 + r) for r in range(runs)]
    age = model.initial_age(runs)
    cost, att = np.zeros(runs), np.zeros((runs, 3))
    idx = het_net.type_index
    for k in range(2200):
        age, out = model.step(age, sched.scores(age, sc), ch)
        if k >= 200:
            cost += out.cost
            att += np.stack([out.sent[:, idx == i].mean(axis=1) for i in range(3)], axis=1)
    cost, att = cost / 2000, att / 2000
    m, se = mean_se(cost)
    assert abs(m - sol.lower_bound) <= 4 * se, (m, se, sol.lower_bound)
    for i in range(3):
        m, se = mean_se(att[:, i])
        assert abs(m - sol.attempt_rates[i]) <= 4 * se, (i, m, se)


def test_channel_erases_with_each_agents_p():
    """Every agent sends every slot (C not enforced): per type the delivered fraction is 1 - p_phi
    (4 standard errors of a binomial over 20 agents x 4 runs x 3000 slots)."""
    ps = (0.05, 0.5, 0.9)
    types = [AgentType(A=0.5, share=1 / 3, name=f"t{i}") for i in range(3)]
    net = Network(types=tuple(types), counts=(20, 20, 20), capacity=5, erasure_prob=ps)
    for backend in BACKENDS:
        model = SchedulingModel(net, enforce_capacity=False, core=backend)
        ch = model.channel_stream([channel_rng(s) for s in range(4)])
        age = model.initial_age(4)
        got = np.zeros(60)
        for _ in range(3000):
            age, out = model.step(age, np.ones((4, 60), np.float32), ch)
            got += out.delivered.sum(axis=0)
        n = 4 * 3000 * 20
        for i, p in enumerate(ps):
            frac = got[20 * i : 20 * (i + 1)].sum() / n
            assert abs(frac - (1 - p)) <= 4 * np.sqrt(p * (1 - p) / n), (backend, i, frac)


@settings(max_examples=25, deadline=None)
@given(
    ps=st.lists(st.floats(0.0, 0.6), min_size=3, max_size=3),
    n=st.integers(6, 200),
    alpha=st.floats(0.1, 0.8),
)
def test_relaxed_solution_fills_capacity_for_any_links(ps, n, alpha):
    net = make_network(n, capacity_ratio=alpha, erasure_prob=ps)
    sol = relaxed_solution(net)
    assert sol.expected_attempts == pytest.approx(net.capacity, rel=1e-9)
    assert sol.relaxed_cost == pytest.approx(sol.lower_bound, rel=1e-9)
    for i, p in enumerate(ps):
        if sol.boundary_prob[i] == 1.0:
            assert sol.attempt_rates[i] == pytest.approx(1 / (1 + sol.thresholds[i] * (1 - p)), rel=1e-12)


def test_a_worse_link_alone_raises_the_bound():
    """Only type 2's link gets worse: LB grows, type 0's and 1's links are untouched."""
    lbs = [relaxed_solution(make_network(96, capacity=24, erasure_prob=(0.2, 0.2, q))).lower_bound for q in PS]
    assert lbs[0] < lbs[1] < lbs[2]


# --------------------------------------------------------------------------- Whittle


@pytest.mark.parametrize("i", range(3))
def test_whittle_scheduler_uses_each_types_p(het_net, i):
    """The scheduler's index of type i is its own p's: thresholds tau and tau + 1 tie there, in
    the series' J with a = 1/(1 - p_i)."""
    sched = make_scheduler("whittle", het_net)
    t, p = het_net.types[i], PS[i]
    assert np.array_equal(sched.index[i], whittle_index(t, p, sched.max_age))
    a = 1 / (1 - p)
    S = direct_S(t.A[0, 0], 5.0, p, 31)
    for tau in (0, 1, 4, 12, 30):
        lam = sched.index[i, tau]
        J0 = (S[tau] + lam * a) / (tau + a)
        J1 = (S[tau + 1] + lam * a) / (tau + 1 + a)
        assert J0 == pytest.approx(J1, rel=1e-9)
    if i:  # another link would give another index
        assert not np.allclose(sched.index[i, :10], whittle_index(t, PS[0], 9))


# --------------------------------------------------------------------------- envs and the game


def test_scheduling_env_and_vector_env_per_type_links():
    """Sending agents 0..28 every slot in Scheduling-v0: per type the delivered fraction (AoI 0
    after the slot) is 1 - p_phi (4 binomial standard errors); the vector env's sub-env 0 is the
    single env with the same seed."""
    ps = (0.1, 0.5, 0.8)
    env = gym.make("matbp/Scheduling-v0", n_agents=30, capacity=29, erasure_prob=ps, horizon=4000)
    env.reset(seed=11)
    got = np.zeros(30)
    act = np.r_[np.ones(29), -1.0].astype(np.float32)  # agent 29 never asks: C is never exceeded
    for _ in range(4000):
        obs, _, _, _, info = env.step(act)
        assert info["attempts"] == 29
        got += obs[:, 0] == 0
    assert got[29] == 0
    for i, p in enumerate(ps):
        sent = 4000 * (10 if i < 2 else 9)
        frac = got[10 * i : 10 * i + (10 if i < 2 else 9)].sum() / sent
        assert abs(frac - (1 - p)) <= 4 * np.sqrt(p * (1 - p) / sent), (i, frac)
    vec = gym.make_vec(
        "matbp/Scheduling-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        n_agents=30,
        capacity=5,
        erasure_prob=ps,
    )
    single = gym.make("matbp/Scheduling-v0", n_agents=30, capacity=5, erasure_prob=ps)
    vec.reset(seed=[4, 5])
    single.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = rng.uniform(-1, 1, (2, 30)).astype(np.float32)
        vo, vr, *_ = vec.step(a)
        so, sr, *_ = single.step(a[0])
        assert np.array_equal(vo[0], so) and vr[0] == sr


def test_consensus_env_per_type_links(quiet_assumption):
    """Per type, the fraction of sent packets delivered is 1 - p_phi (4 binomial standard errors)."""
    from matbp_envs.envs import consensus_v0

    ps = (0.0, 0.3, 0.7)
    game = consensus_v0.parallel_env(n_agents=30, capacity=20, erasure_prob=ps, horizon=2000, scheduler="greedy-age")
    game.reset(seed=3)
    sent, got = np.zeros(30), np.zeros(30)
    for _ in range(2000):
        _, _, _, _, infos = game.step({a: np.zeros(1, np.float32) for a in game.agents})
        sent += [infos[a]["sent"] for a in game.possible_agents]
        got += [infos[a]["delivered"] for a in game.possible_agents]
    for i, p in enumerate(ps):
        n = sent[10 * i : 10 * (i + 1)].sum()
        frac = got[10 * i : 10 * (i + 1)].sum() / n
        assert abs(frac - (1 - p)) <= max(4 * np.sqrt(p * (1 - p) / n), 1e-12), (i, frac)


def test_exploitability_uses_each_types_aoi_law(quiet_assumption):
    """decoder information: each type's moments are the relaxed chain on its own link (the same
    result as handing those moments in explicitly)."""
    net = make_network(30, capacity=8, erasure_prob=PS)
    T = 40
    got = exploitability(net, [30], horizon=T, information="decoder")

    def moments(n):
        sol = relaxed_solution(n)
        return [
            relaxed_delivery_moments(t, p, int(k), float(e), T)
            for t, p, k, e in zip(n.types, PS, sol.thresholds, sol.boundary_prob)
        ]

    ref = exploitability(net, [30], horizon=T, information="decoder", moments=moments)
    np.testing.assert_array_equal(got.epsilon, ref.epsilon)
    same = exploitability(make_network(30, capacity=8, erasure_prob=0.2), [30], horizon=T, information="decoder")
    assert not np.allclose(got.epsilon, same.epsilon)  # the links matter
