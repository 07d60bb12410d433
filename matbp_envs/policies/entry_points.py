"""Policies named by a string that load from a layer above: ``sb3:PATH`` and entry points.

A trained model is loaded by code that needs stable-baselines3 (``matbp_envs.integrations``), which
the policies never import. The registries name that loader by an entry-point string
``"module:attribute"`` and import it when a ``sb3:PATH`` name is resolved, as Gymnasium's registry
does for envs.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

__all__ = ["SB3_PREFIX", "load_entry_point", "sb3_path"]

SB3_PREFIX = "sb3:"


def load_entry_point(entry_point: str) -> Callable[..., Any]:
    """The object named by ``"package.module:attribute"``, imported now."""
    module, sep, attr = entry_point.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"entry_point must be 'module:attribute', got {entry_point!r}")
    return getattr(importlib.import_module(module), attr)


def sb3_path(name: str) -> str | None:
    """``PATH`` of a ``"sb3:PATH"`` name, None for any other name."""
    if not name.startswith(SB3_PREFIX):
        return None
    path = name[len(SB3_PREFIX) :]
    if not path:
        raise ValueError(f"{name!r} names no model: write sb3:PATH (PATH.zip with its PATH.json)")
    return path
