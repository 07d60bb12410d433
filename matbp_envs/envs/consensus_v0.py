"""``consensus_v0``: the N-agent consensus game over the constrained unreliable downlink (PettingZoo).

```python
from matbp_envs import consensus_v0
env = consensus_v0.parallel_env(n_agents=900, capacity_ratio=0.45, erasure_prob=0.2)
observations, infos = env.reset(seed=0)
```

| Import             | `from matbp_envs import consensus_v0`                                          |
|--------------------|--------------------------------------------------------------------------------|
| Actions            | Continuous                                                                     |
| Parallel API       | Yes                                                                            |
| Manual Control     | No                                                                             |
| Agents             | `agents = ['agent_0', ..., 'agent_{N-1}']` (ordered by type)                   |
| Agents count       | N (`n_agents`, default 100)                                                    |
| Action shape       | (m,) (paper preset: (1,))                                                      |
| Action values      | [-u_max, u_max] (`u_max` default 1e4)                                          |
| Observation shape  | (n + 2 + n_types,) (paper preset: (6,))                                        |
| Observation values | Z in [-z_max, z_max], AoI in [0, max_age], k / horizon in [0, 1], type one-hot |
| State shape        | (N (2 n + 1),): X, Z and AoI of every agent (paper preset: (3 N,))             |
| State values       | X and Z in [-z_max, z_max], AoI in [0, max_age]                                |

See `ConsensusEnv` for the full description.
"""

from __future__ import annotations

import operator
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec_wrapper

from matbp_envs.envs.arguments import keyword_only_after_first
from matbp_envs.envs.rendering import ConsensusFrame, show_frame, warn_no_render_mode
from matbp_envs.envs.reset import ResetNeeded, check_reset_args
from matbp_envs.envs.spec import U_MAX, Z_MAX, ConsensusSpec
from matbp_envs.model import check_choice, check_int, check_real_array, holds_bool, renamed_keyword

__all__ = [
    "ConsensusEnv",
    "ConsensusAEC",
    "parallel_env",
    "env",
    "raw_env",
    "U_MAX",
    "Z_MAX",
    "INFO_KEYS",
]

# an agent's info, after reset as after a step (the vector env batches them in this order)
INFO_KEYS = ("cost", "sent", "delivered", "slot", "requests", "attempts", "deliveries", "saturated", "over_capacity")
REWARD_FLOOR = -1e300
_DTYPE = operator.attrgetter("dtype")


def _stack_real(values: list) -> np.ndarray | None:
    """The actions as one float64 array, or None if some action is not an array of real numbers
    (bool, complex, strings, None...) or the shapes differ; stacking alone would turn a bool
    among numbers into 0 or 1."""
    if set(map(type, values)) == {np.ndarray}:  # the usual case: one look at each dtype
        if not all(d.kind in "iuf" for d in set(map(_DTYPE, values))):
            return None
        try:
            return np.array(values, dtype=np.float64)
        except ValueError:  # ragged
            return None
    try:
        U = np.asarray(values)
    except ValueError:
        return None
    if U.dtype.kind not in "iuf" or holds_bool(values):
        return None
    return U.astype(np.float64)


class ConsensusEnv(ParallelEnv):
    """
    ## Description

    N agents of a few types ("Large Population Games on Constrained Unreliable Networks",
    Sections II and V) each control a linear plant X' = A X + B U + W, W ~ N(0, C_W), and want
    to stay close to the population mean mu^N = (1/N) sum_j X_j at little control effort. An
    agent does not see its state: its decoder receives X only when the base station (BS) sends
    the agent's packet over a downlink of capacity C packets per slot that erases each packet
    with probability p (its type's p, when the types' links differ), and otherwise predicts Z_k = A Z_{k-1} + B U_{k-1}. The BS schedules with
    a fixed reference policy (MATB-P by default) from the ages of information, exactly the MDP of
    `matbp/Scheduling-v0`: with the same seed and scheduler, the ages and the schedule are the
    same as there (the scheduler draws its randomness from `streams.scheduler_rng(seed)`).

    One `step` is one slot k: the agents apply U_k (computed from the observation of slot k);
    each pays ||X_k - mu^N_k||^2_Q + ||U_k||^2_R; X_{k+1} = A X_k + B U_k + W_k; then the BS
    schedules slot k+1 and the decoders update, giving the observation of slot k+1. `reset`
    schedules slot 0. The dynamics run on the batched core `matbp_envs.core.consensus` (R = 1),
    the same code as the evaluation harness; dicts are built only at the API boundary.

    ## Observation Space

    Per agent, `Box(low, high, (n + 2 + n_types,), float32)` (the same object for every agent):

    | Index          | Observation                                        | Min      | Max       |
    |----------------|----------------------------------------------------|----------|-----------|
    | 0 .. n-1       | decoder estimate Z_k (clipped to +-z_max)          | -z_max   | z_max     |
    | n              | AoI after slot k's delivery (0 if Z_k = X_k)       | 0        | `max_age` |
    | n + 1          | k / horizon                                        | 0        | 1         |
    | n + 2 + phi    | 1 if the agent is of type phi, else 0              | 0        | 1         |

    The AoI is tau_{k+1} of the scheduling MDP: slots since the decoder last received X, so
    w(AoI) is the variance of X_k - Z_k; it saturates at `max_age`. Z is clipped *in the
    observation only* to +-`z_max` (default 1e5, far above the |Z| the MFE controller reaches on
    the paper's settings: docs/results.md, Action and observation bounds); the decoder itself is
    not clipped. The types' matrices are in `env.network.types` (the one-hot says which applies).

    ## Action Space

    `Box(-u_max, u_max, (m,), float32)`: the control U_k. Any finite real value outside the box
    is clipped to it (float64 values beyond float32's range too). A missing or extra agent, a
    wrong shape, or NaN/inf raise `ValueError`; values that are not real numbers (None, bool,
    complex, strings, objects) raise `TypeError`; the message names the agent and the state is
    unchanged. In the AEC version (`raw_env`, `env`) each agent's action is checked when the
    agent gives it, so a bad action (None included) fails at once and the agent may try again.

    Default `u_max` = 1e4, chosen so that the box practically never binds for the MFE controller
    (`matbp_envs.policies.controllers`, U = -K_1 Z - K_2 g) on the paper's settings: its |U| is
    far below it, and only at the harshest points of the paper's Fig. 2 grid (small alpha, large
    p), where the unstable type (A = 1.15) meets long AoIs, does its tail reach it
    (docs/results.md, Action and observation bounds). An RL agent needs an action rescaling
    wrapper anyway (the typical |U| is a few units), which leaves the env's semantics alone;
    pass a smaller `u_max` to restrict the agents.

    ## Rewards

    `-(||X_k - mu^N_k||^2_Q + ||U_k||^2_R)` for each agent (the clipped U), mu^N_k the mean of
    X_k over all N agents; always finite (floored at -1e300).

    ## Starting State

    X_0 ~ N(x0_mean, x0_cov) of the agent's type (paper preset: means 5, 0, -5, unit variance;
    override with `x0_mean`, `x0_std` or `x0_cov`); every AoI 0; the decoder's prior for slot 0
    is the type's x0_mean (`z_prior="mean"`) or 0 (`z_prior="zero"`, the paper's convention);
    then slot 0 is scheduled and delivered agents see Z_0 = X_0. `reset(seed=s)` uses the
    streams `matbp_envs.core.streams.run_streams(s)` (channel, scheduler, noise) of the harness's
    run s; without a seed, the episode seed is drawn from a generator seeded by the last seed
    given (`env.episode_seed` tells which). A seed is None or a non-negative integer of any size
    (Python or numpy; a bool, a float or a string is a `TypeError`, a negative one a
    `ValueError`), checked before anything changes.

    ## Episode End

    No termination. Truncation of every agent after `horizon` steps; `agents` is then empty and
    `step` raises `RuntimeError` until `reset` is called, as in `matbp/Scheduling-v0`
    (PettingZoo's `OrderEnforcingWrapper` in `env()` warns and drops such a step before it
    reaches the env). Before the first successful `reset`, `step` raises Gymnasium's
    `ResetNeeded` in the parallel env and in both AEC envs (`env()`'s is also the AssertionError
    that PettingZoo's `OrderEnforcingWrapper` raises), as in `matbp/Scheduling-v0` and its vector
    env; the raw AEC env's `step` after every
    agent has stepped out raises a `RuntimeError` saying the episode ended. A refused `reset` (a
    bad `seed` or `options`) changes nothing. The last observation is that of slot `horizon` (scheduled as usual, so
    the episode consumes `horizon + 1` scheduling slots). X and Z saturate at +-1e100 per
    coordinate (never reached by a stabilising policy), so no output is ever NaN or inf.

    ## Info

    Per agent: `cost`, the agent's cost of the step (minus its reward; 0.0 after `reset`, when no
    step has been paid), as `info["cost"]` is the slot's cost in `matbp/Scheduling-v0`; and, for
    the slot of the returned observation, `sent`, `delivered` (this agent) and the slot totals
    `slot`, `requests`, `attempts`, `deliveries`, `saturated` (AoIs at the cap), `over_capacity`
    (more than C attempts in the slot: infeasible for the network). `reset` and `step` give the
    same keys.

    `scheduler="relaxed"` runs the relaxed problem, with C not enforced (`env.enforces_capacity`
    is False): its slots may carry more than C attempts, which `over_capacity` marks; a game
    played with it is infeasible for the network, a reference point only.

    ## Arguments

    ```python
    consensus_v0.parallel_env(n_agents=900, capacity_ratio=0.45, erasure_prob=0.2,
                              scheduler="matbp", horizon=500)
    ```

    | Argument         | Default   | Meaning                                                    |
    |------------------|-----------|------------------------------------------------------------|
    | `n_agents`       | 100       | N                                                          |
    | `capacity`       | None      | C, integer in [1, N)                                       |
    | `capacity_ratio` | None      | alpha, C = round(alpha N) (default 0.25 if no capacity)    |
    | `erasure_prob`   | 0.2       | p in [0, 1), or a sequence of one p per type               |
    | `agent_types`    | None      | sequence of `AgentType` (all with the same n and m)        |
    | `preset`         | "paper"   | named type set, used when `agent_types` is None            |
    | `counts`         | None      | explicit agents per type                                   |
    | `network`        | None      | a ready `Network`; `n_agents` to `counts` must then be     |
    |                  |           | left out (`ValueError` otherwise)                          |
    | `horizon`        | 500       | steps per episode (truncation)                             |
    | `max_cycles`     | None      | PettingZoo's name for `horizon` (give one of the two)      |
    | `max_age`        | None      | AoI cap (default as in `matbp/Scheduling-v0`)              |
    | `x0_mean`        | None      | initial mean: a scalar or one entry per type               |
    | `x0_std`         | None      | initial std (covariance std^2 I), scalar or per type       |
    | `x0_cov`         | None      | initial covariance, scalar or one n x n matrix per type    |
    | `scheduler`      | "matbp"   | a reference scheduler's name, or an object/callable with   |
    |                  |           | `scores(age, rngs) -> float32 (R, N)` (R = 1 here)         |
    | `u_max`          | 1e4       | action bound                                               |
    | `z_max`          | 1e5       | observation bound of Z                                     |
    | `z_prior`        | "mean"    | decoder prior before any packet: "mean" or "zero"          |
    | `render_mode`    | None      | "human" (a window), "ansi" (text) or "rgb_array" (frame)   |
    | `core`           | None      | "numba" (compiled) or "numpy" (reference):                 |
    |                  |           | same bits; None: numba if installed                        |
    | `problem_spec`   | None      | a `ConsensusSpec` (`matbp_envs.envs.spec`) in place of the |
    |                  |           | arguments above but `render_mode`                          |

    The arguments are keyword-only after `n_agents` (`parallel_env`, `raw_env` and `env` take
    keywords only), the ones shared with `matbp/Scheduling-v0` first and in its order, then the
    game's; a call of `ConsensusEnv` that gives more positionally is read in the old order
    (`ConsensusEnv.LEGACY_ORDER`) with a `DeprecationWarning`.

    ## State

    `state()` is the global state for centralised critics (MAPPO, QMIX-style mixers): per agent,
    in agent order, X_k, Z_k (each clipped to +-z_max, as Z is in the observation) and the AoI,
    float32 of shape (N (2 n + 1),), in `state_space`.

    ## Rendering

    `render_mode="rgb_array"`: a 300 x 640 frame drawn with numpy (a few ms at N = 1000): the
    histogram of X (coordinate 0) stacked by type with the mean mu^N, each agent's AoI against
    its decoder error |X - Z| (log scale), the type legend, the slot, the deliveries against C and
    the last slot's mean cost. `"human"` shows that frame in a matplotlib window at every `reset`
    and `step` (nothing where no display exists); `"ansi"` is a text summary of the type means and
    the schedule. Without a render mode `render()` warns and returns None (Gymnasium's
    convention), as `matbp/Scheduling-v0` does; before the first `reset`, `render()` and `state()`
    raise `ResetNeeded`.

    ## Version History

    * v0, matbp-envs 0.3.0: `problem_spec=` takes the game's settings as one frozen
      `ConsensusSpec` (`env.problem_spec` holds it either way); `backend=` is now `core=` (the old
      name still works, with a `DeprecationWarning`). Results are unchanged.
    * v0, matbp-envs 0.2.0: `max_cycles`, `state()` and `state_space`, `render_mode="human"` and
      the numpy-drawn `rgb_array` frame; `erasure_prob` one p per type; `backend=`; each agent's
      info has its `cost` (minus its reward) and `over_capacity`; the arguments after `n_agents`
      are keyword-only, in the order of `matbp/Scheduling-v0` (old positional calls still work,
      with a `DeprecationWarning`); `step`, `render()` and `state()` raise `ResetNeeded` before
      the first `reset` (the AEC envs too); a refused `reset` changes nothing. The dynamics are
      v0's; values may differ from 0.1.0 in their last bits (arithmetic that does not depend on
      the CPU).
    * v0, matbp-envs 0.1.0: initial version.
    """

    metadata = {
        "name": "consensus_v0",
        "render_modes": ["human", "ansi", "rgb_array"],
        "is_parallelizable": True,
        "render_fps": 4,
    }

    # the order of the arguments before they became keyword-only (still read, with a warning)
    LEGACY_ORDER = (
        "n_agents",
        "capacity",
        "capacity_ratio",
        "erasure_prob",
        "agent_types",
        "preset",
        "counts",
        "network",
        "horizon",
        "x0_mean",
        "x0_std",
        "x0_cov",
        "scheduler",
        "u_max",
        "z_max",
        "max_age",
        "z_prior",
        "render_mode",
        "core",
        "max_cycles",
        "problem_spec",  # new, keyword-only
    )

    @renamed_keyword("backend", "core")
    @keyword_only_after_first(LEGACY_ORDER)
    def __init__(
        self,
        n_agents: int | None = None,
        *,
        capacity: int | None = None,
        capacity_ratio: float | None = None,
        erasure_prob: float | Sequence[float] | None = None,
        agent_types=None,
        preset: str | None = None,
        counts=None,
        network=None,
        horizon: int | None = None,
        max_cycles: int | None = None,
        max_age: int | None = None,
        x0_mean=None,
        x0_std=None,
        x0_cov=None,
        scheduler: Any = "matbp",
        u_max: float = U_MAX,
        z_max: float = Z_MAX,
        z_prior: str = "mean",
        render_mode: str | None = None,
        core: str | None = None,
        problem_spec: ConsensusSpec | None = None,
    ):
        horizon = _resolve_horizon(horizon, max_cycles)
        spec = ConsensusSpec.of(problem_spec, **ConsensusSpec.keywords(locals()))
        check_choice("render_mode", render_mode, (None, *self.metadata["render_modes"]))
        self.problem_spec, self.network, self.horizon = spec, spec.network, spec.horizon
        self.u_max, self.z_max = spec.u_max, spec.z_max
        self.model = spec.model()
        act_space, obs_space = spec.spaces()
        self._obs = spec.observation()
        self.scheduler = self.model.scheduler
        self.render_mode = render_mode
        self.max_age = self.model.max_age
        self.enforces_capacity = self.model.scheduling.enforce_capacity
        self.n, self.m = self.model.n, self.model.m
        self.possible_agents = [f"agent_{i}" for i in range(self.network.n_agents)]
        self.agents: list[str] = []
        self.observation_spaces = dict.fromkeys(self.possible_agents, obs_space)
        self.action_spaces = dict.fromkeys(self.possible_agents, act_space)
        self._state = None
        self._seed_rng: np.random.Generator | None = None
        self.episode_seed: int | None = None
        self._last_cost: np.ndarray | None = None
        self._last_u: np.ndarray | None = None
        self._frame: ConsensusFrame | None = None
        self._window: dict = {}
        N, n = self.network.n_agents, self.n
        high = np.tile(np.concatenate([np.full(2 * n, self.z_max), [self.max_age]]), N).astype(np.float32)
        low = np.tile(np.concatenate([np.full(2 * n, -self.z_max), [0.0]]), N).astype(np.float32)
        self.state_space = spaces.Box(low, high, dtype=np.float32)

    @property
    def max_cycles(self) -> int:
        """PettingZoo's name for the horizon: steps per episode (set it to change the horizon from
        the next ``reset`` on)."""
        return self.horizon

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self.problem_spec = self.problem_spec.replace(horizon=check_int("max_cycles", value, 1))
        self.horizon = self.problem_spec.horizon
        self._obs = self.problem_spec.observation()
        self._frame = None

    # -- PettingZoo API -------------------------------------------------------------------

    def observation_space(self, agent):
        return self.observation_spaces[agent]

    def state(self) -> np.ndarray:
        """The global state (for centralised critics): per agent, in agent order, its state X,
        its decoder's estimate Z (each clipped to +-z_max, as in the observation) and its AoI,
        float32 of shape (N * (2 n + 1),) in ``state_space``."""
        if self._state is None:
            raise ResetNeeded("call reset() before state()")
        s = self._state
        out = np.empty((self.network.n_agents, 2 * self.n + 1), dtype=np.float32)
        np.clip(s.X[0], -self.z_max, self.z_max, out=out[:, : self.n], casting="unsafe")
        np.clip(s.Z[0], -self.z_max, self.z_max, out=out[:, self.n : 2 * self.n], casting="unsafe")
        out[:, -1] = s.age[0]
        return out.reshape(-1)

    def action_space(self, agent):
        return self.action_spaces[agent]

    @property
    def core_state(self):
        """The core's :class:`~matbp_envs.core.consensus.ConsensusState` (R = 1; live, not a copy)."""
        return self._state

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start an episode. ``seed`` s gives the streams ``run_streams(s)`` of the harness's run s.

        Without a seed, the episode seed comes from a generator seeded by the last seed given
        (or from OS entropy if none was), so a seeded sequence of episodes is reproducible.
        """
        seed = check_reset_args(seed, options)
        if seed is not None:
            self._seed_rng = np.random.default_rng(seed)
        else:
            if self._seed_rng is None:
                self._seed_rng = np.random.default_rng()
            seed = int(self._seed_rng.integers(0, 2**63 - 1))
        self.episode_seed = seed
        self._state = self.model.reset([seed])
        self.model.observe(self._state)
        self.agents = self.possible_agents[:]
        self._agent_set = frozenset(self.agents)
        self._last_cost = self._last_u = None
        if self.render_mode == "human":
            self.render()
        return self._observations(), self._infos()

    def step(self, actions: dict):
        if self._state is None:
            raise ResetNeeded("call reset() before step()")
        if not self.agents:
            raise RuntimeError(
                f"the episode ended: it was truncated at slot {self.horizon} (the "
                "horizon); call reset() to start a new one"
            )
        U = self._actions_to_array(actions)
        cost = self.model.apply(self._state, U, check=False)[0]
        self.model.observe(self._state)
        rewards = -cost
        if not np.isfinite(rewards).all():  # only if a cost overflowed: keep outputs finite
            rewards = np.nan_to_num(rewards, nan=REWARD_FLOOR, neginf=REWARD_FLOOR)
        np.maximum(rewards, REWARD_FLOOR, out=rewards)
        self._last_cost, self._last_u = cost, U[0]
        agents = self.agents
        truncated = self._state.k >= self.horizon
        rewards = rewards.tolist()
        obs, infos = self._observations(), self._infos([-r for r in rewards])
        rew = dict(zip(agents, rewards))
        terminations = dict.fromkeys(agents, False)
        truncations = dict.fromkeys(agents, truncated)
        if truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rew, terminations, truncations, infos

    def _actions_to_array(self, actions) -> np.ndarray:
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> action, got {type(actions).__name__}")
        agents = self.agents
        if len(actions) != len(agents) or actions.keys() != self._agent_set:
            missing = [a for a in agents if a not in actions]
            extra = [a for a in actions if a not in self._agent_set]
            raise ValueError(
                f"actions must have exactly one entry per live agent; missing "
                f"{missing[:5]}{'...' if len(missing) > 5 else ''}, unexpected "
                f"{extra[:5]}{'...' if len(extra) > 5 else ''}"
            )
        values = list(map(actions.__getitem__, agents))
        U = _stack_real(values)
        if U is None or U.shape != (len(agents), self.m):
            # name the first agent whose action is not a real (m,) array
            U = np.stack([self._agent_action(a, actions[a]) for a in agents])
        if not np.isfinite(U).all():
            bad = [agents[i] for i in np.flatnonzero(~np.isfinite(U).all(axis=1))[:5]]
            raise ValueError(f"actions must be finite; NaN or inf for {bad}")
        np.clip(U, -self.u_max, self.u_max, out=U)
        return U[None]

    def _agent_action(self, agent: str, action) -> np.ndarray:
        """One agent's action as float64 (m,); the errors name the agent."""
        return check_real_array(f"the action of {agent}", action, (self.m,)).astype(np.float64)

    def _observations(self) -> dict:
        s = self._state
        return dict(zip(self.agents, self._obs(s.Z[0], s.age[0], s.k)))

    def _infos(self, costs: list[float] | None = None) -> dict:
        """Per agent: ``costs`` (minus the rewards; None at reset: 0.0) and the schedule of slot k."""
        out, k = self._state.outcome, self._state.k
        attempts = int(out.attempts[0])
        base = {
            "cost": 0.0,
            "sent": False,
            "delivered": False,
            "slot": k,
            "requests": int(out.requests[0]),
            "attempts": attempts,
            "deliveries": int(out.deliveries[0]),
            "saturated": int(out.saturated[0]),
            "over_capacity": attempts > self.network.capacity,
        }
        infos = {}
        if costs is None:
            costs = [0.0] * len(self.agents)
        for a, c, s, d in zip(self.agents, costs, out.sent[0].tolist(), out.delivered[0].tolist()):
            info = infos[a] = base.copy()  # a copy per agent (cheaper than a dict display)
            info["cost"] = c
            if s:
                info["sent"] = True
                info["delivered"] = d
        return infos

    # -- rendering ------------------------------------------------------------------------

    def render(self):
        if self._state is None:
            raise ResetNeeded("call reset() before render()")
        if self.render_mode is None:
            warn_no_render_mode("consensus_v0.parallel_env(...")
            return None
        if self.render_mode == "ansi":
            return self._render_ansi()
        if self.render_mode == "human":
            show_frame(self._render_rgb(), "consensus_v0", self._window)
            return None
        return self._render_rgb()

    def _type_means(self):
        s = self._state
        return [
            (t.label, s.X[0, sl].mean(axis=0), s.Z[0, sl].mean(axis=0))
            for t, sl in zip(self.network.types, self.model.type_slices)
            if sl.stop > sl.start
        ]

    def _render_ansi(self) -> str:
        s, out = self._state, self._state.outcome

        def fmt(v):
            return np.array2string(np.asarray(v), precision=3, floatmode="fixed", separator=", ", max_line_width=60)

        lines = [
            f"consensus_v0  slot {s.k}/{self.horizon}  {self.network.describe()}  "
            f"scheduler {getattr(self.scheduler, 'name', '') or type(self.scheduler).__name__}",
            f"mu^N = {fmt(s.X[0].mean(axis=0))}",
        ]
        for label, xm, zm in self._type_means():
            lines.append(f"  type {label:<10} mean X {fmt(xm)}  mean Z {fmt(zm)}")
        if self._last_cost is not None:
            lines.append(
                f"last step: mean cost {float(np.mean(self._last_cost)):.4g}, "
                f"mean |U| {float(np.abs(self._last_u).mean()):.4g}"
            )
        lines.append(
            f"slot {s.k} schedule: requests {int(out.requests[0])}, attempts "
            f"{int(out.attempts[0])}/{self.network.capacity}, deliveries "
            f"{int(out.deliveries[0])}; AoI mean {s.age[0].mean():.2f}, max {int(s.age[0].max())}"
        )
        return "\n".join(lines) + "\n"

    def _render_rgb(self) -> np.ndarray:
        if self._frame is None:
            self._frame = ConsensusFrame(self.network, self.max_age, self.horizon)
        s = self._state
        cost = None if self._last_cost is None else float(np.mean(self._last_cost))
        return self._frame.draw(s.X[0], s.Z[0], s.age[0], s.k, int(s.outcome.deliveries[0]), cost)

    def close(self):
        figure = self._window.pop("figure", None)
        self._window.clear()
        if figure is not None:
            import matplotlib.pyplot as plt

            plt.close(figure)


def _resolve_horizon(horizon, max_cycles) -> int:
    """The horizon from ``horizon`` or its PettingZoo name ``max_cycles`` (500 if neither)."""
    if horizon is not None and max_cycles is not None and horizon != max_cycles:
        raise ValueError(
            f"horizon={horizon!r} and max_cycles={max_cycles!r} name the same thing (steps per "
            "episode): give one of them"
        )
    return 500 if horizon is None and max_cycles is None else (horizon if horizon is not None else max_cycles)


def parallel_env(**kwargs) -> ConsensusEnv:
    """The PettingZoo parallel env (see :class:`ConsensusEnv` for the arguments)."""
    return ConsensusEnv(**kwargs)


def _checked_aec_action(aec, action):
    """The action of ``aec``'s selected agent, checked: None only for an agent that is done."""
    agent = aec.agent_selection
    if aec.terminations[agent] or aec.truncations[agent]:
        return action
    shape = aec.action_space(agent).shape
    if action is None:
        raise TypeError(
            f"{agent} is not done: its action must be a real array of shape {shape}, "
            "got None (None is for agents that are done)"
        )
    return check_real_array(f"the action of {agent}", action, shape)


class ConsensusAEC(parallel_to_aec_wrapper):
    """The AEC version of :class:`ConsensusEnv` (PettingZoo's ``parallel_to_aec``), which checks
    each agent's action when the agent gives it.

    A live agent's action must be a real (m,) array: None, a wrong shape, NaN/inf or a non-real
    value raises at once, naming the agent, and the cycle is unchanged (the agent may give a valid
    action next). None stays the action of agents that are done, as PettingZoo wants. ``step``
    before ``reset`` raises ``ResetNeeded``, and after the episode (every agent stepped out) a
    RuntimeError saying so.
    """

    def step(self, action):
        if getattr(self, "agent_selection", None) is None:
            raise ResetNeeded("call reset() before step()")
        if not self.agents:
            raise RuntimeError(
                f"the episode ended: it was truncated at slot {self.env.horizon} (the horizon) and every "
                "agent has stepped out; call reset() to start a new one"
            )
        super().step(_checked_aec_action(self, action))


class _CheckedActions(wrappers.BaseWrapper):
    """The checks of :class:`ConsensusAEC`, outside PettingZoo's clip wrapper (whose own errors
    do not name the agent)."""

    def step(self, action):
        super().step(_checked_aec_action(self, action))

    def __str__(self) -> str:
        return str(self.env)


class _OrderResetNeeded(ResetNeeded, AssertionError):
    """``ResetNeeded``, and the AssertionError PettingZoo's ``OrderEnforcingWrapper`` raises."""


class _OrderEnforcing(wrappers.OrderEnforcingWrapper):
    """PettingZoo's order checks, with ``ResetNeeded`` for a step, render or state before reset
    (a refused reset does not count as one)."""

    def reset(self, seed=None, options=None):
        check_reset_args(seed, options)
        super().reset(seed=seed, options=options)

    def _refuse_before_reset(self, what: str) -> None:
        if not self._has_reset:
            raise _OrderResetNeeded(f"call reset() before {what}()")

    def step(self, action):
        self._refuse_before_reset("step")
        super().step(action)

    def render(self):
        self._refuse_before_reset("render")
        return super().render()

    def state(self):
        self._refuse_before_reset("state")
        return super().state()

    def __str__(self) -> str:  # as PettingZoo's own order wrapper shows itself: the env's name
        return str(self.env)


def raw_env(**kwargs) -> ConsensusAEC:
    """The AEC version: ``ConsensusAEC(parallel_env(**kwargs))``, PettingZoo's
    ``parallel_to_aec`` with each action checked as it is given."""
    return ConsensusAEC(parallel_env(**kwargs))


def env(**kwargs):
    """The AEC version with PettingZoo's usual wrappers (clip out-of-bounds actions, order checks),
    each action checked as in :class:`ConsensusAEC` before them."""
    e = raw_env(**kwargs)
    e = wrappers.ClipOutOfBoundsWrapper(e)
    return _OrderEnforcing(_CheckedActions(e))
