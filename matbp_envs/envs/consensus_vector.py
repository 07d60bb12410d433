"""Native vector env for ``consensus_v0``: K copies of the game as one batch of the core.

Every agent of every copy is one sub-env (parameter sharing, what SuperSuit's
``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1`` give), and the K copies are the
R = K runs of :class:`~matbp_envs.core.consensus.ConsensusModel`, so one ``step`` is one batched
slot of K x N agents, with no dict and no Python loop over copies or agents::

    from matbp_envs.envs.consensus_vector import ConsensusVectorEnv
    envs = ConsensusVectorEnv(8, n_agents=100, capacity_ratio=0.45)
    obs, info = envs.reset(seed=0)          # obs: (8 * 100, n + 2 + n_types)
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from matbp_envs.core.observations import ConsensusObservation
from matbp_envs.envs.consensus_v0 import INFO_KEYS, REWARD_FLOOR, ConsensusEnv
from matbp_envs.envs.rendering import warn_no_render_mode
from matbp_envs.envs.reset import ResetNeeded, check_reset_args
from matbp_envs.model import check_int, check_real_array, check_seed

__all__ = ["ConsensusVectorEnv"]


class ConsensusVectorEnv(VectorEnv):
    """
    ## Description

    `num_copies` (K) independent copies of `consensus_v0` (see :class:`ConsensusEnv`: the
    dynamics, spaces, rewards and arguments are the same), stepped as one batch on the batched
    core. The sub-envs are the K x N agents, copy by copy and in agent order within a copy
    (sub-env j N + i is `agent_i` of copy j), so `num_envs` = K N. Copy j reset with seed s_j
    runs `matbp_envs.core.streams.run_streams(s_j)`, exactly as a single `ConsensusEnv` reset with
    s_j does, so the vector env agrees bit for bit with K single envs for the same seeds and
    actions: observations, rewards, truncations and infos, across autoresets.

    ## Spaces

    `single_observation_space` / `single_action_space` are one agent's spaces of
    `ConsensusEnv`; `observation_space` is their batch of K N rows, `action_space` too.

    ## Seeding

    `reset(seed=s)` with an int seeds copy j with s + j (as SuperSuit's `concat_vec_envs_v1`
    does); a list gives one seed per copy. Without a seed, copy j draws its episode seed from a
    generator seeded by the last seed it was given, as `ConsensusEnv.reset()` does, and so does
    every autoreset. Seeds are checked as in `ConsensusEnv` before any copy changes.

    ## Autoreset

    `AutoresetMode.SAME_STEP` (in `metadata["autoreset_mode"]`), the mode SB3 consumes: the copies
    share the horizon, so every copy ends in the same step, whose observation is the first of the
    next episodes; that step's last observations are in `info["final_obs"]` (an object array,
    mask `info["_final_obs"]`) and its infos in `info["final_info"]`. The other modes are not
    offered: with all copies ending together they would only add a dummy step.

    ## Info

    Gymnasium's vector convention (`key` plus boolean mask `_key`, every mask True): per agent,
    the keys of a `ConsensusEnv` agent's info (`cost`, `sent`, `delivered`, `slot`, `requests`,
    `attempts`, `deliveries`, `saturated`, `over_capacity`), after `reset` as after a `step`.

    ## Rendering

    `render_mode` None only: `render()` warns and returns None, as the single envs do without a
    render mode, and raises `ResetNeeded` before `reset`. Render a single `ConsensusEnv` to see
    a copy.

    ## Arguments

    `num_copies` (K, default 1), then every argument of :class:`ConsensusEnv`, keyword-only,
    in its order (`render_mode` must be None).

    ## Version History

    * v0: initial version.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_copies: int = 1, **kwargs):
        self.num_copies = check_int("num_copies", num_copies, 1)
        if kwargs.get("render_mode") is not None:
            raise ValueError(f"render_mode must be None for ConsensusVectorEnv, got {kwargs['render_mode']!r}")
        # a single env checks the arguments and builds the network and the core model
        game = ConsensusEnv(**kwargs)
        self.problem_spec, self.network, self.model = game.problem_spec, game.network, game.model
        self.horizon, self.max_age, self.u_max, self.z_max = game.horizon, game.max_age, game.u_max, game.z_max
        self.n, self.m, self.render_mode = game.n, game.m, None
        self.n_agents = game.network.n_agents
        self.num_envs = self.num_copies * self.n_agents
        self.single_observation_space = game.observation_space(game.possible_agents[0])
        self.single_action_space = game.action_space(game.possible_agents[0])
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._obs = ConsensusObservation(self.network, self.n, self.horizon, self.z_max)
        self._seed_rngs: list[np.random.Generator | None] = [None] * self.num_copies
        self.episode_seeds: tuple[int, ...] | None = None
        self._state = None

    @property
    def core_state(self):
        """The core's :class:`~matbp_envs.core.consensus.ConsensusState` (R = K; live, not a copy)."""
        return self._state

    def _seed_list(self, seed) -> list[int | None]:
        if seed is None:
            return [None] * self.num_copies
        if isinstance(seed, (list, tuple, np.ndarray)):
            if len(seed) != self.num_copies:
                raise ValueError(f"a list of seeds must have num_copies = {self.num_copies} entries, got {len(seed)}")
            return [check_seed(f"seed[{j}]", s) for j, s in enumerate(seed)]
        base = check_seed("seed", seed)
        return [base + j for j in range(self.num_copies)]

    def _start(self, seeds: list[int | None]) -> None:
        """New episodes of every copy: as ``ConsensusEnv.reset`` with these seeds, copy by copy."""
        episode = []
        for j, s in enumerate(seeds):
            if s is not None:
                self._seed_rngs[j] = np.random.default_rng(s)
            else:
                if self._seed_rngs[j] is None:
                    self._seed_rngs[j] = np.random.default_rng()
                s = int(self._seed_rngs[j].integers(0, 2**63 - 1))
            episode.append(s)
        self.episode_seeds = tuple(episode)
        self._state = self.model.reset(episode)
        self.model.observe(self._state)

    def _observations(self) -> np.ndarray:
        s = self._state
        return self._obs(s.Z, s.age, s.k).reshape(self.num_envs, -1)

    def _info_values(self, costs: np.ndarray | None) -> dict[str, np.ndarray]:
        """Every agent's info (the values of ``ConsensusEnv``'s, flattened copy by copy)."""
        out, N, K = self._state.outcome, self.n_agents, self.num_copies
        sent = np.asarray(out.sent, dtype=bool).reshape(-1)
        attempts = np.asarray(out.attempts, dtype=np.int64)

        def per_copy(v):
            return np.repeat(np.asarray(v), N)

        return {
            "cost": np.zeros(K * N) if costs is None else costs,
            "sent": sent,
            "delivered": sent & np.asarray(out.delivered, dtype=bool).reshape(-1),
            "slot": np.full(K * N, self._state.k, dtype=np.int64),
            "requests": per_copy(np.asarray(out.requests, dtype=np.int64)),
            "attempts": per_copy(attempts),
            "deliveries": per_copy(np.asarray(out.deliveries, dtype=np.int64)),
            "saturated": per_copy(np.asarray(out.saturated, dtype=np.int64)),
            "over_capacity": per_copy(attempts > self.network.capacity),
        }

    def _masked(self, values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        info: dict[str, Any] = {}
        for key in INFO_KEYS:
            info[key], info[f"_{key}"] = values[key], np.ones(self.num_envs, dtype=bool)
        return info

    def reset(self, *, seed=None, options: dict | None = None):
        seeds = self._seed_list(seed)
        check_reset_args(None, options)
        if isinstance(seed, (int, np.integer)):
            super().reset(seed=int(seed))
        self._start(seeds)
        return self._observations(), self._masked(self._info_values(None))

    def step(self, actions):
        if self._state is None:
            raise ResetNeeded("call reset() before step()")
        U = check_real_array("actions", actions, self.action_space.shape).astype(np.float64)
        np.clip(U, -self.u_max, self.u_max, out=U)
        cost = self.model.apply(self._state, U.reshape(self.num_copies, self.n_agents, self.m), check=False)
        self.model.observe(self._state)
        rewards = -cost.reshape(-1)
        if not np.isfinite(rewards).all():  # only if a cost overflowed, as in ConsensusEnv
            rewards = np.nan_to_num(rewards, nan=REWARD_FLOOR, neginf=REWARD_FLOOR)
        np.maximum(rewards, REWARD_FLOOR, out=rewards)
        obs = self._observations()
        info = self._masked(self._info_values(-rewards))
        done = self._state.k >= self.horizon
        truncated = np.full(self.num_envs, done)
        if done:
            final_obs = np.empty(self.num_envs, dtype=object)
            final_obs[:] = list(obs)
            self._start([None] * self.num_copies)
            obs = self._observations()
            final_info = info
            info = self._masked(self._info_values(None))
            info["final_obs"], info["_final_obs"] = final_obs, np.ones(self.num_envs, dtype=bool)
            info["final_info"], info["_final_info"] = final_info, np.ones(self.num_envs, dtype=bool)
        return obs, rewards, np.zeros(self.num_envs, dtype=bool), truncated, info

    def render(self):
        if self._state is None:
            raise ResetNeeded("call reset() before render()")
        warn_no_render_mode("consensus_v0.parallel_env(...")  # the vector env draws nothing; a single env does
        return None

    def __repr__(self) -> str:
        return f"ConsensusVectorEnv(num_copies={self.num_copies}, {self.network.describe()})"
