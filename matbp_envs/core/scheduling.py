"""The batched scheduling step: R independent runs of N agents as (R, N) arrays.

One slot (paper-notes section 1): the slot costs c(tau_k); the BS turns priority scores into at most
C attempts; each attempt is erased with probability p; tau_{k+1} = 0 after a delivery, else
min(tau_k + 1, max_age). Every face (Gymnasium env, PettingZoo env, harness) steps through here.

Randomness: run r draws only from its own generator ``rngs[r]``, and how much it draws depends only
on its own state, so a run's trajectory does not depend on which other runs share its batch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from matbp_envs.model import Network
from matbp_envs.scheduling.aoi import cost, default_max_age

__all__ = ["SchedulingModel", "SlotOutcome", "select_attempts"]

_SCORE_BITS = 30  # bit patterns of float32 scores in (0, 1] are < 2**30


def select_attempts(scores: np.ndarray, age: np.ndarray, capacity: int | None,
                    rngs: Sequence[np.random.Generator], age_bits: int = 11) -> np.ndarray:
    """Agents with score > 0 request; if more than ``capacity`` do, send the C highest scores.

    Ties go to the larger AoI, then to the run's RNG. ``scores`` is float32 in [-1, 1]; ``age`` is
    an integer array below 2**age_bits. Returns the boolean (R, N) mask of attempts.
    """
    request = scores > 0
    if capacity is None:
        return request
    over = np.flatnonzero(request.sum(axis=1) > capacity)
    if over.size == 0:
        return request
    send = request.copy()
    n = scores.shape[1]
    rand_bits = 64 - _SCORE_BITS - age_bits
    # One uint64 key orders (score, age, random bits) lexicographically; exact residual ties are
    # resolved below, so the tie-break stays exactly uniform.
    bits = scores[over].view(np.uint32).astype(np.uint64)
    rand = np.stack([rngs[r].integers(0, 1 << rand_bits, size=n, dtype=np.uint64) for r in over])
    key = (bits << np.uint64(64 - _SCORE_BITS)) | (age[over].astype(np.uint64) << np.uint64(rand_bits)) | rand
    key[~request[over]] = 0
    part = np.argpartition(key, n - capacity, axis=1)
    sorted_key = np.take_along_axis(key, part, axis=1)
    kth = sorted_key[:, n - capacity]
    rows = np.zeros((over.size, n), dtype=bool)
    np.put_along_axis(rows, part[:, n - capacity:], True, axis=1)
    for j in np.flatnonzero(sorted_key[:, : n - capacity].max(axis=1) == kth):
        tied = np.flatnonzero(key[j] == kth[j])
        need = capacity - int((key[j] > kth[j]).sum())
        rows[j] = key[j] > kth[j]
        rows[j, rngs[over[j]].choice(tied, size=need, replace=False)] = True
    send[over] = rows
    return send


@dataclass(frozen=True)
class SlotOutcome:
    """What one slot did, per run (arrays of shape (R,)) and per agent (masks of shape (R, N))."""

    cost: np.ndarray        # mean c(tau_k) over agents
    requests: np.ndarray    # agents with score > 0
    attempts: np.ndarray    # packets sent
    deliveries: np.ndarray  # packets not erased
    saturated: np.ndarray   # agents whose AoI sits at max_age after the slot
    sent: np.ndarray
    delivered: np.ndarray


class SchedulingModel:
    """Precomputed arrays of one network for the batched step.

    Args:
        network: the :class:`~matbp_envs.model.Network`.
        max_age: AoI cap (default: the largest tau <= 1000 with c(tau) <= 1e100 for every type).
        enforce_capacity: False runs the relaxed problem (any number of attempts per slot).
    """

    def __init__(self, network: Network, max_age: int | None = None, enforce_capacity: bool = True):
        if max_age is None:
            max_age = default_max_age(network.types)
        if isinstance(max_age, bool) or not isinstance(max_age, (int, np.integer)):
            raise TypeError(f"max_age must be an integer, got {max_age!r}")
        if not (1 <= max_age < 1 << 16):
            raise ValueError(f"max_age must be in [1, 65535], got {max_age}")
        table = np.stack([cost(t, np.arange(max_age + 1)) for t in network.types])
        if not np.all(table <= 1e300):
            raise ValueError(f"max_age = {max_age} is too large: c(max_age) overflows for some type; "
                             f"use at most {default_max_age(network.types)}")
        self.network = network
        self.max_age = int(max_age)
        self.enforce_capacity = bool(enforce_capacity)
        self.capacity = network.capacity if enforce_capacity else None
        self.n_agents = network.n_agents
        self.type_index = network.type_index
        self.cost_table = table
        self._flat_cost = table.reshape(-1)
        self._offset = self.type_index * (self.max_age + 1)
        self._age_bits = max(1, self.max_age.bit_length())

    def initial_age(self, n_runs: int = 1) -> np.ndarray:
        return np.zeros((n_runs, self.n_agents), dtype=np.int64)

    def slot_cost(self, age: np.ndarray) -> np.ndarray:
        """c(tau) of every agent, shape of ``age``."""
        return self._flat_cost[self._offset + age]

    def step(self, age: np.ndarray, scores: np.ndarray,
             rngs: Sequence[np.random.Generator]) -> tuple[np.ndarray, SlotOutcome]:
        """Advance every run one slot. Pure: returns the next ages and the outcome."""
        n = self.n_agents
        costs = self.slot_cost(age).mean(axis=1)
        sent = select_attempts(scores, age, self.capacity, rngs, self._age_bits)
        erased = np.stack([rng.random(n) for rng in rngs]) < self.network.erasure_prob
        delivered = sent & ~erased
        next_age = np.minimum(age + 1, self.max_age)
        next_age[delivered] = 0
        outcome = SlotOutcome(
            cost=costs, requests=(scores > 0).sum(axis=1), attempts=sent.sum(axis=1),
            deliveries=delivered.sum(axis=1), saturated=(next_age == self.max_age).sum(axis=1),
            sent=sent, delivered=delivered)
        return next_age, outcome
