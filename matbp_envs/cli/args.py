"""Argument parsing shared by the ``matbp`` command and the scripts in ``train/`` and ``baselines/``.

Bad values end in one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib.util

import numpy as np

from matbp_envs.model import PRESETS, Network, make_network

__all__ = ["Parser", "int_arg", "float_arg", "int_list_arg", "float_list_arg", "optional_arg",
           "add_network_flags", "check_network_flags", "network_from_args", "require_modules", "TRAIN_INSTALL"]

TRAIN_INSTALL = "pip install torch==2.13.0 && pip install 'matbp-envs[train]'"


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line and exit status 2 (no usage dump)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)  # --capacity must not silently mean --capacity-ratio
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def int_arg(lo: int | None = None):
    """argparse type: an integer >= lo."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if lo is not None and value < lo:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {value}")
        return value
    return parse


def float_arg(lo: float | None = None, hi: float | None = None, open_lo: bool = False):
    """argparse type: a finite number in [lo, hi] (or (lo, hi] with ``open_lo``)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not np.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if lo is not None and (value < lo or (open_lo and value == lo)):
            wanted = "a positive number" if (open_lo and lo == 0) else f"a number {'>' if open_lo else '>='} {lo}"
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {value}")
        if hi is not None and value > hi:
            raise argparse.ArgumentTypeError(f"expected a number <= {hi}, got {value}")
        return value
    return parse


def int_list_arg(lo: int | None = None):
    """argparse type: comma-separated integers, each >= lo."""
    def parse(text: str) -> list[int]:
        try:
            values = [int(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
        if not values or (lo is not None and min(values) < lo):
            raise argparse.ArgumentTypeError(f"expected integers >= {lo}, got {text!r}")
        return values
    return parse


def float_list_arg(lo: float | None = None, open_lo: bool = False):
    """argparse type: comma-separated finite numbers, each as :func:`float_arg` checks them."""
    one = float_arg(lo, open_lo=open_lo)

    def parse(text: str) -> list[float]:
        values = [one(v) for v in text.split(",") if v.strip()]
        if not values:
            raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}")
        return values
    return parse


def optional_arg(parse_value):
    """argparse type: ``none``/``off`` for None, else ``parse_value``."""
    def parse(text: str):
        return None if text.lower() in ("none", "off") else parse_value(text)
    return parse


def add_network_flags(p: argparse.ArgumentParser, n_agents: int = 100) -> None:
    """--preset --n-agents --capacity --capacity-ratio --erasure (checked again by make_network)."""
    g = p.add_argument_group("network")
    g.add_argument("--preset", default="paper", choices=sorted(PRESETS), help="agent types")
    g.add_argument("--n-agents", type=int_arg(1), default=n_agents, help="N")
    g.add_argument("--capacity", type=int_arg(1), help="C (default: round(0.25 N))")
    g.add_argument("--capacity-ratio", type=float_arg(), help="alpha with C = round(alpha N)")
    g.add_argument("--erasure", type=float_arg(), default=0.2, help="erasure probability p")


def check_network_flags(p: argparse.ArgumentParser, args, default_ratio: float | None = None) -> None:
    """Cross-flag checks of the network flags (one-line errors); ``default_ratio`` sets alpha when
    neither --capacity nor --capacity-ratio is given."""
    if args.capacity is not None and args.capacity_ratio is not None:
        p.error("give --capacity or --capacity-ratio, not both")
    if default_ratio is not None and args.capacity is None and args.capacity_ratio is None:
        args.capacity_ratio = default_ratio
    if args.erasure >= 1.0:
        p.error(f"--erasure must be in [0, 1), got {args.erasure}")


def network_from_args(args, n_agents: int | None = None) -> Network:
    return make_network(n_agents=args.n_agents if n_agents is None else n_agents,
                        capacity=args.capacity, capacity_ratio=args.capacity_ratio,
                        erasure_prob=args.erasure, preset=args.preset)


def require_modules(p: argparse.ArgumentParser, modules, install: str = TRAIN_INSTALL) -> None:
    """A one-line parser error naming the first of ``modules`` that is not installed."""
    for mod in modules:
        if importlib.util.find_spec(mod) is None:
            p.error(f"{mod} is not installed: {install}")
