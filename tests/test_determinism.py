"""The same bits on every CPU: golden values and digests of what the package computes.

Each case below computes something the package reports (cost tables, S, the Whittle index, the
relaxed multiplier and LB, MFE gains and trajectories, exploitability, simulated costs on both
cores, env trajectories, the ``reproduce --quick`` CSVs) and reduces it to a SHA-256 digest of its
float64 bytes. ``tests/golden/determinism.json`` holds the digests. The values are recorded, not
derived: what this file checks is that they do not move with the CPU's vector width, numpy's
dispatch, the compiled core's target or the BLAS kernel. ``.ci/run`` runs it as is, with numpy's
dispatch lowered a level (``NPY_DISABLE_CPU_FEATURES``) and with the compiled core built for a
generic x86-64 (``NUMBA_CPU_NAME=generic``, fresh ``NUMBA_CACHE_DIR``).

A change that moves a value on purpose re-records the file:
``python tests/test_determinism.py --record`` (and says why in its commit).
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest

from matbp_envs.core.backend import BACKENDS, numba_available
from matbp_envs.model import make_network
from matbp_envs.theory.aoi import cost_table
from matbp_envs.theory.mfe import AssumptionWarning, lq_gains, mean_field_equilibrium, stacked_form
from matbp_envs.theory.nash import centralised_exploitability, exploitability
from matbp_envs.theory.relaxed import relaxed_solution
from matbp_envs.theory.whittle import whittle_index

GOLDEN = Path(__file__).parent / "golden" / "determinism.json"
ROOT = Path(__file__).resolve().parents[1]


def digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def networks():
    from two_d_types import two_d_types

    return {
        "paper": make_network(96, capacity=24, erasure_prob=0.2),
        "per-type": make_network(96, capacity=24, erasure_prob=(0.1, 0.2, 0.4)),
        "two-d": make_network(40, capacity=10, erasure_prob=0.3, agent_types=two_d_types()),
    }


# ----------------------------------------------------------------------------- theory


def theory_cases() -> dict[str, str]:
    out = {}
    for name, net in networks().items():
        for i, (t, p) in enumerate(zip(net.types, net.erasure_probs)):
            table = cost_table(t, p, 300)
            out[f"cost-table/{name}/{i}"] = digest(table.c, table.prefix, table.S)
            out[f"whittle/{name}/{i}"] = digest(whittle_index(t, p, 200))
        sol = relaxed_solution(net)
        out[f"relaxed/{name}"] = digest(
            [sol.multiplier, sol.lower_bound], sol.thresholds, sol.boundary_prob, sol.attempt_rates, sol.type_costs
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        for name in ("paper", "two-d"):
            net = networks()[name]
            for i, t in enumerate(net.types):
                g = lq_gains(t)
                out[f"lq-gains/{name}/{i}"] = digest(g.K, g.K_1, g.K_2, g.A_cl, g.H)
            sf = stacked_form(net)
            out[f"stacked-form/{name}"] = digest(sf.F, sf.G)
            eq = mean_field_equilibrium(net, 100)
            out[f"mfe/{name}"] = digest(eq.mu, eq.xbar, eq.g, eq.offsets, [eq.residual])
        paper = networks()["paper"]
        ex = exploitability(paper, (9, 30), 40)
        out["exploitability/paper"] = digest(ex.epsilon, ex.cost_mfe, ex.cost_br)
        cx = centralised_exploitability(paper, (9, 30))
        out["centralised-exploitability/paper"] = digest(cx.epsilon, cx.cost_mfe)
    return out


# ----------------------------------------------------------------------------- simulation


def simulation_cases(backend: str) -> dict[str, str]:
    from matbp_envs.evaluation.harness import simulate_consensus, simulate_scheduling

    out = {}
    for name, net in networks().items():
        for policy in ("matbp", "matbp-wc", "whittle", "greedy-cost", "greedy-age", "round-robin", "random", "relaxed"):
            runs = simulate_scheduling(net, policy, [0, 1, 2], 300, 50, core=backend)
            out[f"scheduling/{name}/{policy}"] = digest(runs.mean_cost, runs.attempts_per_slot)
    game = {"paper": make_network(90, capacity_ratio=0.45, erasure_prob=0.2), "two-d": networks()["two-d"]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        for name, net in game.items():
            for scheduler, controller in (("matbp", "mfe"), ("whittle", "mfe"), ("matbp", "zero")):
                runs = simulate_consensus(net, scheduler, controller, [3, 4], 120, 20, core=backend)
                out[f"consensus/{name}/{scheduler}+{controller}"] = digest(
                    runs.mean_cost, runs.mean_cost_by_type, runs.attempts_per_slot
                )
    return out


def env_cases(backend: str) -> dict[str, str]:
    import gymnasium as gym

    import matbp_envs  # noqa: F401 (registers the envs)
    from matbp_envs.envs import consensus_v0
    from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
    from matbp_envs.policies.controllers import make_controller

    out = {}
    for p in (0.3, (0.1, 0.3, 0.5)):
        env = gym.make("matbp/Scheduling-v0", n_agents=12, capacity=3, erasure_prob=p, core=backend)
        obs, _ = env.reset(seed=5)
        rng = np.random.default_rng(1)
        frames = [obs]
        for _ in range(200):
            obs, r, *_, info = env.step(rng.uniform(-1, 1, 12).astype(np.float32))
            frames += [obs, [r, info["cost"]]]
        out[f"env/scheduling/p={p}"] = digest(*frames)
    venv = SchedulingVectorEnv(
        num_envs=3, n_agents=12, capacity=3, erasure_prob=0.3, horizon=50, core=backend, autoreset_mode="SameStep"
    )
    obs, _ = venv.reset(seed=7)
    rng = np.random.default_rng(2)
    frames = [obs]
    for _ in range(120):
        obs, r, term, trunc, _ = venv.step(rng.uniform(-1, 1, (3, 12)).astype(np.float32))
        frames += [obs, r, term, trunc]
    out["env/scheduling-vector"] = digest(*frames)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        for name, p in (("paper", 0.2), ("per-type", (0.1, 0.2, 0.4))):
            game = consensus_v0.parallel_env(n_agents=30, capacity_ratio=0.45, erasure_prob=p, horizon=60, core=backend)
            observations, _ = game.reset(seed=3)
            mfe = make_controller("mfe", game.network, game.horizon)
            n, k, frames = game.n, 0, [np.stack(list(observations.values()))]
            while game.agents:
                actions = {a: mfe.act_one(o[:n], int(np.argmax(o[n + 2 :])), k) for a, o in observations.items()}
                observations, rewards, *_ = game.step(actions)
                frames.append(list(rewards.values()))
                if observations:
                    frames.append(np.stack(list(observations.values())))
                k += 1
            out[f"env/consensus/{name}"] = digest(*frames)
    return out


def reproduce_cases() -> dict[str, str]:
    with tempfile.TemporaryDirectory() as out_dir:
        subprocess.run(
            [sys.executable, "-m", "matbp_envs.cli", "reproduce", "all", "--quick", "--out", out_dir, "--no-progress"],
            check=True,
            capture_output=True,
            env={**os.environ, "MPLBACKEND": "Agg"},
        )
        return {
            f"reproduce-quick/{f}": hashlib.sha256((Path(out_dir) / f).read_bytes()).hexdigest()
            for f in sorted(os.listdir(out_dir))
            if f.endswith(".csv")
        }


def all_cases() -> dict[str, str]:
    out = theory_cases()
    for backend in BACKENDS:
        if backend == "numba" and not numba_available():
            continue
        # both cores give the same bits: one golden per case, checked on each core
        for key, value in {**simulation_cases(backend), **env_cases(backend)}.items():
            if out.setdefault(key, value) != value:
                raise AssertionError(f"{key}: the {backend} core differs from the numpy core")
    out.update(reproduce_cases())
    return out


# ----------------------------------------------------------------------------- the checks


def golden() -> dict[str, str]:
    return json.loads(GOLDEN.read_text())


def check(computed: dict[str, str]) -> None:
    expected = {k: v for k, v in golden().items() if k in computed}
    moved = sorted(k for k in computed if computed[k] != expected.get(k))
    assert not moved, f"values that moved from the recorded bits ({len(moved)}): {moved}"


def test_theory_values_are_the_recorded_bits():
    check(theory_cases())


@pytest.mark.parametrize("backend", BACKENDS)
def test_simulated_costs_are_the_recorded_bits(backend):
    if backend == "numba" and not numba_available():
        pytest.skip("numba is not installed")
    check(simulation_cases(backend))


@pytest.mark.envs
@pytest.mark.parametrize("backend", BACKENDS)
def test_env_trajectories_are_the_recorded_bits(backend):
    if backend == "numba" and not numba_available():
        pytest.skip("numba is not installed")
    check(env_cases(backend))


def test_reproduce_quick_csvs_are_the_recorded_bytes():
    check(reproduce_cases())


def test_every_golden_is_checked():
    names = set(golden())
    assert {k for k in names if k.startswith("reproduce-quick/")} == {
        f"reproduce-quick/{f}.csv" for f in ("fig1", "fig2-capacity", "fig2-erasure", "heterogeneity")
    }
    assert set(theory_cases()) <= names


def test_the_check_sees_a_dispatch_dependent_power(monkeypatch):
    """np.power in place of the repeated squaring of c(tau) moves the recorded bits."""
    import matbp_envs.theory.aoi as aoi

    monkeypatch.setattr(aoi, "_powers", lambda a, tau: np.power(a, tau.astype(float)))
    aoi.cost_table.cache_clear()
    try:
        with pytest.raises(AssertionError, match="cost-table/paper"):
            check(theory_cases())
    finally:
        aoi.cost_table.cache_clear()


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        sys.exit("usage: python tests/test_determinism.py --record")
    sys.path.insert(0, str(Path(__file__).parent))
    GOLDEN.parent.mkdir(exist_ok=True)
    GOLDEN.write_text(json.dumps(all_cases(), indent=1, sort_keys=True) + "\n")
    print(f"recorded {len(golden())} digests in {GOLDEN.relative_to(ROOT)}")
