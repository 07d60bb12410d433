"""What the normalisation wrappers of both envs share: the AoI and reward transforms, dict I/O.

:class:`~matbp_envs.envs.scheduling_wrappers.SchedulingNormalization` and
:class:`~matbp_envs.envs.consensus_wrappers.ConsensusNormalization` name the same ideas alike and
apply them through the functions here:

| field         | transform                                                                  |
|---------------|----------------------------------------------------------------------------|
| `max_age`     | the AoI cap of the env                                                     |
| `age_mode`    | AoI tau: `"log"` log1p(tau) / log1p(max_age), `"linear"` tau / max_age, `"none"` tau |
| `reward_mode` | `"linear"` -g(cost / cost_scale), `"log"` -log1p(cost / cost_scale), `"none"` -cost |
| `cost_scale`  | the cost that maps to a reward of -1                                       |
| `knee`        | g(x) = x up to the knee, knee (1 + log(x / knee)) beyond; None: g(x) = x   |

g is continuous, increasing and of slope 1 at the knee: dividing by ``cost_scale`` keeps the
env's objective, and the knee only compresses catastrophic slots, which keeps early, near-random
policies from flooding a value function's loss.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from matbp_envs.model import check_choice, check_int, check_real
from matbp_envs.model.numerics import log, log1p

__all__ = [
    "AGE_MODES",
    "REWARD_MODES",
    "Normalization",
    "normalize_age",
    "soft_knee",
    "normalize_reward",
    "resolve_normalization",
]

AGE_MODES = ("log", "linear", "none")
REWARD_MODES = ("linear", "log", "none")


def normalize_age(tau: np.ndarray, mode: str, max_age: int) -> np.ndarray:
    """The AoI column transformed by ``mode`` (float32; ages above ``max_age`` count as ``max_age``)."""
    tau = np.asarray(tau, dtype=np.float32)
    if mode == "none":
        return tau.copy()
    tau = np.clip(tau, 0.0, max_age)
    if mode == "log":
        return (log1p(tau) / log1p(max_age)).astype(np.float32)
    return tau / np.float32(max_age)


def soft_knee(x: np.ndarray, knee: float | None) -> np.ndarray:
    """g(x) = x for x <= knee, knee (1 + log(x / knee)) beyond; the identity for ``knee=None``."""
    x = np.asarray(x, dtype=np.float64)
    if knee is None:
        return x
    return np.where(x <= knee, x, knee * (1.0 + log(np.maximum(x, knee) / knee)))


def normalize_reward(reward, mode: str, cost_scale: float, knee: float | None):
    """Env rewards (-cost), a scalar or an array, transformed by ``mode``; 0 stays 0."""
    r = np.asarray(reward, dtype=np.float64)
    if mode == "none":
        out = r.copy()
    else:
        x = np.maximum(-r, 0.0) / cost_scale
        out = -log1p(x) if mode == "log" else -soft_knee(x, knee)
    return float(out) if np.ndim(reward) == 0 else out


class Normalization:
    """Base of the frozen normalisation dataclasses: the checks of the shared fields and JSON I/O.

    ``as_dict()`` gives a JSON-able dict (tuples as lists) and ``from_dict(d)`` rebuilds the object;
    a key that is not a field is a ``ValueError`` (a saved normalisation is never half read).
    """

    def check_shared_fields(self) -> None:
        """Validate and normalise ``max_age``, ``age_mode``, ``reward_mode``, ``cost_scale``, ``knee``."""
        object.__setattr__(self, "max_age", check_int("max_age", self.max_age, 1))
        check_choice("age_mode", self.age_mode, AGE_MODES)
        check_choice("reward_mode", self.reward_mode, REWARD_MODES)
        object.__setattr__(self, "cost_scale", check_real("cost_scale", self.cost_scale, 0.0, open_lo=True))
        if self.knee is not None:
            object.__setattr__(self, "knee", check_real("knee", self.knee, 0.0, open_lo=True))

    def age(self, tau: np.ndarray) -> np.ndarray:
        return normalize_age(tau, self.age_mode, self.max_age)

    def reward(self, reward):
        """Transform env rewards (-cost), a scalar or an array (see the module docstring)."""
        return normalize_reward(reward, self.reward_mode, self.cost_scale, self.knee)

    def as_dict(self) -> dict[str, Any]:
        return {
            f.name: (list(v) if isinstance(v, tuple) else v)
            for f in dataclasses.fields(self)
            for v in [getattr(self, f.name)]
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"{cls.__name__}.from_dict: unknown fields {unknown}; the fields are {sorted(names)}")
        return cls(**data)


def resolve_normalization(cls, env, normalization, options: dict[str, Any]):
    """``normalization`` if given (a ``cls`` or its ``as_dict()``), else ``cls.for_env(env, **options)``."""
    if normalization is None:
        return cls.for_env(env, **options)
    if options:
        raise ValueError(f"give a normalization or its options, not both (got {sorted(options)})")
    if isinstance(normalization, dict):
        return cls.from_dict(normalization)
    if not isinstance(normalization, cls):
        raise TypeError(f"normalization must be a {cls.__name__} or its as_dict(), got {type(normalization).__name__}")
    return normalization
