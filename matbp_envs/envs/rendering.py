"""Numpy drawing for the envs' ``rgb_array`` frames: a colour palette and a 3x5 pixel font.

Frames are ``uint8`` arrays of shape (H, W, 3), drawn in place; nothing here needs a plotting
library, so a frame costs a few array operations.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from matbp_envs.model import check_int
from matbp_envs.model.numerics import exp, log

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
    "show_frame",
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
