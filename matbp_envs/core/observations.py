"""The observations the envs give, built from core state: one implementation for the envs and
for the loaders of trained policies, which rebuild them from the harness's arrays.

Both observations end with the agent's type as a one-hot over the network's types.
"""

from __future__ import annotations

import numpy as np

from matbp_envs.model import Network

__all__ = ["type_one_hot", "SchedulingObservation", "ConsensusObservation"]


def type_one_hot(network: Network, lead: int = 0) -> np.ndarray:
    """float32 (N, lead + n_types): zeros, with a one in column ``lead + type`` of each agent's row."""
    out = np.zeros((network.n_agents, lead + network.n_types), dtype=np.float32)
    out[np.arange(network.n_agents), lead + network.type_index] = 1.0
    return out


class SchedulingObservation:
    """``matbp/Scheduling-v0``'s observation: per agent ``[AoI, one-hot type]``, float32.

    ``obs(age)`` takes ages of shape (..., N) and returns (..., N, 1 + n_types).
    """

    def __init__(self, network: Network):
        self.template = type_one_hot(network, lead=1)

    def __call__(self, age: np.ndarray) -> np.ndarray:
        age = np.asarray(age)
        if age.ndim == 1:  # one env: a plain copy is several times cheaper than a broadcast
            obs = self.template.copy()
        else:
            obs = np.empty(age.shape + self.template.shape[1:], dtype=np.float32)
            obs[...] = self.template
        obs[..., 0] = age
        return obs


class ConsensusObservation:
    """``consensus_v0``'s observation: per agent ``[Z (clipped to +-z_max), AoI, k / horizon,
    one-hot type]``, float32.

    ``obs(z, age, k)`` takes Z of shape (..., N, n) and ages (..., N), and returns
    (..., N, n + 2 + n_types).
    """

    def __init__(self, network: Network, state_dim: int, horizon: int, z_max: float):
        self.n = state_dim
        self.horizon = horizon
        self.z_max = z_max
        self.template = type_one_hot(network, lead=state_dim + 2)

    def __call__(self, z: np.ndarray, age: np.ndarray, k: int) -> np.ndarray:
        z, n = np.asarray(z), self.n
        if z.ndim == 2:
            obs = self.template.copy()
        else:
            obs = np.empty(z.shape[:-1] + self.template.shape[1:], dtype=np.float32)
            obs[...] = self.template
        np.clip(z, -self.z_max, self.z_max, out=obs[..., :n], casting="same_kind")
        obs[..., n] = age
        obs[..., n + 1] = k / self.horizon
        return obs
