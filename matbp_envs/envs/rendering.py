"""Numpy drawing for the envs' ``rgb_array`` frames: a colour palette and a 3x5 pixel font.

Frames are ``uint8`` arrays of shape (H, W, 3), drawn in place; nothing here needs a plotting
library, so a frame costs a few array operations.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from matbp_envs.model import check_int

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
