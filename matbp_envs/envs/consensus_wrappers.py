"""Wrappers for RL on ``consensus_v0``: normalisation, never a change of the env itself.

The raw per-agent observation of :class:`~matbp_envs.envs.consensus_v0.ConsensusEnv` is
``[Z (n), AoI, k/horizon, one-hot type]`` and its action is the control U in
``Box(-u_max, u_max)`` with ``u_max`` = 1e4, while useful controls are a few units and Z a few tens.
A neural policy needs Z scaled, the action rescaled, and a reward on a sane scale.
:class:`ConsensusNormalization` holds the transforms (pure functions of arrays, JSON-serialisable,
so a loaded policy sees exactly the observations it was trained on); :class:`NormalizeConsensus`
applies them to the parallel env and :class:`NormalizeConsensusVector` to its native vector env. The fields are named as in
:class:`~matbp_envs.envs.scheduling_wrappers.SchedulingNormalization`
(:mod:`matbp_envs.envs.normalization`); the parameter-sharing SB3 vector env is
:func:`matbp_envs.integrations.sb3.make_consensus_vec_env`.

Observation (same shape as the env's, ``Box(low, high, (n + 2 + n_types,), float32)``):

| Index       | raw                  | normalised                                        | range            |
|-------------|----------------------|---------------------------------------------------|------------------|
| 0 .. n-1    | Z                    | clip(Z / z_scale, -z_clip, z_clip)                | [-z_clip, z_clip]|
| n           | AoI tau              | `"log"`: log1p(tau) / log1p(max_age); `"linear"`: tau / max_age; `"none"`: tau | [0, 1] |
| n + 1       | k / horizon          | `"decay"`: exp(-k / time_scale); `"horizon"`: k / horizon; `"none"`: 0 | [0, 1] |
| n + 2 + phi | one-hot type         | unchanged                                         | {0, 1}           |

Defaults: ``z_scale`` = 10, ``z_clip`` = 10 (|Z| up to 100 is seen linearly, beyond what the MFE
controller reaches at alpha = 0.45, p = 0.2: docs/results.md, Action and observation bounds). The
default time feature ``"decay"`` (``time_scale`` = 10 slots) does not depend on the episode length,
so a policy trained on 50-slot episodes (the default of ``train/consensus_ppo.py``) can be evaluated
on 500 slots (the MFE's open-loop term K_2 g_{k+1} also decays within a few tens of slots);
``"horizon"`` keeps the env's k / horizon.

Action: the wrapped action space is ``Box(-1, 1, (m,), float32)``; the env receives
``U = clip(a, -1, 1) * action_scale[type]``. ``action_scale`` is one number (default 100) or one
per type. **Why 100 and not 5 or 10**: the MFE controller's |U| is typically a few units, but the
unstable type (A = 1.15, B = 0.127) needs a few tens after a long AoI: clipping the MFE
controller's U just below what that type needs lets it run away, clipping a little above costs
almost nothing, and 100 leaves a margin (the percentiles of |U| and the cost of clipping are in
docs/results.md, Action and observation bounds). On harsher networks (small alpha, large p) use a
larger scale or one scale per type.

Reward (``reward_mode``), with cost = -reward the env's slot cost:

| mode       | reward                             | objective                              |
|------------|------------------------------------|----------------------------------------|
| `"linear"` | -g(cost / cost_scale)              | preserved while cost < knee cost_scale |
| `"log"`    | -log1p(cost / cost_scale)          | changed (concave in the cost)          |
| `"none"`   | -cost (unchanged)                  | preserved                              |

g(x) = x up to ``knee`` and knee (1 + log(x / knee)) beyond (continuous, increasing). Dividing by
a constant keeps the objective; the knee (default 100, i.e. slot costs above 1e4 with the default
``cost_scale`` = 100) only compresses the astronomically large costs of an early, destabilising
policy (U = 0 lets the unstable type grow like 1.15^k); under the MFE controller slot costs seldom
come near it (docs/results.md, Action and observation bounds).
``knee=None`` is the exact rescaled objective. The raw cost stays in ``info["cost"]``.

SB3 bootstrapping: on the last step of an episode (truncation at the horizon) the wrapper sets
``info["TimeLimit.truncated"] = True`` for every agent, the key SB3 reads (next to SuperSuit's
``terminal_observation``) to bootstrap the value instead of treating the time limit as a terminal
state; SuperSuit's SB3 wrapper does not add it.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import VectorWrapper
from gymnasium.vector.utils import batch_space
from pettingzoo import ParallelEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper

from matbp_envs.envs.normalization import AGE_MODES, REWARD_MODES, Normalization, resolve_normalization
from matbp_envs.envs.spec import ConsensusSpec
from matbp_envs.model import check_choice, check_int, check_real, holds_bool
from matbp_envs.model.numerics import exp

__all__ = [
    "ConsensusNormalization",
    "NormalizeConsensus",
    "NormalizeConsensusVector",
    "AGE_MODES",
    "REWARD_MODES",
    "TIME_MODES",
]

TIME_MODES = ("decay", "horizon", "none")


# -- the transforms ------------------------------------------------------------------------------


@dataclass(frozen=True)
class ConsensusNormalization(Normalization):
    """The observation, action and reward transforms of :class:`NormalizeConsensus`.

    Build it with :meth:`for_env` (reads n, m, the types and the AoI cap off the env);
    :meth:`as_dict` / :meth:`from_dict` round-trip it through JSON.
    """

    state_dim: int
    control_dim: int
    n_types: int
    max_age: int
    age_mode: str = "log"
    reward_mode: str = "linear"
    cost_scale: float = 100.0
    knee: float | None = 100.0
    z_scale: float = 10.0
    z_clip: float | None = 10.0
    time_mode: str = "decay"
    time_scale: float = 10.0
    action_scale: tuple = (100.0,)  # one value (every type) or one per type

    def __post_init__(self) -> None:
        self.check_shared_fields()
        for name in ("state_dim", "control_dim", "n_types"):
            object.__setattr__(self, name, check_int(name, getattr(self, name), 1))
        check_choice("time_mode", self.time_mode, TIME_MODES)
        for name in ("z_scale", "time_scale"):
            object.__setattr__(self, name, check_real(name, getattr(self, name), 0.0, open_lo=True))
        if self.z_clip is not None:
            object.__setattr__(self, "z_clip", check_real("z_clip", self.z_clip, 0.0, open_lo=True))
        scale = self.action_scale
        scale = (scale,) if np.ndim(scale) == 0 else tuple(scale)
        if len(scale) not in (1, self.n_types):
            raise ValueError(
                f"action_scale must be one number or one per type ({self.n_types}), got {len(scale)} values"
            )
        object.__setattr__(self, "action_scale", tuple(check_real("action_scale", s, 0.0, open_lo=True) for s in scale))

    @classmethod
    def for_env(cls, env, **options) -> ConsensusNormalization:
        """Transforms for a :class:`~matbp_envs.envs.consensus_v0.ConsensusEnv` (or a wrapper of
        one), or for the game's :class:`~matbp_envs.envs.spec.ConsensusSpec` itself.

        ``options`` are the other fields (their defaults above).
        """
        if isinstance(env, ConsensusSpec):
            n, m, k = env.state_dim, env.control_dim, env.network.n_types
            return cls(state_dim=n, control_dim=m, n_types=k, max_age=env.max_age, **options)
        base = env.unwrapped
        if not all(hasattr(base, a) for a in ("network", "max_age", "n", "m")):
            raise TypeError(
                f"{env} is not a consensus env (no network / max_age / n / m attributes); "
                "pass normalization=ConsensusNormalization(...) explicitly"
            )
        return cls(state_dim=base.n, control_dim=base.m, n_types=base.network.n_types, max_age=base.max_age, **options)

    # -- spaces --------------------------------------------------------------------------------

    @property
    def obs_dim(self) -> int:
        return self.state_dim + 2 + self.n_types

    def observation_space(self, z_max: float = 1e5) -> spaces.Box:
        """The wrapped per-agent observation space (``z_max``: the env's bound of Z)."""
        n = self.state_dim
        zb = z_max / self.z_scale if self.z_clip is None else min(self.z_clip, z_max / self.z_scale)
        low = np.zeros(self.obs_dim, dtype=np.float32)
        high = np.ones(self.obs_dim, dtype=np.float32)
        low[:n], high[:n] = -np.float32(zb), np.float32(zb)
        if self.age_mode == "none":
            high[n] = self.max_age
        return spaces.Box(low, high, dtype=np.float32)

    def action_space(self) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, (self.control_dim,), dtype=np.float32)

    # -- transforms ----------------------------------------------------------------------------

    def observation(self, obs: np.ndarray, horizon: int) -> np.ndarray:
        """Transform raw observations (..., n + 2 + n_types) of an env of this ``horizon``."""
        out = np.array(obs, dtype=np.float32, copy=True)
        n = self.state_dim
        z = out[..., :n]
        z /= np.float32(self.z_scale)
        if self.z_clip is not None:
            np.clip(z, -self.z_clip, self.z_clip, out=z)
        out[..., n] = self.age(out[..., n])
        if self.time_mode == "decay":
            k = np.rint(out[..., n + 1].astype(np.float64) * horizon)
            out[..., n + 1] = exp(-k / self.time_scale)
        elif self.time_mode == "none":
            out[..., n + 1] = 0.0
        return out

    def agent_scale(self, type_index: np.ndarray) -> np.ndarray:
        """The action scale of each agent (float64, shape of ``type_index``)."""
        s = np.asarray(self.action_scale, dtype=np.float64)
        return np.full(np.shape(type_index), s[0]) if s.size == 1 else s[np.asarray(type_index)]

    def action(self, a: np.ndarray, type_index: np.ndarray) -> np.ndarray:
        """U = clip(a, -1, 1) * scale for actions (..., N, m) of agents of types ``type_index`` (N,).

        Returns float64; NaN stays NaN (the env rejects it), +-inf is clipped like any value.
        Actions that are not real numbers (bool, complex, strings, objects) are a TypeError, as
        in the env: a cast would drop an imaginary part or read True as 1 without a word.
        """
        a = np.asarray(a)
        if a.dtype.kind not in "iuf":
            raise TypeError(f"actions must be real numbers, got an array of dtype {a.dtype}")
        return np.clip(a.astype(np.float64), -1.0, 1.0) * self.agent_scale(type_index)[:, None]


# -- the wrappers --------------------------------------------------------------------------------


def _normalization_for(base, env, normalization, options) -> ConsensusNormalization:
    """The wrapper's transforms (given, or the defaults for ``env``), checked against the game ``base``."""
    normalization = resolve_normalization(ConsensusNormalization, env, normalization, options)
    expected = (base.n, base.m, base.network.n_types)
    got = (normalization.state_dim, normalization.control_dim, normalization.n_types)
    if got != expected:
        raise ValueError(f"the normalization is for (n, m, n_types) = {got}, the env has {expected}")
    return normalization


class NormalizeConsensus(BaseParallelWrapper):
    """``consensus_v0`` behind :class:`ConsensusNormalization` (a PettingZoo parallel env).

    ```python
    from matbp_envs.envs import consensus_v0
    from matbp_envs.envs.consensus_wrappers import NormalizeConsensus
    env = NormalizeConsensus(consensus_v0.parallel_env(n_agents=100, capacity_ratio=0.45),
                             action_scale=100.0)
    ```

    Args:
        env: a :class:`~matbp_envs.envs.consensus_v0.ConsensusEnv` (possibly wrapped).
        normalization: the transforms; default ``ConsensusNormalization.for_env(env, **options)``.

    The dynamics, seeding and agent set are the env's; observations, actions and rewards are
    transformed as documented in the module; ``info["cost"]`` holds the raw slot cost and, on the
    truncating step, ``info["TimeLimit.truncated"]`` is True.
    """

    def __init__(self, env, normalization: ConsensusNormalization | None = None, **options):
        if not isinstance(env, ParallelEnv):
            raise TypeError(
                f"NormalizeConsensus wraps a consensus_v0 parallel env, got "
                f"{type(env).__name__} (use consensus_v0.parallel_env)"
            )
        super().__init__(env)
        base = env.unwrapped
        if not all(hasattr(base, a) for a in ("network", "horizon", "max_age", "z_max", "n", "m")):
            raise TypeError(f"NormalizeConsensus wraps a consensus_v0 env, got {type(base).__name__}")
        normalization = _normalization_for(base, env, normalization, options)
        self.normalization = normalization
        self.metadata = env.metadata
        self.possible_agents = list(env.possible_agents)
        obs_space = normalization.observation_space(base.z_max)
        act_space = normalization.action_space()
        self.observation_spaces = dict.fromkeys(self.possible_agents, obs_space)
        self.action_spaces = dict.fromkeys(self.possible_agents, act_space)
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._type_index = np.asarray(base.network.type_index)

    @property
    def agents(self):
        return self.env.agents

    @property
    def render_mode(self):
        return self.env.unwrapped.render_mode

    def observation_space(self, agent):
        return self.observation_spaces[agent]

    def action_space(self, agent):
        return self.action_spaces[agent]

    def _obs(self, obs: dict) -> dict:
        if not obs:
            return {}
        agents = list(obs)
        batch = self.normalization.observation(np.stack([obs[a] for a in agents]), self.env.unwrapped.horizon)
        return dict(zip(agents, batch))

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._obs(obs), infos

    def step(self, actions: dict):
        agents = self.env.agents
        if not isinstance(actions, dict) or not agents or actions.keys() != set(agents):
            return self.env.step(actions)  # the env reports the error (state unchanged)
        given = [actions[ag] for ag in agents]
        if holds_bool(given):  # numpy would stack a bool among numbers as 0 or 1
            raise TypeError("actions must be real numbers, got a bool")
        try:  # no dtype: a cast would drop a complex action's imaginary part (the transform refuses it)
            a = np.array(given)
            if a.dtype.kind not in "iufc":
                a = a.astype(np.float64)  # strings, objects: the error below
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"every action must be a numeric array of shape ({self.normalization.control_dim},): {exc}"
            ) from None
        m = self.normalization.control_dim
        if a.shape != (len(agents), m):
            raise ValueError(f"every action must have shape ({m},), got a batch of shape {a.shape}")
        idx = self._type_index[[self._index[ag] for ag in agents]]
        U = self.normalization.action(a, idx)
        obs, rewards, terms, truncs, infos = self.env.step(dict(zip(agents, U)))
        norm_rewards = self.normalization.reward(np.fromiter(rewards.values(), float, len(rewards)))
        for ag, t in truncs.items():
            if t and not terms.get(ag, False):
                infos[ag]["TimeLimit.truncated"] = True
        return (self._obs(obs), dict(zip(rewards, norm_rewards.tolist())), terms, truncs, infos)


class NormalizeConsensusVector(VectorWrapper, gym.utils.RecordConstructorArgs):
    """:class:`NormalizeConsensus` for :class:`~matbp_envs.envs.consensus_vector.ConsensusVectorEnv`:
    the same transforms of the observations (``info["final_obs"]`` too), actions and rewards, on
    the K N rows at once; ``info["cost"]`` stays the raw cost."""

    def __init__(self, env, normalization: ConsensusNormalization | dict | None = None, **options):
        base = env.unwrapped
        if not all(hasattr(base, a) for a in ("network", "horizon", "num_copies", "n_agents", "z_max")):
            raise TypeError(f"NormalizeConsensusVector wraps a ConsensusVectorEnv, got {type(base).__name__}")
        normalization = _normalization_for(base, env, normalization, options)
        gym.utils.RecordConstructorArgs.__init__(self, normalization=normalization.as_dict())
        VectorWrapper.__init__(self, env)
        self.normalization = normalization
        self.single_observation_space = normalization.observation_space(base.z_max)
        self.single_action_space = normalization.action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._type_index = np.asarray(base.network.type_index)
        self._shape = (base.num_copies, base.n_agents, base.m)

    def _observation(self, obs: np.ndarray) -> np.ndarray:
        return self.normalization.observation(obs, self.env.unwrapped.horizon)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self._observation(obs), info

    def step(self, actions):
        a = np.asarray(actions)
        if a.shape != self.action_space.shape:
            raise ValueError(f"actions must have shape {self.action_space.shape}, got {a.shape}")
        U = self.normalization.action(a.reshape(self._shape), self._type_index).reshape(a.shape)
        obs, rewards, terminated, truncated, info = self.env.step(U)
        if "final_obs" in info:
            final = np.empty_like(info["final_obs"])
            final[:] = list(self._observation(np.stack(info["final_obs"])))
            info = dict(info, final_obs=final)
        return self._observation(obs), self.normalization.reward(rewards), terminated, truncated, info
