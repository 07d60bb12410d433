"""``matbp/Scheduling-v0``: the base station's scheduling problem under the hard capacity C."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from matbp_envs.core.observations import SchedulingObservation
from matbp_envs.core.scheduling import SchedulingModel, check_scores
from matbp_envs.envs.rendering import (
    BACKGROUND,
    GLYPH_HEIGHT,
    GRID,
    INK,
    PANEL,
    draw_text,
    font_text,
    text_width,
    type_colours,
)
from matbp_envs.envs.reset import ResetNeeded, check_reset_args
from matbp_envs.model import check_choice, check_int, resolve_network
from matbp_envs.model.numerics import log1p

__all__ = ["SchedulingEnv", "SchedulingFrame", "build_scheduling", "render_text"]


def build_scheduling(network, network_kwargs: dict, max_age, horizon, render_mode, render_modes, backend=None):
    """What the single and the vector env share: network, core model, horizon, spaces, observation."""
    network = resolve_network(network, **network_kwargs)
    check_choice("render_mode", render_mode, (None, *render_modes))
    model = SchedulingModel(network, max_age=max_age, backend=backend)
    n, k = network.n_agents, network.n_types
    action_space = spaces.Box(-1.0, 1.0, (n,), np.float32)
    high = np.ones((n, 1 + k), dtype=np.float32)
    high[:, 0] = model.max_age
    observation_space = spaces.Box(np.zeros_like(high), high, dtype=np.float32)
    return (
        network,
        model,
        check_int("horizon", horizon, 1),
        action_space,
        observation_space,
        SchedulingObservation(network),
    )


def render_text(slot: int, horizon: int, network, age: np.ndarray, last: dict) -> str:
    return (
        f"slot {slot}/{horizon}  {network.describe()}\n"
        f"AoI mean {age.mean():.2f} max {age.max()}  last slot: cost {last.get('cost', 0):.3f}, "
        f"attempts {last.get('attempts', 0)}, deliveries {last.get('deliveries', 0)}\n"
    )


class SchedulingFrame:
    """The ``rgb_array`` picture of a slot of ``network``: a uint8 array of shape ``shape``.

    Top to bottom: the slot counter and the slot's attempts and deliveries; the AoI panel, one
    bar per agent (agents in type order, a gap between types, the type's colour), of height
    log(1 + tau) / log(1 + max_age) of the panel, with grid lines at 1, 10, 100, ... and max_age;
    a strip in the type colours; a mark under every agent sent this slot (grey) and under every
    agent delivered (green); the capacity bar, C segments filled for the attempts (grey) and the
    deliveries (green); the legend of the type colours and the slot's mean cost. The layout
    depends only on the network: agent i's bar covers the columns ``agent_x[i] : agent_x[i] +
    bar_width``.
    """

    HEIGHT = 256
    MIN_WIDTH = 640
    SENT_COLOUR = (90, 90, 90)
    DELIVERED_COLOUR = (0, 158, 115)
    _SCALE = 2  # text scale: 6 x 10 pixel characters
    _MARGIN = 8
    _LEFT = 56  # the label column
    _GAP = 6  # between types
    _MAX_BAR = 24  # pixels per agent at most
    panel_rows = (28, 178)
    strip_rows = (179, 182)
    sent_rows = (186, 196)
    delivered_rows = (200, 210)
    capacity_rows = (216, 228)
    legend_rows = (236, 246)

    def __init__(self, network, max_age: int, horizon: int):
        n, c = network.n_agents, network.capacity
        self.n_agents, self.capacity, self.max_age, self.horizon = n, c, int(max_age), int(horizon)
        group = np.concatenate([[0], np.cumsum(np.diff(network.type_index) != 0)])
        gaps = int(group[-1]) * self._GAP
        room = self.MIN_WIDTH - self._LEFT - self._MARGIN - gaps
        step = int(np.clip(room // n, 1, self._MAX_BAR))
        width = max(self.MIN_WIDTH, -(-(self._LEFT + n * step + gaps + self._MARGIN) // 16) * 16)
        self.shape = (self.HEIGHT, width, 3)
        self.agent_x = self._LEFT + np.arange(n) * step + group * self._GAP
        self.bar_width = step - 1 if step >= 3 else step  # a blank column between wide bars
        # the bars' span of columns; owner n (an empty bar) for the blank columns between bars
        self._span = (int(self.agent_x[0]), int(self.agent_x[-1]) + self.bar_width)
        owner = np.full(self._span[1] - self._span[0], n)
        for j in range(self.bar_width):
            owner[self.agent_x - self._span[0] + j] = np.arange(n)
        self._owner = owner
        self._colour = np.vstack([type_colours(network.n_types)[network.type_index], np.array([PANEL], np.uint8)])[
            owner
        ]
        self._owner3, self._colour3 = np.repeat(owner, 3), self._colour.reshape(-1)
        top, bottom = self.panel_rows
        self._height = np.rint((bottom - top) * log1p(np.arange(self.max_age + 1)) / log1p(self.max_age)).astype(
            np.int64
        )
        self._depth = (bottom - 1 - np.arange(top, bottom))[:, None]  # pixel rows above the floor
        self._plot = (self._LEFT, width - self._MARGIN)
        x0, x1 = self._plot
        # white columns cut the capacity bar into C segments, where each gets 6 pixels or more
        self._segments = (
            x0 + np.rint(np.arange(1, c) * (x1 - x0) / c).astype(np.int64)
            if x1 - x0 >= 6 * c
            else np.zeros(0, dtype=np.int64)
        )
        self._labels = [font_text(t.label) for t in network.types]
        self._background = self._draw_background()

    def _draw_background(self) -> np.ndarray:
        n = self.n_agents
        img = np.empty(self.shape, dtype=np.uint8)
        img[:] = BACKGROUND
        s, (top, bottom), (x0, x1) = self._SCALE, self.panel_rows, self._plot
        img[top:bottom, x0:x1] = PANEL
        labelled: list[int] = []
        # max_age first, so that a power of ten just below it is the one left unlabelled
        for tau in [self.max_age] + [10**e for e in range(len(str(self.max_age))) if 10**e < self.max_age]:
            y = bottom - int(self._height[tau])
            img[y, x0:x1] = GRID
            label_y = int(np.clip(y - GLYPH_HEIGHT * s // 2, top, bottom - GLYPH_HEIGHT * s))
            if all(abs(label_y - other) > GLYPH_HEIGHT * s for other in labelled):
                draw_text(img, x0 - 4 - text_width(str(tau), s), label_y, str(tau), INK, s)
                labelled.append(label_y)
        draw_text(img, x0 + 6, top + 4, "AOI PER AGENT (LOG SCALE)", INK, s)
        img[top : bottom + 1, x0 - 1] = INK
        img[bottom, x0 - 1 : x1] = INK
        bars = self._owner < n
        img[self.strip_rows[0] : self.strip_rows[1], self._span[0] : self._span[1]][:, bars] = self._colour[bars]
        for label, (r0, _) in (("SENT", self.sent_rows), ("DELIV", self.delivered_rows), ("CAP", self.capacity_rows)):
            draw_text(img, self._MARGIN, r0, label, INK, s)
        r0, r1 = self.capacity_rows
        img[r0:r1, x0:x1] = PANEL
        img[[r0 - 1, r1], x0 - 1 : x1 + 1] = INK
        img[r0 - 1 : r1 + 1, [x0 - 1, x1]] = INK
        img[r0:r1, self._segments] = BACKGROUND
        x = self._LEFT
        r0, r1 = self.legend_rows
        for colour, label in zip(type_colours(len(self._labels)), self._labels):
            img[r0:r1, x : x + r1 - r0] = colour
            draw_text(img, x + r1 - r0 + 4, r0, label, INK, self._SCALE)
            x += r1 - r0 + 16 + text_width(label, self._SCALE)
        return img

    def _mask(self, name: str, value) -> np.ndarray:
        if value is None:
            return np.zeros(self.n_agents, dtype=bool)
        mask = np.asarray(value)
        if mask.shape != (self.n_agents,) or mask.dtype != np.bool_:
            raise ValueError(
                f"{name} must be a boolean array of shape ({self.n_agents},), got {mask.dtype} {mask.shape}"
            )
        return mask

    def draw(
        self,
        slot: int,
        age: np.ndarray,
        sent: np.ndarray | None = None,
        delivered: np.ndarray | None = None,
        cost: float | None = None,
    ) -> np.ndarray:
        """The frame for the ages ``age`` (N,) after ``slot`` slots.

        ``sent`` / ``delivered``: boolean (N,) masks of the agents sent and delivered in the slot
        (None: no marks, as right after a reset); ``cost``: the slot's mean cost (None: not shown).
        """
        age = np.asarray(age)
        if age.shape != (self.n_agents,):
            raise ValueError(f"age must have shape ({self.n_agents},), got {age.shape}")
        img = self._background.copy()
        s, (top, bottom), (x0, x1), (c0, c1) = self._SCALE, self.panel_rows, self._plot, self._span
        height = np.zeros(self.n_agents + 1, dtype=np.int64)
        height[:-1] = self._height[np.minimum(age, self.max_age)]
        # on the (H, 3W) byte view the mask needs no broadcasting over RGB: several times faster
        filled = self._depth < height[self._owner3]
        np.copyto(img.reshape(self.HEIGHT, -1)[top:bottom, 3 * c0 : 3 * c1], self._colour3, where=filled)
        sent, delivered = self._mask("sent", sent), self._mask("delivered", delivered)
        for mask, (r0, r1), colour in (
            (sent, self.sent_rows, self.SENT_COLOUR),
            (delivered, self.delivered_rows, self.DELIVERED_COLOUR),
        ):
            img[r0:r1, c0:c1][:, np.append(mask, False)[self._owner]] = colour
        attempts, deliveries = int(np.count_nonzero(sent)), int(np.count_nonzero(delivered))
        r0, r1 = self.capacity_rows
        for count, colour in ((attempts, self.SENT_COLOUR), (deliveries, self.DELIVERED_COLOUR)):
            img[r0:r1, x0 : x0 + round((x1 - x0) * min(count, self.capacity) / self.capacity)] = colour
        img[r0:r1, self._segments] = BACKGROUND
        draw_text(img, self._MARGIN, 6, f"SLOT {int(slot)}/{self.horizon}", INK, s)
        right = f"SENT {attempts}/{self.capacity}  DELIVERED {deliveries}"
        draw_text(img, x1 - text_width(right, s), 6, right, INK, s)
        if cost is not None:
            text = font_text(f"COST {cost:.4g}")
            draw_text(img, x1 - text_width(text, s), self.legend_rows[0], text, INK, s)
        return img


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

    `cost` (the slot's mean cost), `requests`, `attempts`, `deliveries`, `saturated`, `slot`.

    ## Rendering

    `render_mode="rgb_array"`: `render()` returns the picture of the current slot, a `uint8`
    array of shape (240, W, 3) drawn with numpy (see `SchedulingFrame`), W = 640 as long as every
    agent gets a column at least one pixel wide (N up to about 560), wider beyond. From the top:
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
    drawn and `render()` returns None.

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
    | `horizon`        | 1000       | slots per episode (truncation)                          |
    | `max_age`        | None       | AoI cap (see Episode End)                               |
    | `network`        | None       | a ready `Network`; `n_agents` to `counts` must then be  |
    |                  |            | left out (`ValueError` otherwise)                       |
    | `render_mode`    | None       | "rgb_array", "ansi" or None (see Rendering)             |
    | `backend`        | None       | "numba" (compiled) or "numpy" (reference):              |
    |                  |            | same bits; None: numba if installed                     |

    ## Version History

    * v0: initial version.
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}

    def __init__(
        self,
        n_agents: int | None = None,
        capacity: int | None = None,
        capacity_ratio: float | None = None,
        erasure_prob: float | Sequence[float] | None = None,
        agent_types=None,
        preset: str | None = None,
        counts=None,
        horizon: int = 1000,
        max_age: int | None = None,
        network=None,
        render_mode: str | None = None,
        backend: str | None = None,
    ):
        (self.network, self.model, self.horizon, self.action_space, self.observation_space, self._obs) = (
            build_scheduling(
                network,
                dict(
                    n_agents=n_agents,
                    capacity=capacity,
                    capacity_ratio=capacity_ratio,
                    erasure_prob=erasure_prob,
                    agent_types=agent_types,
                    preset=preset,
                    counts=counts,
                ),
                max_age,
                horizon,
                render_mode,
                self.metadata["render_modes"],
                backend,
            )
        )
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
        return self._observation(), {"slot": 0}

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
        if self.render_mode == "ansi":
            return render_text(self._slot, self.horizon, self.network, self._age[0], self._last)
        if self.render_mode == "rgb_array":
            out = self._outcome
            if out is None:
                return self._frame.draw(self._slot, self._age[0])
            return self._frame.draw(self._slot, self._age[0], out.sent[0], out.delivered[0], self._last["cost"])
        return None
