"""Wrappers for RL on ``matbp/Scheduling-v0``: normalisation and binary requests, never a change of the env.

AoI and slot costs span orders of magnitude (an agent of type A = 1.15 costs c(1) = 5 and c(50) =
9.1e8; a random policy's slot cost climbs orders of magnitude above LB), which is poison for a
neural network's inputs and for a value function's regression target.
:class:`SchedulingNormalization` holds the transforms (pure functions of arrays, JSON-serialisable,
so a loaded policy sees exactly the observations it was trained on); :class:`NormalizeScheduling`
applies them to the single env and :class:`NormalizeSchedulingVector` to the native vector env (or
any Gymnasium vector env of scheduling envs), including the ``final_obs`` of a same-step autoreset.
:class:`MultiBinaryRequests` turns the action into 0/1 requests. The fields are named as in
:class:`~matbp_envs.envs.consensus_wrappers.ConsensusNormalization`
(:mod:`matbp_envs.envs.normalization`).

Observation (``Box(0, 1, (N, 1 + n_types), float32)``; ``age_mode="none"`` keeps the env's space):

| Column   | raw          | normalised                                                        | range  |
|----------|--------------|-------------------------------------------------------------------|--------|
| 0        | AoI tau      | `"log"`: log1p(tau) / log1p(max_age); `"linear"`: tau / max_age; `"none"`: tau | [0, 1] |
| 1 + phi  | one-hot type | unchanged                                                         | {0, 1} |

``"log"`` keeps small ages (where every decision is made) well apart and still maps the cap to 1.

Action: unchanged (priority scores in ``Box(-1, 1, (N,))``).

Reward (``reward_mode``), with cost = -reward the env's slot cost and ``cost_scale`` by default
the relaxed lower bound LB (:func:`matbp_envs.theory.relaxed.relaxed_solution`) of the network:

| mode       | reward                             | objective                              |
|------------|------------------------------------|----------------------------------------|
| `"linear"` | -g(cost / cost_scale)              | preserved while cost < knee cost_scale |
| `"log"`    | -log1p(cost / cost_scale)          | changed (concave in the cost)          |
| `"none"`   | -cost (unchanged)                  | preserved                              |

g(x) = x for x <= knee and knee (1 + log(x / knee)) beyond (continuous, slope 1 at the knee,
increasing). Dividing by LB is a constant rescaling, so ``"linear"`` with ``knee=None`` is *exactly*
the env's objective, with a reward near -1 for a near-optimal policy; the knee (default 10) only
compresses catastrophic slots, which keeps the early, near-random policies from flooding the value
loss. ``"log"`` is offered for experiments; it trades a little average cost for fewer bad slots
and is *not* the paper's objective. The raw cost stays in ``info["cost"]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorWrapper
from gymnasium.vector.utils import batch_space

from matbp_envs.envs.normalization import AGE_MODES, REWARD_MODES, Normalization, resolve_normalization
from matbp_envs.envs.spec import SchedulingSpec
from matbp_envs.model import Network

__all__ = [
    "SchedulingNormalization",
    "NormalizeScheduling",
    "NormalizeSchedulingVector",
    "MultiBinaryRequests",
    "AGE_MODES",
    "REWARD_MODES",
]


# -- the transforms ------------------------------------------------------------------------------


@dataclass(frozen=True)
class SchedulingNormalization(Normalization):
    """The observation and reward transforms of :class:`NormalizeScheduling`.

    Build it with :meth:`for_env` (reads the network and the AoI cap off the env);
    :meth:`as_dict` / :meth:`from_dict` round-trip it through JSON.
    """

    max_age: int
    age_mode: str = "log"
    reward_mode: str = "linear"
    cost_scale: float = 1.0
    knee: float | None = 10.0

    def __post_init__(self) -> None:
        self.check_shared_fields()

    @classmethod
    def for_env(cls, env, **options) -> SchedulingNormalization:
        """Transforms for a scheduling env: the single env, the native vector env, a Sync/Async
        vector env of single envs, a wrapper of one of them, or the problem's
        :class:`~matbp_envs.envs.spec.SchedulingSpec` itself.

        ``options`` are the other fields; ``cost_scale`` defaults to the network's lower bound LB
        (to 1 for ``reward_mode="none"``, which does not use it).
        """
        network, max_age = _scheduling_attributes(env)
        if "cost_scale" not in options and options.get("reward_mode", "linear") != "none":
            from matbp_envs.theory.relaxed import relaxed_solution

            options["cost_scale"] = float(relaxed_solution(network).lower_bound)
        return cls(max_age=max_age, **options)

    # -- spaces --------------------------------------------------------------------------------

    def observation_space(self, space: spaces.Box) -> spaces.Box:
        """The transformed single-env space (shape (N, 1 + n_types)) of the env's ``space``."""
        if self.age_mode == "none":
            return space
        return spaces.Box(0.0, 1.0, space.shape, np.float32)

    # -- transforms ----------------------------------------------------------------------------

    def observation(self, obs: np.ndarray) -> np.ndarray:
        """Transform observations of shape (..., N, 1 + n_types); returns a new float32 array."""
        out = np.array(obs, dtype=np.float32, copy=True)
        out[..., 0] = self.age(out[..., 0])
        return out


def _scheduling_attributes(env) -> tuple[Network, int]:
    if isinstance(env, SchedulingSpec):
        return env.network, env.max_age
    base = env.unwrapped
    network = getattr(base, "network", None)
    max_age = getattr(base, "max_age", None)
    if network is None and hasattr(base, "get_attr"):  # SyncVectorEnv / AsyncVectorEnv of envs
        network, max_age = base.get_attr("network")[0], base.get_attr("max_age")[0]
    if network is None or max_age is None:
        raise TypeError(
            f"{env} is not a scheduling env (no network / max_age attributes); pass "
            "normalization=SchedulingNormalization(...) explicitly"
        )
    return network, int(max_age)


# -- the wrappers --------------------------------------------------------------------------------


class NormalizeScheduling(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """``matbp/Scheduling-v0`` behind :class:`SchedulingNormalization` (a Gymnasium env).

    ```python
    import gymnasium as gym, matbp_envs
    from matbp_envs.envs.scheduling_wrappers import NormalizeScheduling
    env = NormalizeScheduling(gym.make("matbp/Scheduling-v0", n_agents=10), knee=None)
    ```

    Args:
        env: a ``matbp/Scheduling-v0`` env (possibly wrapped).
        normalization: the transforms; default ``SchedulingNormalization.for_env(env, **options)``.

    Actions and dynamics are the env's; observations and rewards are transformed as documented in
    the module; ``info["cost"]`` holds the raw slot cost.

    The wrapper records its transforms (as the dict of ``SchedulingNormalization.as_dict``, which
    ``normalization`` also accepts) in the env's spec, so ``gym.make(env.spec)`` rebuilds it with
    the same transforms and Gymnasium's ``check_env`` can recreate it.
    """

    def __init__(self, env: gym.Env, normalization: SchedulingNormalization | dict | None = None, **options):
        normalization = resolve_normalization(SchedulingNormalization, env, normalization, options)
        gym.utils.RecordConstructorArgs.__init__(self, normalization=normalization.as_dict())
        gym.Wrapper.__init__(self, env)
        self.normalization = normalization
        self.observation_space = self.normalization.observation_space(env.observation_space)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self.normalization.observation(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return (self.normalization.observation(obs), self.normalization.reward(reward), terminated, truncated, info)


class NormalizeSchedulingVector(VectorWrapper, gym.utils.RecordConstructorArgs):
    """:class:`NormalizeScheduling` for a vector env (native or Sync/Async of scheduling envs).

    Observations of shape (K, N, 1 + n_types) are transformed in one numpy call; with same-step
    autoreset the ``info["final_obs"]`` entries are transformed too (they feed value bootstrapping
    at truncation). Rewards of a next-step autoreset's reset step are 0 and stay 0.
    """

    def __init__(self, env, normalization: SchedulingNormalization | dict | None = None, **options):
        normalization = resolve_normalization(SchedulingNormalization, env, normalization, options)
        gym.utils.RecordConstructorArgs.__init__(self, normalization=normalization.as_dict())
        VectorWrapper.__init__(self, env)
        self.normalization = normalization
        self.single_observation_space = self.normalization.observation_space(env.single_observation_space)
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
        return (self.normalization.observation(obs), self.normalization.reward(rewards), terminated, truncated, info)


class MultiBinaryRequests(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Actions as `MultiBinary(N)` requests; above C requests, the largest AoIs are sent.

    A request becomes score 1, no request score -1, so the env's tie rule (larger AoI first, then
    random) does the projection.
    """

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ActionWrapper.__init__(self, env)
        self.action_space = spaces.MultiBinary(env.action_space.shape[0])

    def action(self, action):
        a = np.asarray(action)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {a.shape}")
        if not np.all((a == 0) | (a == 1)):
            raise ValueError("MultiBinary action must contain only 0 and 1")
        return np.where(a == 1, np.float32(1.0), np.float32(-1.0))
