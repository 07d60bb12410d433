"""Native vector env for ``matbp/Scheduling-v0``: K copies of :class:`SchedulingEnv` as one batch.

The K episodes are the R = K runs of the batched core :class:`~matbp_envs.core.scheduling.SchedulingModel`,
so one ``step`` is one vectorised numpy slot for all of them (no Python loop over envs, no
per-env objects).

Registered (by ``matbp_envs``) as the ``vector_entry_point`` of ``matbp/Scheduling-v0``::

    import gymnasium as gym, matbp_envs
    envs = gym.make_vec("matbp/Scheduling-v0", num_envs=8, vectorization_mode="vector_entry_point",
                        n_agents=10, capacity_ratio=0.25)
"""

from __future__ import annotations

from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from matbp_envs.core.scheduling import check_scores
from matbp_envs.core.streams import RawStream, channel_rng
from matbp_envs.envs.arguments import keyword_only_after_first
from matbp_envs.envs.rendering import SchedulingFrame, render_text, warn_no_render_mode
from matbp_envs.envs.reset import ResetNeeded, check_reset_args
from matbp_envs.envs.scheduling_v0 import INFO_KEYS, RESET_INFO, SchedulingEnv
from matbp_envs.envs.spec import SchedulingSpec
from matbp_envs.model import check_choice, check_int, check_seed, renamed_keyword

__all__ = ["SchedulingVectorEnv"]


def _step_info(out, slot: np.ndarray) -> dict[str, np.ndarray]:
    """One step's info per sub-env (the values, before Gymnasium's masks)."""
    return {
        "cost": np.asarray(out.cost, dtype=np.float64),
        "requests": np.asarray(out.requests, dtype=np.int64),
        "attempts": np.asarray(out.attempts, dtype=np.int64),
        "deliveries": np.asarray(out.deliveries, dtype=np.int64),
        "saturated": np.asarray(out.saturated, dtype=np.int64),
        "slot": slot.copy(),
    }


def _reset_values(num_envs: int) -> dict[str, np.ndarray]:
    """The single env's reset info, per sub-env (the values, before Gymnasium's masks)."""
    return {
        key: np.full(num_envs, RESET_INFO[key], dtype=np.float64 if isinstance(RESET_INFO[key], float) else np.int64)
        for key in INFO_KEYS
    }


def _masked_info(step_info: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """Gymnasium's vector info of the sub-envs in ``mask``: ``key`` (0 elsewhere) and ``_key``."""
    info = {}
    for key in INFO_KEYS:
        value = step_info[key].copy()
        value[~mask] = 0
        info[key], info[f"_{key}"] = value, mask.copy()
    return info


def _check_autoreset_mode(mode) -> AutoresetMode:
    if isinstance(mode, AutoresetMode):
        return mode
    for m in AutoresetMode:
        if mode == m.value or mode == m.name:
            return m
    allowed = ", ".join(f"AutoresetMode.{m.name} ({m.value!r})" for m in AutoresetMode)
    raise ValueError(f"autoreset_mode must be one of {allowed}, got {mode!r}")


def _expand_outcome(out, mask: np.ndarray, n_agents: int) -> SimpleNamespace:
    """What ``render`` reads of the masked runs' slot outcome, over every run (the others sent
    nothing)."""
    full = {}
    for name in ("sent", "delivered"):
        full[name] = np.zeros((mask.size, n_agents), dtype=bool)
        full[name][mask] = getattr(out, name)
    return SimpleNamespace(**full)


class SchedulingVectorEnv(VectorEnv):
    """
    ## Description

    `num_envs` independent copies of `matbp/Scheduling-v0` (see :class:`SchedulingEnv`: the
    dynamics, spaces, rewards and arguments are the same), stepped as one batch on the batched
    core. Sub-env j reset with seed s_j draws its erasures and tie-breaks from
    `matbp_envs.core.streams.channel_rng(s_j)`, exactly the `np_random` of a single
    `SchedulingEnv` reset with s_j, so the vector env agrees bit for bit with K single envs (in a
    `SyncVectorEnv` with the same autoreset mode) for the same seeds.

    ## Spaces

    `single_observation_space` / `single_action_space` equal those of `SchedulingEnv`;
    `observation_space` is `Box(0, high, (K, N, 1 + n_types), float32)` and `action_space`
    `Box(-1, 1, (K, N), float32)`.

    ## Seeding

    `reset(seed=s)` with an int seeds sub-env j with s + j (as Gymnasium's `SyncVectorEnv` does);
    a list gives one seed per sub-env (`None` entries keep that sub-env's current stream, or draw a
    fresh one on first use, as `Env.reset(seed=None)` does). Seeds are checked as in
    `SchedulingEnv` (non-negative integers of any size; a bool, a float or a string is a
    `TypeError`) before any sub-env changes. `options={"reset_mask": mask}` resets only the
    masked sub-envs.

    ## Autoreset

    `autoreset_mode` is one of Gymnasium's three (`gymnasium.vector.AutoresetMode`, or its
    value as a string), in `metadata["autoreset_mode"]`, and in each the vector env equals a
    `SyncVectorEnv` of single envs with that mode, bit for bit:

    - `NEXT_STEP` (the default, Gymnasium's): the truncating step returns the episode's last
      observation; the next `step` resets that sub-env instead (its action ignored, reward 0,
      the reset's info). Every wrapper in `gymnasium.wrappers.vector` accepts it.
    - `SAME_STEP`: the truncating step returns the first observation of the next episode, the
      last observation of the old one in `info["final_obs"]` (an object array, mask
      `info["_final_obs"]`) and that step's info in `info["final_info"]`. All sub-envs share the
      horizon, so under `NEXT_STEP` every (horizon + 1)-th step is a dummy step that a learner must
      mask out; SB3, like most on-policy learners, cannot, and `matbp_envs.integrations.sb3` uses
      this mode.
    - `DISABLED`: no reset but `reset()` (`options={"reset_mask": mask}` for some sub-envs);
      stepping a sub-env whose episode ended raises `RuntimeError` and changes nothing.

    Reproducibility detail: the core draws each run's channel bits in blocks of slots, and
    `SchedulingEnv.reset` starts a new block; the vector env does the same per sub-env (at every
    reset and autoreset), which is what keeps the two equal across episodes.

    ## Speed

    One `step` is one batched slot: numpy work over the K x N agents with no Python loop over
    sub-envs, so a step of K sub-envs costs far less than K steps of `SchedulingEnv` through
    `gym.make`.

    ## Info

    Gymnasium's vector convention (`key` plus boolean mask `_key`): `cost` (float64), `requests`,
    `attempts`, `deliveries`, `saturated`, `slot` (int64), exactly as `SyncVectorEnv` would batch
    the single envs' infos; the reset info has the same keys (`cost` 0.0, the counts and `slot`
    0), as the single env's does. In the truncating step (`SAME_STEP`) the top level carries the
    reset info and the step's info is in `final_info`.

    ## Rendering

    `render()` returns a tuple with one frame per sub-env, each what the single env's `render()`
    would give in the same state (`render_mode` "rgb_array" or "ansi", as for `SchedulingEnv`),
    so that `gymnasium.wrappers.vector.HumanRendering` tiles them. A sub-env that has just been
    (auto)reset shows slot 0 without marks. Without a render mode `render()` warns and returns
    None, and before the first `reset` it raises `ResetNeeded`, as the single env does.

    ## Arguments

    `num_envs` (K, default 1) plus every argument of :class:`SchedulingEnv`, in its order and
    keyword-only as there (`n_agents`, `capacity`, `capacity_ratio`, `erasure_prob`,
    `agent_types`, `preset`, `counts`, `network`, `horizon`, `max_age`, `render_mode`,
    `core`), then `max_episode_steps`, `autoreset_mode` and `problem_spec` (a
    :class:`~matbp_envs.envs.spec.SchedulingSpec` in place of the network arguments, `horizon`,
    `max_age` and `core`). `max_episode_steps`, if given
    (e.g. by a registration that sets it), truncates at min(`horizon`, `max_episode_steps`), as a
    `TimeLimit` around the single env would. A call that gives more than `num_envs` positionally
    is read in the old order (`SchedulingVectorEnv.LEGACY_ORDER`) with a `DeprecationWarning`.

    ## Version History

    * v0: initial version. `autoreset_mode` added; the default became Gymnasium's `NEXT_STEP`
      (it was `SAME_STEP`: pass `autoreset_mode="SameStep"` for the old behaviour, as the SB3
      adapter does). Single-env trajectories are unchanged.
    * v0, later: as in `SchedulingEnv`, the default `horizon` became 500 (it was 1000), the
      arguments after `num_envs` keyword-only in the single env's order, the reset info has the
      step's keys (in every autoreset mode, as `SyncVectorEnv` batches the single envs'), and
      `render()` warns without a render mode and raises `ResetNeeded` before `reset`.
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4, "autoreset_mode": AutoresetMode.NEXT_STEP}

    # the order of the arguments before they became keyword-only (still read, with a warning)
    LEGACY_ORDER = (
        "num_envs",
        "n_agents",
        "capacity",
        "capacity_ratio",
        "erasure_prob",
        "agent_types",
        "preset",
        "counts",
        "horizon",
        "max_age",
        "network",
        "render_mode",
        "max_episode_steps",
        "core",
        "autoreset_mode",
        "problem_spec",  # new, keyword-only
    )

    @renamed_keyword("backend", "core")
    @keyword_only_after_first(LEGACY_ORDER)
    def __init__(
        self,
        num_envs: int = 1,
        *,
        n_agents: int | None = None,
        capacity: int | None = None,
        capacity_ratio: float | None = None,
        erasure_prob: float | Sequence[float] | None = None,
        agent_types=None,
        preset: str | None = None,
        counts=None,
        network=None,
        horizon: int = 500,
        max_age: int | None = None,
        render_mode: str | None = None,
        core: str | None = None,
        max_episode_steps: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        problem_spec: SchedulingSpec | None = None,
    ):
        num_envs = check_int("num_envs", num_envs, 1)
        self.autoreset_mode = _check_autoreset_mode(autoreset_mode)
        self.metadata = {**type(self).metadata, "autoreset_mode": self.autoreset_mode}
        spec = SchedulingSpec.of(problem_spec, **SchedulingSpec.keywords(locals()))
        check_choice("render_mode", render_mode, (None, *self.metadata["render_modes"]))
        self.problem_spec, self.network, self.horizon = spec, spec.network, spec.horizon
        self.model = spec.model()
        self.single_action_space, self.single_observation_space = spec.spaces()
        self._obs = spec.observation()
        self.num_envs = int(num_envs)
        self._limit = (
            self.horizon
            if max_episode_steps is None
            else min(self.horizon, check_int("max_episode_steps", max_episode_steps, 1))
        )
        self.render_mode = render_mode
        self.max_age = self.model.max_age
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        # the single env's block size, so that leftover draws are dropped at the same points
        self._block = self.model.channel_stream([]).block
        self._stream: RawStream | None = None
        self._seeds: list[int | None] = [None] * self.num_envs
        self._age = self.model.initial_age(self.num_envs)
        self._slot = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = True
        self._ended = np.zeros(self.num_envs, dtype=bool)  # truncated in the last step
        self._last: dict[str, Any] = {}
        self._outcome = None
        self._frame = SchedulingFrame(self.network, self.max_age, self.horizon) if render_mode == "rgb_array" else None

    # -- helpers ---------------------------------------------------------------------------------

    def _observation(self, age: np.ndarray) -> np.ndarray:
        return self._obs(age)

    @property
    def age(self) -> np.ndarray:
        """Current AoI of every agent of every sub-env (a copy), shape (K, N)."""
        return self._age.copy()

    @property
    def channel_rngs(self) -> tuple[np.random.Generator, ...]:
        """The sub-envs' channel generators (each is what ``SchedulingEnv.np_random`` would be)."""
        return tuple(self._rngs)

    @property
    def np_random_seeds(self) -> tuple[int | None, ...]:
        """The seed each sub-env was last reset with (None: not seeded explicitly)."""
        return tuple(self._seeds)

    def _seed_list(self, seed) -> list[int | None]:
        if seed is None:
            return [None] * self.num_envs
        if isinstance(seed, (list, tuple, np.ndarray)):
            if isinstance(seed, np.ndarray) and seed.ndim != 1:
                raise ValueError(f"an array of seeds must be 1-D, got shape {seed.shape}")
            if len(seed) != self.num_envs:
                raise ValueError(f"a list of seeds must have num_envs = {self.num_envs} entries, got {len(seed)}")
            return [check_seed(f"seed[{j}]", s) for j, s in enumerate(seed)]
        base = check_seed("seed", seed)
        return [base + j for j in range(self.num_envs)]

    # -- Gymnasium API ---------------------------------------------------------------------------

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        seeds = self._seed_list(seed)
        mask = np.ones(self.num_envs, dtype=bool)
        if options is not None:
            check_reset_args(None, options)
            if "reset_mask" in options:
                mask = options["reset_mask"]
                if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
                    raise ValueError(
                        f"options['reset_mask'] must be a bool numpy array of shape ({self.num_envs},), got {mask!r}"
                    )
                if not mask.any():
                    raise ValueError("options['reset_mask'] must select at least one sub-env")
                if self._needs_reset and not mask.all():
                    raise ValueError("the first reset must reset every sub-env")
        if isinstance(seed, (int, np.integer)) and mask.all():
            super().reset(seed=int(seed))
        for j in np.flatnonzero(mask):
            if seeds[j] is not None or self._rngs[j] is None:
                self._rngs[j] = channel_rng(seeds[j])
                self._seeds[j] = seeds[j]
        if self._stream is None:
            self._stream = RawStream(self._rngs, self.network.n_agents, self._block)
        # a reset starts a new stream for the reset sub-envs, as SchedulingEnv.reset does
        self._stream.restart(mask, self._rngs)
        self._age = self._age.copy()
        self._age[mask] = 0
        self._slot = self._slot.copy()
        self._slot[mask] = 0
        self._ended = self._ended & ~mask
        self._needs_reset = False
        return self._observation(self._age), _masked_info(_reset_values(self.num_envs), mask)

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._needs_reset:
            raise ResetNeeded("call reset() before step()")
        scores = check_scores(actions, self.action_space.shape, "actions")
        if self._ended.any():
            if self.autoreset_mode == AutoresetMode.DISABLED:
                raise RuntimeError(
                    f"sub-envs {np.flatnonzero(self._ended).tolist()} ended their episodes at the horizon; "
                    "reset them (reset(options={'reset_mask': mask})) before stepping"
                )
            if self.autoreset_mode == AutoresetMode.NEXT_STEP:
                return self._step_next_reset(scores)
        age, out = self.model.step(self._age, scores, self._stream)
        self._outcome = out
        slot = self._slot + 1
        truncated = slot >= self._limit
        rewards = -np.asarray(out.cost, dtype=np.float64)
        obs = self._observation(age)
        step_info = _step_info(out, slot)
        self._last = {key: value.copy() for key, value in step_info.items()}
        if self.autoreset_mode == AutoresetMode.SAME_STEP and truncated.any():
            info = self._autoreset(truncated, obs, age, slot, step_info)
        else:
            info = _masked_info(step_info, np.ones(self.num_envs, dtype=bool))
            if self.autoreset_mode != AutoresetMode.SAME_STEP:
                self._ended = truncated.copy()
        self._age = age
        self._slot = slot
        return obs, rewards, np.zeros(self.num_envs, dtype=bool), truncated.copy(), info

    def _step_next_reset(self, scores: np.ndarray):
        """A ``NEXT_STEP`` step in which the sub-envs that ended last step reset (their actions
        ignored, reward 0, the reset's info) and the others step, drawing only their own bits."""
        reset, live = self._ended, ~self._ended
        self._ended = np.zeros(self.num_envs, dtype=bool)
        age, slot = self._age.copy(), self._slot.copy()
        rewards = np.zeros(self.num_envs, dtype=np.float64)
        truncated = np.zeros(self.num_envs, dtype=bool)
        self._stream.restart(reset)  # as the single env's reset() starts a new block
        age[reset], slot[reset] = 0, 0
        step_info = _reset_values(self.num_envs)  # the reset sub-envs' info
        if live.any():
            new_age, out = self.model.step(self._age[live], scores[live], self._stream.subset(live))
            age[live] = new_age
            slot[live] += 1
            rewards[live] = -np.asarray(out.cost, dtype=np.float64)
            truncated[live] = slot[live] >= self._limit
            for key, value in _step_info(out, slot[live]).items():
                step_info[key][live] = value
            self._last = {key: value.copy() for key, value in step_info.items()}
            self._outcome = _expand_outcome(out, live, self.network.n_agents)
            self._ended = truncated.copy()
        else:
            self._last, self._outcome = {}, None
        info = _masked_info(step_info, np.ones(self.num_envs, dtype=bool))
        self._age, self._slot = age, slot
        return self._observation(age), rewards, np.zeros(self.num_envs, dtype=bool), truncated, info

    def _autoreset(
        self,
        truncated: np.ndarray,
        obs: np.ndarray,
        age: np.ndarray,
        slot: np.ndarray,
        step_info: dict[str, np.ndarray],
    ) -> dict[str, Any]:
        """Same-step autoreset of the truncated sub-envs, in place: ``obs``, ``age`` and ``slot``
        become the reset's; returns the step's info, with the reset's info for those sub-envs and
        ``final_obs``/``final_info`` keeping the old episode's last step."""
        values = {key: value.copy() for key, value in step_info.items()}
        reset_values = _reset_values(self.num_envs)
        for key in INFO_KEYS:
            values[key][truncated] = reset_values[key][truncated]
        info: dict[str, Any] = _masked_info(values, np.ones(self.num_envs, dtype=bool))
        final_obs = np.full(self.num_envs, None, dtype=object)
        for j in np.flatnonzero(truncated):
            final_obs[j] = obs[j].copy()
        info["final_obs"], info["_final_obs"] = final_obs, truncated.copy()
        final_info = _masked_info(step_info, truncated)
        info["final_info"], info["_final_info"] = final_info, truncated.copy()
        # The reset keeps each sub-env's channel generator, as ``Env.reset()`` without a seed
        # does (and, like it, drops the rest of the block).
        age[truncated] = 0
        slot[truncated] = 0
        self._stream.restart(truncated)
        obs[truncated] = self._obs(age[truncated])  # the reset observation
        return info

    def render(self) -> tuple[str, ...] | tuple[np.ndarray, ...] | None:
        """One frame per sub-env, what each single env's ``render()`` would give."""
        if self._needs_reset:
            raise ResetNeeded("call reset() before render()")
        if self.render_mode is None:
            warn_no_render_mode('gym.make_vec("matbp/Scheduling-v0", ..., vectorization_mode="vector_entry_point"')
            return None
        if self.render_mode == "ansi":
            return tuple(
                render_text(
                    self._slot[j],
                    self.horizon,
                    self.network,
                    self._age[j],
                    {key: value[j] for key, value in self._last.items()} if self._slot[j] > 0 else {},
                )
                for j in range(self.num_envs)
            )
        out = self._outcome  # rgb_array
        # slot 0: (auto)reset since the last step, so no marks, as after SchedulingEnv.reset
        return tuple(
            self._frame.draw(self._slot[j], self._age[j], out.sent[j], out.delivered[j], self._last["cost"][j])
            if self._slot[j] > 0
            else self._frame.draw(0, self._age[j])
            for j in range(self.num_envs)
        )

    def single_env(self, **overrides) -> SchedulingEnv:
        """A single :class:`SchedulingEnv` with the same network, horizon and AoI cap."""
        kwargs = dict(network=self.network, horizon=self.horizon, max_age=self.max_age, render_mode=self.render_mode)
        kwargs.update(overrides)
        return SchedulingEnv(**kwargs)

    def __repr__(self) -> str:
        return f"SchedulingVectorEnv(num_envs={self.num_envs}, {self.network.describe()})"
