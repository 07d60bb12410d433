"""``matbp/Scheduling-v0``: the base station's scheduling problem under the hard capacity C."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from matbp_envs.core.observations import SchedulingObservation
from matbp_envs.core.scheduling import SchedulingModel, check_scores
from matbp_envs.model import check_int, make_network

__all__ = ["SchedulingEnv", "MultiBinaryRequests", "build_scheduling", "render_text"]


def build_scheduling(network, network_kwargs: dict, max_age, horizon, render_mode, render_modes):
    """What the single and the vector env share: network, core model, horizon, spaces, observation."""
    if network is None:
        network = make_network(**network_kwargs)
    if render_mode is not None and render_mode not in render_modes:
        raise ValueError(f"render_mode must be one of {render_modes} or None, got {render_mode!r}")
    model = SchedulingModel(network, max_age=max_age)
    n, k = network.n_agents, network.n_types
    action_space = spaces.Box(-1.0, 1.0, (n,), np.float32)
    high = np.ones((n, 1 + k), dtype=np.float32)
    high[:, 0] = model.max_age
    observation_space = spaces.Box(np.zeros_like(high), high, dtype=np.float32)
    return (network, model, check_int("horizon", horizon, 1), action_space, observation_space,
            SchedulingObservation(network))


def render_text(slot: int, horizon: int, network, age: np.ndarray, last: dict) -> str:
    return (f"slot {slot}/{horizon}  {network.describe()}\n"
            f"AoI mean {age.mean():.2f} max {age.max()}  last slot: cost {last.get('cost', 0):.3f}, "
            f"attempts {last.get('attempts', 0)}, deliveries {last.get('deliveries', 0)}\n")


class SchedulingEnv(gym.Env):
    """
    ## Description

    A base station (BS) serves N agents over a downlink that carries at most C packets per slot and
    erases each packet independently with probability p ("Large Population Games on Constrained
    Unreliable Networks", Section III). Agent i's age of information tau_i (slots since its decoder
    last received its state) costs c(tau) = tau * w(tau) per slot, where
    w(tau) = sum_{l=1..tau} tr((A^{l-1})^T A^{l-1} C_W) is the expected squared estimation error of
    its type. The agent controlling the BS picks, every slot, which agents to send.

    ## Action Space

    `Box(-1, 1, (N,), float32)`: a priority score per agent. Agents with score > 0 request a slot;
    if more than C request, the C highest scores are sent; ties go to the larger AoI, then to the
    env's RNG. Finite values outside [-1, 1] are clipped; NaN, inf or a wrong shape raise
    `ValueError` and leave the state unchanged. Every reference scheduler of
    `matbp_envs.policies.schedulers` is such a score (e.g. MATB-P: 1 for the relaxed policy's requests,
    -1 otherwise). `MultiBinaryRequests` wraps the env for `MultiBinary(N)` requests (projection:
    largest AoI first).

    ## Observation Space

    `Box(0, high, (N, 1 + n_types), float32)`, one row per agent (agents ordered by type):

    | Column     | Observation                          | Min | Max       |
    |------------|--------------------------------------|-----|-----------|
    | 0          | AoI tau_i                            | 0   | `max_age` |
    | 1 + phi    | 1 if agent i is of type phi, else 0  | 0   | 1         |

    The type identifies the weight w(.) (and c(.)) of the agent; the types themselves are in
    `env.unwrapped.network.types`.

    ## Rewards

    `-(1/N) sum_i c(tau_i)` for the ages at the start of the slot (the cost of the slot), so the
    return is minus the total cost per agent.

    ## Starting State

    Every agent starts at tau = 0.

    ## Episode End

    No termination. Truncation after `horizon` slots.

    The AoI saturates at `max_age` (default: the largest tau <= 1000 with c(tau) <= 1e100 for every
    type; 790 for the paper preset), so a policy that never sends an agent meets a bounded, finite
    cost instead of an overflow; `info["saturated"]` counts the agents at the cap. No reasonable
    scheduler comes near it.

    ## Info

    `cost` (the slot's mean cost), `requests`, `attempts`, `deliveries`, `saturated`, `slot`.

    ## Arguments

    ```python
    import gymnasium as gym, matbp_envs
    env = gym.make("matbp/Scheduling-v0", n_agents=100, capacity=25, erasure_prob=0.2)
    ```

    | Argument         | Default    | Meaning                                                 |
    |------------------|------------|---------------------------------------------------------|
    | `n_agents`       | 100        | N                                                       |
    | `capacity`       | None       | C, integer in [1, N)                                    |
    | `capacity_ratio` | None       | alpha, C = round(alpha N) (default 0.25 if no capacity) |
    | `erasure_prob`   | 0.2        | p in [0, 1)                                             |
    | `agent_types`    | None       | sequence of `AgentType`                                 |
    | `preset`         | "paper"    | named type set, used when `agent_types` is None         |
    | `counts`         | None       | explicit agents per type                                |
    | `horizon`        | 1000       | slots per episode (truncation)                          |
    | `max_age`        | None       | AoI cap (see Episode End)                               |
    | `network`        | None       | a ready `Network` (instead of the network arguments)    |

    ## Version History

    * v0: initial version.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, n_agents: int = 100, capacity: int | None = None,
                 capacity_ratio: float | None = None, erasure_prob: float = 0.2,
                 agent_types=None, preset: str | None = None, counts=None, horizon: int = 1000,
                 max_age: int | None = None, network=None, render_mode: str | None = None):
        (self.network, self.model, self.horizon, self.action_space, self.observation_space,
         self._obs) = build_scheduling(
            network, dict(n_agents=n_agents, capacity=capacity, capacity_ratio=capacity_ratio,
                          erasure_prob=erasure_prob, agent_types=agent_types, preset=preset,
                          counts=counts), max_age, horizon, render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        self.max_age = self.model.max_age
        self._age = self.model.initial_age()
        self._slot = 0
        self._last: dict[str, Any] = {}
        self._stream = None

    def _observation(self) -> np.ndarray:
        return self._obs(self._age[0])

    @property
    def age(self) -> np.ndarray:
        """Current AoI of every agent (a copy), shape (N,)."""
        return self._age[0].copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._stream = self.model.channel_stream([self.np_random])
        self._age = self.model.initial_age()
        self._slot = 0
        self._last = {}
        return self._observation(), {"slot": 0}

    def step(self, action):
        scores = check_scores(action, self.action_space.shape, "action")
        if self._stream is None:
            self._stream = self.model.channel_stream([self.np_random])
        self._age, out = self.model.step(self._age, scores[None], self._stream)
        self._slot += 1
        info = {"cost": float(out.cost[0]), "requests": int(out.requests[0]),
                "attempts": int(out.attempts[0]), "deliveries": int(out.deliveries[0]),
                "saturated": int(out.saturated[0]), "slot": self._slot}
        self._last = info
        return self._observation(), -info["cost"], False, self._slot >= self.horizon, info

    def render(self):
        if self.render_mode != "ansi":
            return None
        return render_text(self._slot, self.horizon, self.network, self._age[0], self._last)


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
