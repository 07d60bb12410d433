"""``matbp/Scheduling-v0``: the base station's scheduling problem under the hard capacity C."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from matbp_envs.core.scheduling import check_scores
from matbp_envs.envs.arguments import keyword_only_after_first
from matbp_envs.envs.rendering import SchedulingFrame, render_text, warn_no_render_mode
from matbp_envs.envs.reset import ResetNeeded, check_reset_args
from matbp_envs.envs.spec import SchedulingSpec
from matbp_envs.model import check_choice, renamed_keyword

__all__ = ["SchedulingEnv", "SchedulingFrame", "render_text", "INFO_KEYS", "RESET_INFO"]

# every info of the env, reset's and step's, has these keys; reset's are RESET_INFO's (no slot played)
INFO_KEYS = ("cost", "requests", "attempts", "deliveries", "saturated", "slot")
RESET_INFO = {"cost": 0.0, "requests": 0, "attempts": 0, "deliveries": 0, "saturated": 0, "slot": 0}


class SchedulingEnv(gym.Env):
    """
    ## Description

    A base station (BS) serves N agents over a downlink that carries at most C packets per slot and
    erases each packet independently with probability p ("Large Population Games on Constrained
    Unreliable Networks", Section III); p may differ between agent types (near and far users),
    each agent's link erasing with its type's p. Agent i's age of information tau_i (slots since its decoder
    last received its state) costs c(tau) = tau * w(tau) per slot, where
    w(tau) = sum_{l=1..tau} tr((A^{l-1})^T A^{l-1} C_W) is the expected squared estimation error of
    its type. The agent controlling the BS picks, every slot, which agents to send.

    ## Action Space

    `Box(-1, 1, (N,), float32)`: a priority score per agent. Agents with score > 0 request a slot;
    if more than C request, the C highest scores are sent; ties go to the larger AoI, then to the
    env's RNG. Any finite real value outside [-1, 1] is clipped (float64 or integer actions too,
    e.g. 1e300 acts as 1); NaN, inf or a wrong shape raise `ValueError`, and values that are not
    real numbers (bool, complex, strings, objects) raise `TypeError`, both leaving the state
    unchanged. Every reference scheduler of `matbp_envs.policies.schedulers` is such a score
    (e.g. MATB-P: 1 for the relaxed policy's requests, -1 otherwise). `MultiBinaryRequests` wraps the env for `MultiBinary(N)` requests (projection:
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

    Every agent starts at tau = 0. `reset(seed=s)` takes None or a non-negative integer of any
    size (a Python or numpy integer; not a bool, not a float: `TypeError`; negative:
    `ValueError`), checked before anything changes.

    ## Episode End

    No termination. Truncation after `horizon` slots. The episode is then over: `step` raises
    `RuntimeError` until `reset` is called, as it does in `consensus_v0` (Gymnasium leaves
    stepping past the end undefined; an error keeps a loop that forgot to reset from running one
    long episode through `horizon`). Before the first successful `reset`, `step` raises
    Gymnasium's `ResetNeeded` (the unwrapped env too). `reset` checks `seed` (None or an integer
    >= 0) and `options` (None or a dict) before it changes anything, so a refused reset leaves the
    env as it was. `gym.make` registers the env without Gymnasium's `PassiveEnvChecker`, which
    counts a refused first reset as done and then fails every step.

    The AoI saturates at `max_age` (default: the largest tau <= 1000 with c(tau) <= 1e100 for every
    type; 790 for the paper preset), so a policy that never sends an agent meets a bounded, finite
    cost instead of an overflow; `info["saturated"]` counts the agents at the cap. No reasonable
    scheduler comes near it.

    ## Info

    `cost` (the slot's mean cost, minus the reward), `requests`, `attempts`, `deliveries`,
    `saturated`, `slot`: the same keys after `reset` (no slot played yet: `cost` 0.0, the counts
    and `slot` 0) as after a `step`. `consensus_v0` gives each agent the same keys (its own
    `cost`), with the agent's `sent` and `delivered` and the slot's `over_capacity`.

    ## Rendering

    `render_mode="rgb_array"`: `render()` returns the picture of the current slot, a `uint8`
    array of shape (256, W, 3) drawn with numpy (`matbp_envs.envs.rendering.SchedulingFrame`,
    next to the game's frame), W = 640 as long as every agent gets a column at least one pixel
    wide (N up to about 560), wider beyond. From the top:
    the slot counter and the last slot's attempts and deliveries; one bar per agent, agents
    grouped by type, a colour per type, of height log(1 + tau) / log(1 + max_age) of the panel
    (grid lines at 1, 10, 100, ... and max_age); a grey mark under every agent sent in the last
    slot and a green one under every agent delivered (a grey mark alone: erased); the capacity
    used, attempts / C in grey and deliveries / C in green. Right after `reset` there are no
    marks. `gymnasium.wrappers.RecordVideo` (which needs moviepy: `pip install
    'matbp-envs[video]'`) records it at `metadata["render_fps"]` = 4 frames per second, and
    `gym.make(..., render_mode="human")` shows it in a window through Gymnasium's
    `HumanRendering` (which needs pygame).

    `render_mode="ansi"`: a two-line text summary of the slot. With the default `None` nothing is
    drawn: `render()` warns and returns None (Gymnasium's convention), as `consensus_v0` does.
    Before the first `reset`, `render()` raises `ResetNeeded` in every mode.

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
    | `erasure_prob`   | 0.2        | p in [0, 1), or a sequence of one p per type            |
    | `agent_types`    | None       | sequence of `AgentType`                                 |
    | `preset`         | "paper"    | named type set, used when `agent_types` is None         |
    | `counts`         | None       | explicit agents per type                                |
    | `network`        | None       | a ready `Network`; `n_agents` to `counts` must then be  |
    |                  |            | left out (`ValueError` otherwise)                       |
    | `horizon`        | 500        | slots per episode (truncation)                          |
    | `max_age`        | None       | AoI cap (see Episode End)                               |
    | `render_mode`    | None       | "rgb_array", "ansi" or None (see Rendering)             |
    | `core`           | None       | "numba" (compiled) or "numpy" (reference):              |
    |                  |            | same bits; None: numba if installed                     |
    | `problem_spec`   | None       | a `SchedulingSpec` (`matbp_envs.envs.spec`) in place of |
    |                  |            | the arguments above but `render_mode`                   |

    The arguments after `n_agents` are keyword-only, in the order of `consensus_v0` (which adds
    its game's arguments); a call that gives more of them positionally is read in the old order
    (`SchedulingEnv.LEGACY_ORDER`) with a `DeprecationWarning`.

    ## Version History

    * v0, matbp-envs 0.3.0: `problem_spec=` takes the problem's settings as one frozen
      `SchedulingSpec` (`env.problem_spec` holds it either way); `backend=` is now `core=` (the
      old name still works, with a `DeprecationWarning`). Results are unchanged.
    * v0, matbp-envs 0.2.0: the default `horizon` is 500 (it was 1000), that of `consensus_v0`,
      the paper's game (T = 500) and the evaluation harness: `gym.make` with no `horizon`
      truncates at slot 500 (pass `horizon=1000` for the old episodes; with an explicit
      `horizon` nothing changed). `erasure_prob` one p per type; `backend=`;
      `render_mode="rgb_array"`; the arguments after `n_agents` are keyword-only, `network` next
      to the other network arguments (old positional calls still work, with a
      `DeprecationWarning`); `reset`'s info has the step's keys; `render()` without a render mode
      warns; `step` and `render()` raise `ResetNeeded` before the first `reset`, `step`
      `RuntimeError` after truncation; `reset` checks `seed` and `options` before it changes
      anything; actions that are not real numbers are a `TypeError`; registered without
      Gymnasium's passive env checker. The dynamics are v0's; costs may differ from 0.1.0 in
      their last bits (arithmetic that does not depend on the CPU).
    * v0, matbp-envs 0.1.0: initial version.
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}

    # the order of the arguments before they became keyword-only (still read, with a warning)
    LEGACY_ORDER = (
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
        "core",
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
        horizon: int = 500,
        max_age: int | None = None,
        render_mode: str | None = None,
        core: str | None = None,
        problem_spec: SchedulingSpec | None = None,
    ):
        spec = SchedulingSpec.of(problem_spec, **SchedulingSpec.keywords(locals()))
        check_choice("render_mode", render_mode, (None, *self.metadata["render_modes"]))
        self.problem_spec, self.network, self.horizon = spec, spec.network, spec.horizon
        self.model = spec.model()
        self.action_space, self.observation_space = spec.spaces()
        self._obs = spec.observation()
        self.render_mode = render_mode
        self.max_age = self.model.max_age
        self._age = self.model.initial_age()
        self._slot = 0
        self._last: dict[str, Any] = {}
        self._outcome = None
        self._stream = None
        self._frame = SchedulingFrame(self.network, self.max_age, self.horizon) if render_mode == "rgb_array" else None

    def _observation(self) -> np.ndarray:
        return self._obs(self._age[0])

    @property
    def age(self) -> np.ndarray:
        """Current AoI of every agent (a copy), shape (N,)."""
        return self._age[0].copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=check_reset_args(seed, options))
        self._stream = self.model.channel_stream([self.np_random])
        self._age = self.model.initial_age()
        self._slot = 0
        self._last = {}
        self._outcome = None
        return self._observation(), dict(RESET_INFO)

    def step(self, action):
        if self._stream is None:
            raise ResetNeeded("call reset() before step()")
        if self._slot >= self.horizon:
            raise RuntimeError(
                f"the episode ended: it was truncated at slot {self.horizon} (the "
                "horizon); call reset() to start a new one"
            )
        scores = check_scores(action, self.action_space.shape, "action")
        self._age, out = self.model.step(self._age, scores[None], self._stream)
        self._slot += 1
        self._outcome = out
        info = {
            "cost": float(out.cost[0]),
            "requests": int(out.requests[0]),
            "attempts": int(out.attempts[0]),
            "deliveries": int(out.deliveries[0]),
            "saturated": int(out.saturated[0]),
            "slot": self._slot,
        }
        self._last = info
        return self._observation(), -info["cost"], False, self._slot >= self.horizon, info

    def render(self):
        if self._stream is None:
            raise ResetNeeded("call reset() before render()")
        if self.render_mode is None:
            warn_no_render_mode('gym.make("matbp/Scheduling-v0", ...')
            return None
        if self.render_mode == "ansi":
            return render_text(self._slot, self.horizon, self.network, self._age[0], self._last)
        out = self._outcome  # rgb_array
        if out is None:
            return self._frame.draw(self._slot, self._age[0])
        return self._frame.draw(self._slot, self._age[0], out.sent[0], out.delivered[0], self._last["cost"])
