"""Trained SB3 scheduling policies as reference-style schedulers (``matbp evaluate --policies sb3:PATH``).

A policy trained by ``train/scheduling_ppo.py`` is saved as ``NAME.zip`` (SB3's format) with a JSON
sidecar ``NAME.json`` that describes the network, the env (horizon, AoI cap) and the normalisation
wrapper it was trained behind, so it can be rebuilt without the training script:

```json
{"format": "matbp-sb3-scheduling/1", "algorithm": "PPO", "env_id": "matbp/Scheduling-v0",
 "network": {"types": [{"A": [[0.5]], "B": ..., "share": 0.333, "name": "A=0.5"}, ...],
             "counts": [4, 3, 3], "capacity": 3, "erasure_prob": 0.2},
 "env": {"horizon": 500, "max_age": 790},
 "normalization": {"max_age": 790, "obs_mode": "log", "reward_mode": "bound",
                   "scale": 16.09, "knee": 10.0},
 "training": {...}, "evaluation": {...}, "versions": {...}}
```

:func:`load_sb3_scheduler` returns a :class:`~matbp_envs.policies.schedulers.Scheduler`: it runs
the policy deterministically on the (normalised) observation the env would emit for the given
ages, so the harness and the CLI evaluate it exactly like MATB-P or the Whittle index.
:func:`make_env_from_sidecar` rebuilds the (wrapped) training env.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from matbp_envs.core.observations import SchedulingObservation
from matbp_envs.integrations.artifacts import (model_path, network_from_dict, network_to_dict, package_versions,
                                           read_sidecar_json, sb3_algorithm, sidecar_path, trained_network,
                                           write_json)
from matbp_envs.model import Network
from matbp_envs.policies.schedulers import Scheduler

__all__ = ["SIDECAR_FORMAT", "network_to_dict", "network_from_dict", "sidecar_path", "write_sidecar",
           "read_sidecar", "SB3Scheduler", "load_sb3_scheduler", "make_env_from_sidecar"]

SIDECAR_FORMAT = "matbp-sb3-scheduling/1"
def write_sidecar(path, network: Network, max_age: int, horizon: int, normalization=None,
                  algorithm: str = "PPO", **extra) -> Path:
    """Write the sidecar of the model saved at ``path``; ``extra`` entries are stored as given."""
    data = {"format": SIDECAR_FORMAT, "algorithm": algorithm, "env_id": "matbp/Scheduling-v0",
            "network": network_to_dict(network), "env": {"horizon": int(horizon), "max_age": int(max_age)},
            "normalization": None if normalization is None else normalization.as_dict(),
            **extra, "versions": package_versions()}
    return write_json(sidecar_path(path), data)


def read_sidecar(path) -> dict[str, Any]:
    return read_sidecar_json(path, SIDECAR_FORMAT, "train/scheduling_ppo.py")


class SB3Scheduler(Scheduler):
    """A trained SB3 policy behind the :class:`Scheduler` interface (deterministic actions).

    ``scores(age, rngs)`` builds the observations the env emits for ``age`` (AoI column and type
    one-hot; ages above the training AoI cap are clipped to it), applies the training
    normalisation, and returns the policy's mean action clipped to [-1, 1] as float32 (R, N).
    ``rngs`` is not used.
    """

    def __init__(self, model, network: Network, meta: dict[str, Any], max_age: int | None = None,
                 name: str = "sb3"):
        super().__init__(network, max_age)
        from matbp_envs.envs.scheduling_wrappers import SchedulingNormalization

        self.model = model
        self.meta = meta
        self.name = name
        self.train_max_age = int(meta["env"]["max_age"])
        norm = meta.get("normalization")
        self.normalization = None if norm is None else SchedulingNormalization.from_dict(norm)
        n, k = network.n_agents, network.n_types
        self._obs = SchedulingObservation(network)
        expected = tuple(model.observation_space.shape)
        if expected != self._obs.template.shape:
            raise ValueError(f"the policy expects observations of shape {expected}, the network gives "
                             f"{self._obs.template.shape} (N = {n}, {k} types)")

    def observation(self, age: np.ndarray) -> np.ndarray:
        obs = self._obs(np.minimum(age, self.train_max_age))
        return obs if self.normalization is None else self.normalization.observation(obs)

    def scores(self, age, rngs=None):
        actions, _ = self.model.predict(self.observation(age), deterministic=True)
        actions = np.asarray(actions, dtype=np.float32).reshape(np.shape(age))
        return np.clip(np.nan_to_num(actions, nan=-1.0), -1.0, 1.0)


def load_sb3_scheduler(path, network: Network | None = None, max_age: int | None = None,
                       device: str = "cpu") -> SB3Scheduler:
    """Load ``PATH.zip`` (+ ``PATH.json``) as a scheduler for ``network`` (default: the training one).

    A network other than the training one (same N and number of types) is allowed, with a warning:
    the policy then generalises, or not. Errors (missing files, mismatched shapes, SB3 missing) are
    ``ValueError`` s with one-line messages, so the CLI can report them.
    """
    zip_path = model_path(path)
    if not zip_path.is_file():
        raise ValueError(f"no SB3 model at {zip_path}")
    meta = read_sidecar(zip_path)
    network = trained_network(meta, network, "policy")
    model = sb3_algorithm(meta.get("algorithm", "PPO")).load(str(zip_path), device=device)
    return SB3Scheduler(model, network, meta, max_age, name=f"sb3:{path}")


def make_env_from_sidecar(path, num_envs: int | None = None, **overrides):
    """Rebuild the training env: the single env (``num_envs=None``) or the native vector env,
    behind the normalisation wrapper recorded in the sidecar."""
    from matbp_envs.envs.scheduling_v0 import SchedulingEnv
    from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
    from matbp_envs.envs.scheduling_wrappers import (NormalizeScheduling, NormalizeSchedulingVector,
                                          SchedulingNormalization)

    meta = read_sidecar(path)
    kwargs = dict(network=network_from_dict(meta["network"]), horizon=meta["env"]["horizon"],
                  max_age=meta["env"]["max_age"])
    kwargs.update(overrides)
    env = SchedulingEnv(**kwargs) if num_envs is None else SchedulingVectorEnv(num_envs=num_envs, **kwargs)
    norm = meta.get("normalization")
    if norm is None:
        return env
    norm = SchedulingNormalization.from_dict(norm)
    return NormalizeScheduling(env, norm) if num_envs is None else NormalizeSchedulingVector(env, norm)
