"""Numbers as text, for the tables and lines the CLI, the scripts and the leaderboard print."""

from __future__ import annotations

__all__ = ["fixed"]


def fixed(x: float | None, decimals: int = 2, signed: bool = False) -> str:
    """``x`` with ``decimals`` decimals, or three significant digits once it reaches 10^4 (the
    percentages of a diverging policy: further digits say nothing); "n/a" for None; a zero never
    signed negative."""
    if x is None:
        return "n/a"
    sign = "+" if signed else ""
    text = format(x, f"{sign}.{decimals}f" if abs(x) < 1e4 else f"{sign}.3g")
    return sign + text[1:] if text[0] == "-" and float(text) == 0 else text
