"""Whittle index of the AoI bandit on the erasure channel (docs/theory.md §4.3)."""

from __future__ import annotations

import numpy as np

from matbp_envs.model import AgentType
from matbp_envs.theory.aoi import cost_table

__all__ = ["whittle_index"]


def whittle_index(agent_type: AgentType, p: float, max_age: int) -> np.ndarray:
    """W(tau) for tau = 0 .. max_age: the price at which thresholds tau and tau + 1 tie.

    With a = 1/(1-p):  W(tau) = [S(tau+1)(tau + a) - S(tau)(tau + 1 + a)] / a.
    """
    a = 1.0 / (1.0 - p)
    S = cost_table(agent_type, p, max_age + 1).S
    tau = np.arange(max_age + 1)
    return (S[1:] * (tau + a) - S[:-1] * (tau + 1 + a)) / a
