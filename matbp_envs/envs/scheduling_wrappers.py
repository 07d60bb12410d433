"""Normalisation for RL on ``matbp/Scheduling-v0``: wrappers, never a change of the env itself.

AoI and slot costs span orders of magnitude (an agent of type A = 1.15 costs ~1 at tau = 0 and ~1e6
at tau = 50; a random policy's slot cost reaches 1e5 x LB), which is poison for a neural network's
inputs and for a value function's regression target. :class:`SchedulingNormalization` holds the two
transforms; :class:`NormalizeScheduling` applies them to the single env and
:class:`NormalizeSchedulingVector` to the native vector env (or any Gymnasium vector env of
scheduling envs), including the ``final_obs`` of a same-step autoreset.

Observation (``obs_mode``):

| mode       | column 0 (AoI tau)                 | range  |
|------------|------------------------------------|--------|
| `"log"`    | log1p(tau) / log1p(max_age)        | [0, 1] |
| `"linear"` | tau / max_age                      | [0, 1] |
| `"none"`   | tau (unchanged)                    | [0, max_age] |

The one-hot type columns are kept as they are, so the observation space becomes
``Box(0, 1, (N, 1 + n_types), float32)``. ``"log"`` keeps small ages (where every decision is made)
well apart and still maps the cap to 1.

Reward (``reward_mode``), with cost = -reward the env's slot cost and LB the relaxed lower bound
(:func:`matbp_envs.theory.relaxed.relaxed_solution`) of the network:

| mode       | reward                             | objective                      |
|------------|------------------------------------|--------------------------------|
| `"bound"`  | -g(cost / LB)                      | preserved while cost < knee LB |
| `"log"`    | -log1p(cost / LB)                  | changed (concave in the cost)  |
| `"none"`   | -cost (unchanged)                  | preserved                      |

g(x) = x for x <= knee and knee (1 + log(x / knee)) beyond (continuous, slope 1 at the knee,
increasing). Dividing by LB is a constant rescaling, so ``"bound"`` with ``knee=None`` is *exactly*
the env's objective, with a reward near -1 for a near-optimal policy; the knee (default 10:
MATB-P's slot costs exceed 4 LB in 1% of slots at N = 10) only compresses catastrophic slots, which
keeps the early, near-random policies from flooding the value loss. ``"log"`` is offered for
experiments; it trades a little average cost for fewer bad slots and is *not* the paper's
objective. The raw cost stays in ``info["cost"]``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorWrapper
from gymnasium.vector.utils import batch_space

from matbp_envs.model import Network
from matbp_envs.theory.aoi import default_max_age

__all__ = ["SchedulingNormalization", "NormalizeScheduling", "NormalizeSchedulingVector",
           "OBS_MODES", "REWARD_MODES"]

OBS_MODES = ("log", "linear", "none")
REWARD_MODES = ("bound", "log", "none")


@dataclass(frozen=True)
class SchedulingNormalization:
    """The observation and reward transforms (pure functions of arrays), serialisable to a dict.

    Build it with :meth:`for_network`; :meth:`as_dict` / :meth:`from_dict` round-trip it through
    JSON (the SB3 sidecar stores it, so a loaded policy sees the observations it was trained on).
    """

    max_age: int
    obs_mode: str = "log"
    reward_mode: str = "bound"
    scale: float = 1.0          # LB for the "bound" and "log" modes
    knee: float | None = 10.0

    def __post_init__(self) -> None:
        if self.obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {self.obs_mode!r}")
        if self.reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode must be one of {REWARD_MODES}, got {self.reward_mode!r}")
        if isinstance(self.max_age, bool) or not isinstance(self.max_age, (int, np.integer)) \
                or self.max_age < 1:
            raise ValueError(f"max_age must be an integer >= 1, got {self.max_age!r}")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale must be finite and > 0, got {self.scale}")
        if self.knee is not None and not (np.isfinite(self.knee) and self.knee > 0):
            raise ValueError(f"knee must be None or finite and > 0, got {self.knee}")
        object.__setattr__(self, "max_age", int(self.max_age))
        object.__setattr__(self, "scale", float(self.scale))
        if self.knee is not None:
            object.__setattr__(self, "knee", float(self.knee))

    @classmethod
    def for_network(cls, network: Network, max_age: int | None = None, obs_mode: str = "log",
                    reward_mode: str = "bound", knee: float | None = 10.0) -> "SchedulingNormalization":
        """Transforms for ``network`` (LB as the reward scale; AoI cap as the env chooses it)."""
        max_age = default_max_age(network.types) if max_age is None else int(max_age)
        scale = 1.0
        if reward_mode in ("bound", "log"):
            from matbp_envs.theory.relaxed import relaxed_solution

            scale = float(relaxed_solution(network).lower_bound)
        return cls(max_age=max_age, obs_mode=obs_mode, reward_mode=reward_mode, scale=scale,
                   knee=knee)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "SchedulingNormalization":
        return cls(**{k: data[k] for k in ("max_age", "obs_mode", "reward_mode", "scale", "knee")
                      if k in data})

    # -- transforms ------------------------------------------------------------------------------

    def observation_space(self, space: spaces.Box) -> spaces.Box:
        """The transformed single-env space (shape (N, 1 + n_types))."""
        if self.obs_mode == "none":
            return space
        return spaces.Box(0.0, 1.0, space.shape, np.float32)

    def observation(self, obs: np.ndarray) -> np.ndarray:
        """Transform observations of shape (..., N, 1 + n_types); returns a new float32 array."""
        out = np.array(obs, dtype=np.float32, copy=True)
        if self.obs_mode == "none":
            return out
        tau = np.clip(out[..., 0], 0.0, self.max_age)
        if self.obs_mode == "log":
            out[..., 0] = np.log1p(tau) / np.float32(np.log1p(self.max_age))
        else:
            out[..., 0] = tau / np.float32(self.max_age)
        return out

    def reward(self, reward):
        """Transform env rewards (-cost), a scalar or an array; 0 stays 0."""
        r = np.asarray(reward, dtype=np.float64)
        if self.reward_mode == "none":
            out = r.copy()
        else:
            x = np.maximum(-r, 0.0) / self.scale
            if self.reward_mode == "log":
                out = -np.log1p(x)
            elif self.knee is None:
                out = -x
            else:
                k = self.knee
                out = -np.where(x <= k, x, k * (1.0 + np.log(np.maximum(x, k) / k)))
        return float(out) if np.ndim(reward) == 0 else out


def _scheduling_attrs(env) -> tuple[Network, int]:
    base = env.unwrapped
    network = getattr(base, "network", None)
    max_age = getattr(base, "max_age", None)
    if network is None and hasattr(base, "get_attr"):  # SyncVectorEnv / AsyncVectorEnv of envs
        network, max_age = base.get_attr("network")[0], base.get_attr("max_age")[0]
    if network is None or max_age is None:
        raise TypeError(f"{env} is not a scheduling env (no network / max_age attributes); pass "
                        "normalization=SchedulingNormalization(...) explicitly")
    return network, int(max_age)


def _normalization(env, normalization, kwargs) -> SchedulingNormalization:
    if normalization is not None:
        if kwargs:
            raise TypeError("give either normalization or its keyword arguments, not both")
        return normalization
    network, max_age = _scheduling_attrs(env)
    return SchedulingNormalization.for_network(network, max_age, **kwargs)


class NormalizeScheduling(gym.Wrapper):
    """Normalised observations and rewards for the single ``matbp/Scheduling-v0`` env.

    ``NormalizeScheduling(env, obs_mode="log", reward_mode="bound", knee=10.0)`` or
    ``NormalizeScheduling(env, normalization=SchedulingNormalization(...))``; see the module
    docstring for the transforms. Actions and dynamics are untouched; ``info["cost"]`` is raw.
    """

    def __init__(self, env: gym.Env, normalization: SchedulingNormalization | None = None, **kwargs):
        super().__init__(env)
        self.normalization = _normalization(env, normalization, kwargs)
        self.observation_space = self.normalization.observation_space(env.observation_space)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self.normalization.observation(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return (self.normalization.observation(obs), self.normalization.reward(reward),
                terminated, truncated, info)


class NormalizeSchedulingVector(VectorWrapper):
    """:class:`NormalizeScheduling` for a vector env (native or Sync/Async of scheduling envs).

    Observations of shape (K, N, 1 + n_types) are transformed in one numpy call; with same-step
    autoreset the ``info["final_obs"]`` entries are transformed too (they feed value bootstrapping
    at truncation). Rewards of a next-step autoreset's reset step are 0 and stay 0.
    """

    def __init__(self, env, normalization: SchedulingNormalization | None = None, **kwargs):
        super().__init__(env)
        self.normalization = _normalization(env, normalization, kwargs)
        self.single_observation_space = self.normalization.observation_space(
            env.single_observation_space)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._same_step = env.metadata.get("autoreset_mode") == AutoresetMode.SAME_STEP

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self.normalization.observation(obs), info

    def step(self, actions):
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        if self._same_step and "final_obs" in info:
            final = info["final_obs"].copy()
            for j in np.flatnonzero(info["_final_obs"]):
                final[j] = self.normalization.observation(final[j])
            info = dict(info)
            info["final_obs"] = final
        return (self.normalization.observation(obs), self.normalization.reward(rewards),
                terminated, truncated, info)
