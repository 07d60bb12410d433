"""The JSON sidecar beside a saved SB3 model: the network it was trained on, versions, I/O."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from matbp_envs.model import AgentType, Network

__all__ = ["network_to_dict", "network_from_dict", "same_network", "model_path", "sidecar_path",
           "package_versions", "write_json", "read_sidecar_json", "sb3_algorithm",
           "trained_network"]

_TYPE_FIELDS = ("A", "B", "C_W", "Q", "R", "x0_mean", "x0_cov")


def network_to_dict(network: Network) -> dict[str, Any]:
    """A JSON-able description from which :func:`network_from_dict` rebuilds the network."""
    types = []
    for t in network.types:
        d = {f: np.asarray(getattr(t, f)).tolist() for f in _TYPE_FIELDS}
        d.update(share=float(t.share), name=t.name)
        types.append(d)
    return {"types": types, "counts": [int(c) for c in network.counts],
            "capacity": int(network.capacity), "erasure_prob": float(network.erasure_prob),
            "describe": network.describe()}


def network_from_dict(data: dict[str, Any]) -> Network:
    types = tuple(AgentType(**{k: v for k, v in t.items() if k in _TYPE_FIELDS + ("share", "name")})
                  for t in data["types"])
    return Network(types=types, counts=tuple(data["counts"]), capacity=data["capacity"],
                   erasure_prob=data["erasure_prob"])


def same_network(a: dict[str, Any], b: dict[str, Any]) -> bool:
    if a["counts"] != b["counts"] or a["capacity"] != b["capacity"] \
            or not np.isclose(a["erasure_prob"], b["erasure_prob"]) or len(a["types"]) != len(b["types"]):
        return False
    for ta, tb in zip(a["types"], b["types"]):
        for f in _TYPE_FIELDS:
            x, y = np.asarray(ta[f], dtype=float), np.asarray(tb[f], dtype=float)
            if x.shape != y.shape or not np.allclose(x, y):
                return False
    return True


def model_path(path) -> Path:
    p = Path(path)
    return p if p.suffix == ".zip" else p.with_name(p.name + ".zip")


def sidecar_path(path) -> Path:
    """``NAME.json`` beside ``NAME.zip`` (``path`` with or without the ``.zip``)."""
    return model_path(path).with_suffix(".json")


def package_versions(modules=("stable_baselines3", "torch")) -> dict[str, str]:
    """Versions of numpy, gymnasium, matbp_envs and whichever of ``modules`` are importable."""
    import gymnasium

    from matbp_envs import __version__

    versions = {"numpy": np.__version__, "gymnasium": gymnasium.__version__, "matbp_envs": __version__}
    for mod in modules:
        try:
            versions[mod] = __import__(mod).__version__
        except (ImportError, AttributeError):
            pass
    return versions


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Write ``data`` to ``path`` atomically (a temporary file, then a rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    tmp.replace(path)
    return path


def read_sidecar_json(path, fmt: str, writer: str, hint: str = "") -> dict[str, Any]:
    """The sidecar of the model at ``path``, checked to be of format ``fmt``; ValueError if not."""
    side = sidecar_path(path)
    if not side.is_file():
        raise ValueError(f"no sidecar {side} beside the model {model_path(path)} ({writer} writes one; "
                         "it describes the network, the env and the normalisation)")
    try:
        data = json.loads(side.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"sidecar {side} is not valid JSON: {exc}") from None
    if data.get("format") != fmt:
        raise ValueError(f"sidecar {side} has format {data.get('format')!r}, expected {fmt!r}{hint}")
    return data


def trained_network(meta: dict[str, Any], network: Network | None, what: str) -> Network:
    """The network to evaluate a loaded model on: the training one by default; another one must
    have the same N and number of types (ValueError), and differs with a warning."""
    import warnings

    trained = meta["network"]
    if network is None:
        return network_from_dict(trained)
    described = trained.get("describe", "another network")
    n_trained, k_trained = sum(trained["counts"]), len(trained["types"])
    if (network.n_agents, network.n_types) != (n_trained, k_trained):
        raise ValueError(f"the {what} was trained on {described}: it needs N = {n_trained} agents of "
                         f"{k_trained} types, got {network.describe()} (observation shape mismatch)")
    if not same_network(network_to_dict(network), trained):
        warnings.warn(f"evaluating a {what} trained on {described} on {network.describe()}", stacklevel=3)
    return network


def sb3_algorithm(name: str):
    """The stable-baselines3 algorithm class named in a sidecar; ValueError if unavailable."""
    try:
        import stable_baselines3
    except ImportError:
        raise ValueError("loading an sb3: model needs stable-baselines3: pip install torch==2.13.0 "
                         "&& pip install 'matbp-envs[train]' (torch first: see the README)") from None
    cls = getattr(stable_baselines3, name, None)
    if cls is None:
        raise ValueError(f"unknown SB3 algorithm {name!r} in the sidecar")
    return cls
