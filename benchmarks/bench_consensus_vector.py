"""Would a native vector env of the game pay? K copies of ``consensus_v0`` three ways.

    python benchmarks/bench_consensus_vector.py [--copies 8] [--agents 100 900] [--steps 200]

Agent-steps/s (K copies x N agents per step, random actions in the box) of:

1. SuperSuit's SB3 vector env, ``make_consensus_vec_env(K)`` (``pettingzoo_env_to_vec_env_v1`` +
   ``concat_vec_envs_v1`` over ``NormalizeConsensus``): what SB3 trains on today. The yardstick.
2. K ``parallel_env`` steps, the actions' dicts built outside the timed call: the envs alone,
   without SuperSuit.
3. the native SB3 vector env, ``make_consensus_vec_env(K, native=True)``
   (``ConsensusVectorEnv`` behind ``NormalizeConsensusVector`` and ``GameVecEnvAdapter``): the
   same observations, rewards and dones as (1);
4. ``ConsensusVectorEnv`` alone (Gymnasium's vector API: arrays, infos as dict of arrays);
5. one batch of the core, ``ConsensusModel`` with R = K runs (``observe``, ``apply``, the
   observation array): the floor of any vector env of the game.

Prints ``figure | yardstick | ratio`` (ratio = figure / yardstick) with (1) as the yardstick,
and checks that the batch of K runs is bit for bit the K single envs (same seeds, same
actions). Best of
``--repeats`` timings.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import yardstick

from matbp_envs.core.observations import ConsensusObservation
from matbp_envs.envs import consensus_v0
from matbp_envs.model import make_network


def network(n_agents: int):
    return make_network(n_agents=n_agents, capacity_ratio=0.45, erasure_prob=0.2, preset="paper")


def actions(rng, shape, u_max=5.0):
    return rng.uniform(-u_max, u_max, shape).astype(np.float32)


def bench_sb3(net, k, steps, repeats, native=False) -> float:
    from matbp_envs.integrations.sb3 import make_consensus_vec_env

    vec, _ = make_consensus_vec_env(num_envs=k, seed=0, network=net, horizon=steps + 1, native=native)
    rng = np.random.default_rng(0)
    best = np.inf
    for _ in range(repeats):
        vec.reset()
        a = [np.clip(actions(rng, (vec.num_envs, 1)), -1, 1) for _ in range(steps)]
        t0 = time.perf_counter()
        for u in a:
            vec.step(u)
        best = min(best, time.perf_counter() - t0)
    vec.close()
    return k * net.n_agents * steps / best


def bench_parallel(net, k, steps, repeats) -> float:
    envs = [consensus_v0.parallel_env(network=net, horizon=steps + 1) for _ in range(k)]
    rng = np.random.default_rng(0)
    best = np.inf
    for rep in range(repeats):
        for j, e in enumerate(envs):
            e.reset(seed=rep * k + j)
        a = [[dict(zip(e.agents, actions(rng, (net.n_agents, 1)))) for e in envs] for _ in range(steps)]
        t0 = time.perf_counter()
        for slot in a:
            for e, u in zip(envs, slot):
                e.step(u)
        best = min(best, time.perf_counter() - t0)
    return k * net.n_agents * steps / best


def bench_vector(net, k, steps, repeats) -> float:
    from matbp_envs.envs.consensus_vector import ConsensusVectorEnv

    env = ConsensusVectorEnv(k, network=net, horizon=steps + 1)
    rng = np.random.default_rng(0)
    best = np.inf
    for rep in range(repeats):
        env.reset(seed=rep * k)
        a = [actions(rng, env.action_space.shape) for _ in range(steps)]
        t0 = time.perf_counter()
        for u in a:
            env.step(u)
        best = min(best, time.perf_counter() - t0)
    return k * net.n_agents * steps / best


def bench_core(net, k, steps, repeats) -> float:
    model = consensus_v0.parallel_env(network=net).model
    obs = ConsensusObservation(net, model.n, steps + 1, consensus_v0.Z_MAX)
    rng = np.random.default_rng(0)
    best = np.inf
    for rep in range(repeats):
        state = model.reset(list(range(rep * k, rep * k + k)))
        model.observe(state)
        a = [actions(rng, (k, net.n_agents, 1)).astype(np.float64) for _ in range(steps)]
        t0 = time.perf_counter()
        for u in a:
            np.clip(u, -consensus_v0.U_MAX, consensus_v0.U_MAX, out=u)
            model.apply(state, u, check=False)
            model.observe(state)
            obs(state.Z, state.age, state.k)
        best = min(best, time.perf_counter() - t0)
    return k * net.n_agents * steps / best


def batch_equals_singles(net, k, steps) -> bool:
    """The core's batch of k runs against k single envs, with the same seeds and actions."""
    seeds = [11 + 7 * j for j in range(k)]
    envs = [consensus_v0.parallel_env(network=net, horizon=steps) for _ in range(k)]
    for e, s in zip(envs, seeds):
        e.reset(seed=s)
    model = consensus_v0.parallel_env(network=net).model
    state = model.reset(seeds)
    model.observe(state)
    rng = np.random.default_rng(5)
    for _ in range(steps):
        u = actions(rng, (k, net.n_agents, 1))
        rewards = [e.step(dict(zip(e.agents, u[j])))[1] for j, e in enumerate(envs)]
        cost = model.apply(state, u.astype(np.float64), check=False)
        model.observe(state)
        for j, e in enumerate(envs):
            s = e.core_state
            if not (
                np.array_equal(s.X[0], state.X[j])
                and np.array_equal(s.Z[0], state.Z[j])
                and np.array_equal(s.age[0], state.age[j])
                and np.array_equal(np.array(list(rewards[j].values())), -cost[j])
            ):
                return False
    return True


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--copies", type=int, default=8, help="K")
    p.add_argument("--agents", type=int, nargs="+", default=[100, 900], help="N (one table row each)")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    k = args.copies
    for n in args.agents:
        net = network(n)
        same = batch_equals_singles(net, min(k, 4), 50)
        ss = bench_sb3(net, k, args.steps, args.repeats)
        yardstick.header(
            f"K = {k} copies, {net.describe()}; batch == singles: {same}",
            "agent-steps/s",
        )
        yardstick.row("SuperSuit SB3 vec env (yardstick)", ss, ss, ",.0f")
        yardstick.row(f"{k} parallel_env steps", bench_parallel(net, k, args.steps, args.repeats), ss, ",.0f")
        yardstick.row("native SB3 vec env", bench_sb3(net, k, args.steps, args.repeats, True), ss, ",.0f")
        yardstick.row("ConsensusVectorEnv", bench_vector(net, k, args.steps, args.repeats), ss, ",.0f")
        yardstick.row(f"core batch, R = {k}", bench_core(net, k, args.steps, args.repeats), ss, ",.0f")


if __name__ == "__main__":
    main()
