"""A network as JSON: the one description that specs, model sidecars and results stores share.

:func:`network_to_dict` writes a network as plain lists and numbers and :func:`network_from_dict`
reads it back; :func:`network_key` is the same description in the layout that results stores key
their runs by (kept as it is, so that stores written by earlier versions keep their runs).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np

from matbp_envs.model.network import AgentType, Network
from matbp_envs.model.typefile import MATRIX_FIELDS, type_records

__all__ = [
    "network_to_dict",
    "network_from_dict",
    "network_key",
    "network_digest",
    "json_digest",
    "same_network",
    "TYPE_FIELDS",
    "NETWORK_KEYS",
]

TYPE_FIELDS = MATRIX_FIELDS  # the fields of a type besides its name and share
NETWORK_KEYS = ("types", "counts", "capacity", "erasure_prob")
_DYNAMICS = ("A", "B", "C_W", "Q", "R")


def network_to_dict(network: Network) -> dict[str, Any]:
    """A JSON-able description from which :func:`network_from_dict` rebuilds the network.

    Each type is a ``[[types]]`` table of a types file (:func:`~matbp_envs.model.typefile.type_records`:
    name, the matrices, erasure_prob) with its nominal ``share``; the agents per type are
    ``counts``, and ``erasure_prob`` is the network's own (one number, or a list of one per type)."""
    p = network.erasure_prob
    return {
        "types": [
            {**{k: v for k, v in r.items() if k != "count"}, "share": float(t.share)}
            for r, t in zip(type_records(network), network.types)
        ],
        "counts": [int(c) for c in network.counts],
        "capacity": int(network.capacity),
        "erasure_prob": list(p) if isinstance(p, tuple) else float(p),
        "describe": network.describe(),
    }


def network_from_dict(data: dict[str, Any]) -> Network:
    """The network of :func:`network_to_dict` (descriptions written before the per-type
    ``erasure_prob`` load as well); a per-type ``erasure_prob`` or ``count`` that disagrees with
    the network's is a ValueError."""
    types = tuple(
        AgentType(**{k: v for k, v in t.items() if k in TYPE_FIELDS + ("share", "name")}) for t in data["types"]
    )
    network = Network(
        types=types, counts=tuple(data["counts"]), capacity=data["capacity"], erasure_prob=data["erasure_prob"]
    )
    for i, (t, c, p) in enumerate(zip(data["types"], network.counts, network.erasure_probs)):
        for field, value in (("count", c), ("erasure_prob", p)):
            if field in t and t[field] != value:
                raise ValueError(
                    f"types[{i}] ({types[i].label}) has {field} {t[field]!r}, but the network's is {value!r}"
                )
    return network


def network_key(network: Network) -> dict[str, Any]:
    """What a run depends on of ``network`` (N, the types' dynamics and costs, C, p and x0), in
    the layout of a results store's keys: :func:`network_to_dict` rearranged."""
    data = network_to_dict(network)
    return {
        "n_agents": sum(data["counts"]),
        "counts": data["counts"],
        "types": [{"name": t["name"], "share": t["share"], **{f: t[f] for f in _DYNAMICS}} for t in data["types"]],
        "capacity": data["capacity"],
        # one number (every type); a list for per-type links
        "erasure": data["erasure_prob"],
        "x0": [{"mean": t["x0_mean"], "cov": t["x0_cov"]} for t in data["types"]],
    }


def json_digest(value) -> str:
    """SHA-256 (hex) of ``value``'s canonical JSON (sorted keys, no spaces): layout and key order
    do not count, any change of a value does."""
    return hashlib.sha256(json.dumps(value, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def network_digest(network: Network) -> str:
    """:func:`json_digest` of :func:`network_key`: a network's identity, as results stores key it."""
    return json_digest(network_key(network))


def same_network(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two :func:`network_to_dict` descriptions are the same network, up to rounding."""
    if (
        a["counts"] != b["counts"]
        or a["capacity"] != b["capacity"]
        or len(a["types"]) != len(b["types"])
        or not np.allclose(
            np.broadcast_to(a["erasure_prob"], len(a["types"])), np.broadcast_to(b["erasure_prob"], len(b["types"]))
        )
    ):
        return False
    for ta, tb in zip(a["types"], b["types"]):
        for f in TYPE_FIELDS:
            x, y = np.asarray(ta[f], dtype=float), np.asarray(tb[f], dtype=float)
            if x.shape != y.shape or not np.allclose(x, y):
                return False
    return True
