"""The yardstick of the benchmarks: the same point written as a plain batched numpy loop.

MATB-P from the relaxed solution (request at tau > kappa, at tau = kappa with probability eta), the
C oldest requests by ``np.argpartition`` (random tie-break), erasures from ``rng.random``, the AoI
update and its cost; for the game also the decoder, the MFE control and one ``rng.normal`` per agent
and slot. One generator for the whole batch (so a run's draws depend on the batch it is in, which
the core avoids), no block-drawn streams, no fast paths. It shares the model's parameters
(thresholds, cost table, MFE gains) with the core, none of its code.
"""

from __future__ import annotations

import time

import numpy as np

from matbp_envs import relaxed_solution
from matbp_envs.theory.aoi import cost, default_max_age
from matbp_envs.theory.mfe import mean_field_equilibrium


def per_agent(network, values) -> np.ndarray:
    """One entry per agent (agents are ordered by type) from one value per type."""
    return np.repeat(np.asarray(values, dtype=float), network.counts)


def simulate(network, runs: int, slots: int, game: bool = False, seed: int = 0) -> tuple[float, float]:
    """(agent-slots per second, mean cost per agent and slot) of ``runs`` runs of ``slots`` slots."""
    R, N, C, p = runs, network.n_agents, network.capacity, network.erasure_prob
    sol = relaxed_solution(network)
    kappa, eta = per_agent(network, sol.thresholds), per_agent(network, sol.boundary_prob)
    max_age = default_max_age(network.types)
    table = np.concatenate([cost(t, np.arange(max_age + 1)) for t in network.types])
    offset = network.type_index * (max_age + 1)
    rng = np.random.default_rng(seed)
    if game:
        if any(t.A.shape != (1, 1) or t.B.shape != (1, 1) for t in network.types):
            raise ValueError("the yardstick game takes scalar types (n = m = 1)")
        mfe = mean_field_equilibrium(network, slots)
        types = network.types
        a, b, q, r = (per_agent(network, [getattr(t, f)[0, 0] for t in types]) for f in ("A", "B", "Q", "R"))
        sd, s0 = (per_agent(network, [np.sqrt(getattr(t, f)[0, 0]) for t in types]) for f in ("C_W", "x0_cov"))
        x0 = per_agent(network, [t.x0_mean[0] for t in types])
        k1 = per_agent(network, [g.K_1[0, 0] for g in mfe.gains])
        off = mfe.offsets[:, network.type_index, 0]
        x = x0 + s0 * rng.normal(size=(R, N))
        z, u = np.broadcast_to(x0, (R, N)).copy(), np.zeros((R, N))
    age = np.zeros((R, N), dtype=np.int64)
    rows = np.arange(R)[:, None]
    total = 0.0
    start = time.perf_counter()
    for k in range(slots):
        if not game:
            total += table[offset + age].sum()
        request = (age > kappa) | ((age == kappa) & (rng.random((R, N)) < eta))
        key = np.where(request, age + rng.random((R, N)), -1.0)
        sent = np.zeros((R, N), dtype=bool)
        sent[rows, np.argpartition(key, N - C, axis=1)[:, N - C :]] = True
        delivered = sent & request & (rng.random((R, N)) >= p)
        age = np.where(delivered, 0, np.minimum(age + 1, max_age))
        if game:
            if k:  # at slot 0 the decoder holds its prior
                z = a * z + b * u
            z = np.where(delivered, x, z)
            u = -k1 * z - off[k]
            total += (q * (x - x.mean(axis=1, keepdims=True)) ** 2 + r * u**2).sum()
            x = a * x + b * u + sd * rng.normal(size=(R, N))
    elapsed = time.perf_counter() - start
    return R * N * slots / elapsed, total / (R * N * slots)


def header(title: str, label: str = "") -> None:
    """A table's title and column names: label, figure, yardstick, ratio (figure / yardstick)."""
    print(f"\n{title}\n  {label:<36} {'figure':>10} | {'yardstick':>10} | ratio")


def row(label: str, figure: float, stick: float, fmt: str = ",.1f") -> None:
    print(f"  {label:<36} {figure:>10{fmt}} | {stick:>10{fmt}} | {figure / stick:>6.3f}")
