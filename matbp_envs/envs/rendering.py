"""Numpy drawing for the envs' ``rgb_array`` frames: a colour palette, a 3x5 pixel font and the
frames of both envs (:class:`SchedulingFrame`, :class:`ConsensusFrame`).

Frames are ``uint8`` arrays of shape (H, W, 3), drawn in place; nothing here needs a plotting
library, so a frame costs a few array operations.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from gymnasium import logger

from matbp_envs.model import check_int
from matbp_envs.model.numerics import exp, log, log1p

__all__ = [
    "BACKGROUND",
    "INK",
    "GRID",
    "PANEL",
    "TYPE_COLOURS",
    "type_colours",
    "GLYPH_HEIGHT",
    "GLYPH_WIDTH",
    "text_width",
    "draw_text",
    "font_text",
    "ConsensusFrame",
    "SchedulingFrame",
    "render_text",
    "show_frame",
    "warn_no_render_mode",
]

BACKGROUND = (255, 255, 255)
PANEL = (246, 246, 246)
GRID = (214, 214, 214)
INK = (40, 40, 40)
# Okabe-Ito colours (distinguishable with the common colour-vision deficiencies)
TYPE_COLOURS = ((0, 114, 178), (230, 159, 0), (204, 121, 167), (86, 180, 233), (213, 94, 0), (240, 228, 66), (0, 0, 0))


def type_colours(n_types: int) -> np.ndarray:
    """One RGB colour per type, shape (n_types, 3) uint8 (the palette repeats past 7 types)."""
    return np.array([TYPE_COLOURS[k % len(TYPE_COLOURS)] for k in range(n_types)], dtype=np.uint8)


GLYPH_WIDTH, GLYPH_HEIGHT = 3, 5
_GLYPHS = {
    "0": "111101101101111",
    "1": "010110010010111",
    "2": "111001111100111",
    "3": "111001111001111",
    "4": "101101111001001",
    "5": "111100111001111",
    "6": "111100111101111",
    "7": "111001001001001",
    "8": "111101111101111",
    "9": "111101111001111",
    "A": "010101111101101",
    "B": "110101110101110",
    "C": "011100100100011",
    "D": "110101101101110",
    "E": "111100110100111",
    "F": "111100110100100",
    "G": "011100101101011",
    "H": "101101111101101",
    "I": "111010010010111",
    "J": "001001001101010",
    "K": "101101110101101",
    "L": "100100100100111",
    "M": "101111111101101",
    "N": "110101101101101",
    "O": "010101101101010",
    "P": "110101110100100",
    "Q": "010101101110011",
    "R": "110101110101101",
    "S": "011100010001110",
    "T": "111010010010010",
    "U": "101101101101111",
    "V": "101101101101010",
    "W": "101101111111101",
    "X": "101101010101101",
    "Y": "101101010010010",
    "Z": "111001010100111",
    " ": "000000000000000",
    ".": "000000000000010",
    "/": "001001010100100",
    ":": "000010000010000",
    "=": "000111000111000",
    "-": "000000111000000",
    "%": "101001010100101",
    "(": "010100100100010",
    ")": "010001001001010",
}
_BITMAPS = {c: np.array([b == "1" for b in bits]).reshape(GLYPH_HEIGHT, GLYPH_WIDTH) for c, bits in _GLYPHS.items()}


@lru_cache(maxsize=8)
def _scaled_glyphs(scale: int) -> dict[str, np.ndarray]:
    """Each glyph blown up ``scale`` times, followed by its blank column."""
    block = np.ones((scale, scale), dtype=bool)
    return {c: np.pad(np.kron(b, block), ((0, 0), (0, scale))) for c, b in _BITMAPS.items()}


def text_width(text: str, scale: int = 1) -> int:
    """Width in pixels of ``text`` drawn at ``scale`` (one blank column between characters)."""
    return max(0, len(text) * (GLYPH_WIDTH + 1) - 1) * scale


def draw_text(img: np.ndarray, x: int, y: int, text: str, colour, scale: int = 1) -> None:
    """Draw ``text`` (digits, upper-case letters, space and ``./:=-%()``) with its top-left at (x, y).

    Lower-case letters are drawn as upper case; pixels outside ``img`` are dropped.
    """
    text = str(text).upper()
    unknown = sorted(set(text) - _BITMAPS.keys())
    if unknown:
        raise ValueError(
            f"text has characters the font lacks: {unknown}; allowed are digits, "
            f"A-Z and {''.join(c for c in _GLYPHS if not c.isalnum())!r}"
        )
    if not text:
        return
    scale = check_int("scale", scale, 1)
    glyphs = _scaled_glyphs(scale)
    mask = np.concatenate([glyphs[c] for c in text], axis=1)[:, :-scale]
    h, w = mask.shape
    x0, y0 = max(x, 0), max(y, 0)
    x1, y1 = min(x + w, img.shape[1]), min(y + h, img.shape[0])
    if x1 <= x0 or y1 <= y0:
        return
    img[y0:y1, x0:x1][mask[y0 - y : y1 - y, x0 - x : x1 - x]] = colour


def font_text(text: str) -> str:
    """``text`` in upper case with the characters the font lacks replaced by spaces."""
    return "".join(c if c in _BITMAPS else " " for c in str(text).upper())


_LN10 = log(10.0)


class ConsensusFrame:
    """The ``rgb_array`` frame of ``consensus_v0``, drawn with numpy (a few ms at N = 1000).

    Left: the histogram of every agent's X (coordinate 0), one colour per type, stacked, with the
    population mean mu^N as a vertical line. Right: each agent's AoI against its decoder error
    |X - Z| (coordinate 0, log scale), one dot per agent in its type's colour. Bottom: the type
    legend, the slot, the deliveries against C and the last slot's mean cost.
    """

    HEIGHT, WIDTH = 300, 640
    _SCALE = 2
    _BINS = 40
    _PANELS = ((40, 300), (360, 620))  # pixel columns of the two plots
    _ROWS = (30, 236)  # pixel rows of the plots

    def __init__(self, network, max_age: int, horizon: int):
        self.n_types = network.n_types
        self.type_index = np.asarray(network.type_index)
        self.colours = type_colours(network.n_types)
        self.labels = [font_text(t.label) for t in network.types]
        self.capacity = network.capacity
        self.max_age = max_age
        self.horizon = horizon
        self._background = self._draw_background()

    def _draw_background(self) -> np.ndarray:
        img = np.empty((self.HEIGHT, self.WIDTH, 3), dtype=np.uint8)
        img[:] = BACKGROUND
        top, bottom = self._ROWS
        s = self._SCALE
        for (x0, x1), title in zip(self._PANELS, ("X PER AGENT", "AOI AGAINST ERROR X - Z")):
            img[top:bottom, x0:x1] = PANEL
            img[top : bottom + 1, x0 - 1] = INK
            img[bottom, x0 - 1 : x1] = INK
            draw_text(img, x0, top - 8 * s, title, INK, s)
        draw_text(img, self._PANELS[1][0], bottom + 4, "0", INK, 1)
        x, y = self._PANELS[0][0], self.HEIGHT - 16
        for colour, label in zip(self.colours, self.labels):
            img[y : y + 10, x : x + 10] = colour
            draw_text(img, x + 14, y, label, INK, s)
            x += 24 + text_width(label, s)
        return img

    def draw(self, X: np.ndarray, Z: np.ndarray, age: np.ndarray, k: int, deliveries: int, cost) -> np.ndarray:
        """The frame of one state: X, Z (N, n), ages (N,), slot k, the slot's deliveries and the
        last slot's mean cost (None before the first step)."""
        img = self._background.copy()
        top, bottom = self._ROWS
        height = bottom - top
        x = X[:, 0]
        lo, hi = (float(x.min()), float(x.max())) if x.size else (0.0, 1.0)
        if not hi > lo:
            lo, hi = lo - 1.0, hi + 1.0
        (p0, p1), (q0, q1) = self._PANELS
        # stacked histogram: counts per (bin, type)
        bins = np.clip(((x - lo) / (hi - lo) * self._BINS).astype(np.int64), 0, self._BINS - 1)
        counts = np.zeros((self._BINS, self.n_types), dtype=np.int64)
        np.add.at(counts, (bins, self.type_index), 1)
        stacked = np.cumsum(counts, axis=1)
        scale = (height - 4) / max(int(stacked[:, -1].max()), 1)
        edges = p0 + np.rint(np.arange(self._BINS + 1) * (p1 - p0) / self._BINS).astype(np.int64)
        for b in range(self._BINS):
            base = bottom
            for t in range(self.n_types):
                h = int(round(stacked[b, t] * scale))
                if h > bottom - base:
                    img[bottom - h : base, edges[b] : edges[b + 1] - 1] = self.colours[t]
                    base = bottom - h
        mean = float(x.mean()) if x.size else 0.0
        mx = int(np.clip(round(p0 + (mean - lo) / (hi - lo) * (p1 - p0)), p0, p1 - 1))
        img[top:bottom, mx] = INK
        draw_text(img, p0, bottom + 4, font_text(f"{lo:.3g}"), INK, 1)
        draw_text(img, p1 - text_width(font_text(f"{hi:.3g}")), bottom + 4, font_text(f"{hi:.3g}"), INK, 1)
        draw_text(img, mx + 3, top + 3, "MU", INK, 1)
        # scatter: AoI on x (up to the oldest agent), log10 |X - Z| on y over the positive errors'
        # range; the agents delivered this slot (error 0) sit on the floor
        err = np.abs(X[:, 0] - Z[:, 0])
        positive = err[err > 0]
        le_pos = log(positive) / _LN10
        e0, e1 = (float(le_pos.min()), float(le_pos.max())) if positive.size else (0.0, 1.0)
        if not e1 > e0:
            e0, e1 = e0 - 1.0, e1 + 1.0
        le = np.where(err > 0, log(np.maximum(err, 1e-300)) / _LN10, e0)
        oldest = max(int(age.max()) if age.size else 0, 10)
        draw_text(img, q1 - text_width(str(oldest)), bottom + 4, str(oldest), INK, 1)
        px = q0 + np.rint(np.clip(age / oldest, 0, 1) * (q1 - q0 - 3)).astype(np.int64)
        py = bottom - 3 - np.rint((le - e0) / (e1 - e0) * (height - 4)).astype(np.int64)
        for dy in range(2):
            for dx in range(2):
                img[py + dy, px + dx] = self.colours[self.type_index]
        for e, y in ((e1, top), (e0, bottom - 5)):
            label = font_text(f"{exp(e * _LN10):.2g}")
            draw_text(img, q0 - 4 - text_width(label), y, label, INK, 1)
        status = f"SLOT {k}/{self.horizon}  DELIV {deliveries}/{self.capacity}"
        if cost is not None:
            status += f"  COST {cost:.4g}"
        draw_text(img, q0, self.HEIGHT - 14, font_text(status), INK, 1)
        return img


def render_text(slot: int, horizon: int, network, age: np.ndarray, last: dict) -> str:
    """The scheduling env's ``ansi`` summary of a slot (``last``: that slot's info, {} after a reset)."""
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


def warn_no_render_mode(make: str) -> None:
    """What ``render()`` does in every env of the package when it was made without a render mode:
    Gymnasium's warning (and the env returns None). ``make``: the call that makes the env, up to
    its arguments."""
    logger.warn(
        "You are calling render method without specifying any render mode. You can specify the render_mode at "
        f'initialization, e.g. {make}, render_mode="rgb_array")'
    )


def show_frame(frame: np.ndarray, title: str, state: dict) -> None:
    """Show ``frame`` in a matplotlib window (``render_mode="human"``), reusing the window that
    ``state`` holds; nothing without a display (no window can open, and PettingZoo's render test
    runs headless)."""
    import os
    import sys

    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or sys.platform in ("darwin", "win32")):
        return
    try:
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("render_mode='human' needs matplotlib: pip install 'matbp-envs[plot]'") from exc
    if state.get("image") is None or not plt.fignum_exists(state["figure"].number):
        state["figure"], ax = plt.subplots(num=title)
        ax.set_axis_off()
        state["image"] = ax.imshow(frame)
        plt.show(block=False)
    else:
        state["image"].set_data(frame)
    state["figure"].canvas.draw_idle()
    plt.pause(0.001)
