"""Stable-Baselines3 vector envs of both envs (imports SB3; the core never does).

:func:`make_scheduling_vec_env` and :func:`make_consensus_vec_env` build an SB3 ``VecEnv`` of
``num_envs`` copies of ``matbp/Scheduling-v0`` and of ``consensus_v0`` behind their normalisation
wrappers; both take ``num_envs`` first and the rest by keyword (``seed``, ``normalization``, then the
env's arguments), and both return ``(vec_env, normalization)``.

Scheduling: SB3 cannot consume a Gymnasium ``VectorEnv``: its ``VecEnv`` API has ``reset()`` return the
observations only, ``step`` return ``(obs, rewards, dones, infos)`` with a *list* of per-env
info dicts, and autoreset in the same step with the last observation in
``info["terminal_observation"]`` and ``info["TimeLimit.truncated"]`` for value bootstrapping.
:class:`SB3VecEnvAdapter` maps one onto the other for any Gymnasium vector env with
``AutoresetMode.SAME_STEP`` (as
:class:`~matbp_envs.envs.scheduling_vector.SchedulingVectorEnv` and
:class:`~matbp_envs.envs.scheduling_wrappers.NormalizeSchedulingVector` over it are)::

    from matbp_envs.integrations.sb3 import make_scheduling_vec_env
    from stable_baselines3 import PPO
    venv, normalization = make_scheduling_vec_env(num_envs=8, n_agents=10, capacity_ratio=0.25)
    PPO("MlpPolicy", venv).learn(10_000)

Per-env info: the step's info of the native env (``cost``, ``requests``, ``attempts``,
``deliveries``, ``saturated``, ``slot``); in a step that ends an episode it is that final step's
info plus ``terminal_observation``, and the reset info goes to ``reset_infos``, as in SB3's
``DummyVecEnv``.

Consensus: parameter sharing through SuperSuit (``pettingzoo_env_to_vec_env_v1`` +
``concat_vec_envs_v1``): every agent of every copy of the game is one SB3 sub-env.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

try:
    from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
except ImportError as exc:  # pragma: no cover - exercised only without the train extra
    raise ImportError(
        "matbp_envs.integrations.sb3 needs stable-baselines3: "
        "pip install 'matbp-envs[train]' (torch first, pinned: see the README)"
    ) from exc

from gymnasium.vector import AutoresetMode

__all__ = ["SB3VecEnvAdapter", "SeedableVecEnv", "make_scheduling_vec_env", "make_consensus_vec_env"]


def _split_info(info: dict[str, Any], num_envs: int) -> list[dict[str, Any]]:
    """Gymnasium's dict of arrays (with ``_key`` masks) -> one dict per env."""
    out: list[dict[str, Any]] = [{} for _ in range(num_envs)]
    for key, value in info.items():
        if key.startswith("_") or key in ("final_obs", "final_info"):
            continue
        mask = info.get(f"_{key}", np.ones(num_envs, dtype=bool))
        if isinstance(value, dict):
            for j, sub in enumerate(_split_info(value, num_envs)):
                if mask[j]:
                    out[j][key] = sub
            continue
        for j in np.flatnonzero(mask):
            item = value[j]
            out[j][key] = item.item() if isinstance(item, np.generic) else item
    return out


class SB3VecEnvAdapter(VecEnv):
    """SB3 ``VecEnv`` over a Gymnasium vector env with same-step autoreset.

    Args:
        venv: a Gymnasium ``VectorEnv`` (typically ``SchedulingVectorEnv``, possibly wrapped in
            ``NormalizeSchedulingVector``) whose ``metadata["autoreset_mode"]`` is ``SAME_STEP``.

    ``seed(s)`` sets the seeds s, s + 1, ... used by the next ``reset()`` (SB3's convention, the
    same sub-env seeds as ``venv.reset(seed=s)``). ``get_attr`` / ``set_attr`` / ``env_method`` act on
    the one vector env (attributes are shared by all its sub-envs) and return one entry per
    requested index. ``render()`` returns the vector env's frames for ``render_mode="ansi"``, and
    for ``"rgb_array"`` SB3's usual tiling of the sub-envs' frames (``get_images()`` gives them).
    """

    def __init__(self, venv):
        mode = venv.metadata.get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(f"SB3VecEnvAdapter needs a vector env with autoreset_mode SAME_STEP, got {mode!r}")
        self.venv = venv
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

    # -- core API --------------------------------------------------------------------------------

    def reset(self) -> np.ndarray:
        seeds = list(self._seeds)
        seed = None if all(s is None for s in seeds) else seeds
        options = self._options[0] if self._options else {}
        if any(o != options for o in self._options):
            raise ValueError("per-env reset options differ; the native vector env takes one dict")
        obs, info = self.venv.reset(seed=seed, options=dict(options) or None)
        self.reset_infos = _split_info(info, self.num_envs)
        self._reset_seeds()
        self._reset_options()
        return np.asarray(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        actions, self._actions = self._actions, None
        obs, rewards, terminated, truncated, info = self.venv.step(actions)
        dones = np.logical_or(terminated, truncated)
        infos = _split_info(info, self.num_envs)
        if dones.any():
            final_infos = _split_info(info.get("final_info", {}), self.num_envs)
            final_obs = info.get("final_obs")
            for j in np.flatnonzero(dones):
                self.reset_infos[j] = infos[j]
                infos[j] = dict(final_infos[j])
                infos[j]["terminal_observation"] = np.asarray(final_obs[j])
        for j in range(self.num_envs):
            infos[j]["TimeLimit.truncated"] = bool(truncated[j] and not terminated[j])
        return np.asarray(obs), np.asarray(rewards, dtype=np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    # -- attributes and methods ------------------------------------------------------------------

    def _indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, (int, np.integer)):
            return [int(indices)]
        return [int(i) for i in indices]

    def _owner(self, attr_name: str):
        """The outermost layer of the wrapper chain that has the attribute (Gymnasium's vector
        wrappers do not forward attributes), else the unwrapped env."""
        layer = self.venv
        while True:
            if hasattr(layer, attr_name):
                return layer
            inner = getattr(layer, "env", None)
            if inner is None or inner is layer:
                return None
            layer = inner

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        owner = self._owner(attr_name)
        if owner is None:
            raise AttributeError(f"{self.venv} has no attribute {attr_name!r}")
        value = getattr(owner, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        if len(self._indices(indices)) != self.num_envs:
            raise ValueError(
                "attributes of the native vector env are shared by all sub-envs; set_attr only works for all indices"
            )
        setattr(self._owner(attr_name) or self.venv.unwrapped, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        owner = self._owner(method_name)
        if owner is None:
            raise AttributeError(f"{self.venv} has no method {method_name!r}")
        result = getattr(owner, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self.render_mode == "rgb_array":
            return list(self.venv.render())
        return [None for _ in range(self.num_envs)]

    def render(self, mode: str | None = None):
        # rgb_array: SB3's tiled image of the sub-envs' frames (what VecVideoRecorder records)
        if self.render_mode == "rgb_array" or (mode is not None and mode != self.render_mode):
            return super().render(mode)
        return self.venv.render()


def make_scheduling_vec_env(num_envs: int = 8, *, seed: int | None = None, normalization=None, **env_kwargs):
    """SB3 ``VecEnv`` over ``SchedulingVectorEnv(num_envs, **env_kwargs)`` behind
    :class:`~matbp_envs.envs.scheduling_wrappers.NormalizeSchedulingVector`.

    ``seed`` seeds sub-env i with ``seed + i`` at the first reset. ``normalization`` is a
    :class:`~matbp_envs.envs.scheduling_wrappers.SchedulingNormalization`, a dict of its options,
    or None (defaults). For the raw env, wrap ``SchedulingVectorEnv`` in :class:`SB3VecEnvAdapter`.

    Returns ``(vec_env, normalization)``.
    """
    from gymnasium.vector import AutoresetMode

    from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
    from matbp_envs.envs.scheduling_wrappers import NormalizeSchedulingVector, SchedulingNormalization

    # SB3 resets a finished sub-env within the step that ends it
    venv = SchedulingVectorEnv(num_envs=num_envs, autoreset_mode=AutoresetMode.SAME_STEP, **env_kwargs)
    if isinstance(normalization, SchedulingNormalization):
        venv = NormalizeSchedulingVector(venv, normalization)
    else:
        venv = NormalizeSchedulingVector(venv, **_options("normalization", normalization))
    vec = SB3VecEnvAdapter(venv)
    if seed is not None:
        vec.seed(int(seed))
    return vec, venv.normalization


class SeedableVecEnv(VecEnvWrapper):
    """SuperSuit's SB3 vector env with the ``seed`` SB3 calls (``PPO(..., seed=s)``), which
    SuperSuit's concatenated env lacks: ``seed(s)`` resets copy i of the game with ``s + i``
    (later episodes draw their seeds from that, so a seeded run is reproducible)."""

    def seed(self, seed: int | None = None) -> list[int | None]:
        n = self.num_envs
        if seed is None:
            return [None] * n
        self.venv.venv.reset(seed=int(seed))
        return [int(seed) + i for i in range(n)]

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        return self.venv.step_wait()

    def get_attr(self, attr_name: str, indices=None) -> list:
        # SB3 asks for render_mode when wrapping; SuperSuit's get_attr passes that to a
        # concatenated env that has none, so SB3 would warn. SuperSuit's wrapper holds it.
        if attr_name == "render_mode":
            return [self.venv.render_mode] * len(self._get_indices(indices))
        return self.venv.get_attr(attr_name, indices)


def make_consensus_vec_env(
    num_envs: int = 1, *, num_cpus: int = 0, seed: int | None = None, normalization=None, **env_kwargs
):
    """Parameter-sharing SB3 ``VecEnv`` over ``num_envs`` copies of ``consensus_v0``
    (``parallel_env(**env_kwargs)``) behind :class:`~matbp_envs.envs.consensus_wrappers.NormalizeConsensus`.

    Every agent of every copy is one SB3 sub-env (the ``VecEnv``'s ``num_envs`` is ``num_envs * N``);
    a copy resets automatically at its horizon. ``num_cpus`` > 1 steps the copies in worker processes.
    ``seed`` seeds copy i with ``seed + i`` (later episodes draw their seeds from that), which
    SB3's ``PPO(seed=...)`` alone does not do through SuperSuit. ``normalization`` is a
    :class:`~matbp_envs.envs.consensus_wrappers.ConsensusNormalization`, a dict of its options, or
    None (defaults).

    Returns ``(vec_env, normalization)``.
    """
    import supersuit as ss

    from matbp_envs.envs.consensus_v0 import parallel_env
    from matbp_envs.envs.consensus_wrappers import ConsensusNormalization, NormalizeConsensus

    base = parallel_env(**env_kwargs)
    if isinstance(normalization, ConsensusNormalization):
        env = NormalizeConsensus(base, normalization)
    else:
        env = NormalizeConsensus(base, **_options("normalization", normalization))
    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    vec = ss.concat_vec_envs_v1(vec, num_envs, num_cpus=num_cpus, base_class="stable_baselines3")
    vec = SeedableVecEnv(vec)
    if seed is not None:
        vec.seed(seed)  # SuperSuit's SB3 wrapper drops reset's seed
    return vec, env.normalization


def _options(name: str, value) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise TypeError(f"{name} must be a normalization object, a dict of its options or None, got {value!r}")
    return dict(value)
