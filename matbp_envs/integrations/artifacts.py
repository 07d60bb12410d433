"""Saved-model artifacts of both envs: ``NAME.zip`` (SB3's format) and the sidecar ``NAME.json``.

One format for trained scheduling policies (``train/scheduling_ppo.py``) and consensus
controllers (``train/consensus_ppo.py``); ``problem`` says which, so a loader given the other one
says so. The sidecar describes everything needed to rebuild the policy's inputs without the
training script: the network, the env and the normalisation it was trained behind.

```json
{"format": "matbp-sb3/1", "problem": "scheduling", "algorithm": "PPO",
 "env_id": "matbp/Scheduling-v0",
 "network": {"types": [{"A": [[0.5]], "B": ..., "share": 0.333, "name": "A=0.5"}, ...],
             "counts": [4, 3, 3], "capacity": 3, "erasure_prob": 0.2, "describe": "..."},
 "env": {"horizon": 500, "max_age": 790},
 "normalization": {"max_age": 790, "age_mode": "log", "reward_mode": "linear",
                   "cost_scale": 16.09, "knee": 10.0},
 "training": {...}, "evaluation": {...}, "versions": {...}}
```

| `problem`      | `env_id`              | `env` keys                     | `normalization`            |
|----------------|-----------------------|--------------------------------|----------------------------|
| `"scheduling"` | `matbp/Scheduling-v0` | `horizon`, `max_age`           | `SchedulingNormalization` or null |
| `"consensus"`  | `consensus_v0`        | `horizon`, `max_age`, `z_max`, `u_max`; optional `scheduler`, `z_prior` | `ConsensusNormalization` |

:func:`write_artifact` writes the sidecar, :func:`read_artifact` reads and checks it, and
:func:`make_env_from_artifact` rebuilds the (wrapped) training env.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from matbp_envs.model import AgentType, Network

__all__ = ["ARTIFACT_FORMAT", "PROBLEMS", "write_artifact", "read_artifact", "make_env_from_artifact",
           "network_to_dict", "network_from_dict", "same_network", "model_path", "sidecar_path",
           "package_versions", "sb3_algorithm", "trained_network"]

ARTIFACT_FORMAT = "matbp-sb3/1"
# problem -> (env id, required env keys, what the model is, how the CLI takes it)
PROBLEMS = {
    "scheduling": ("matbp/Scheduling-v0", ("horizon", "max_age"), "scheduling policy",
                   "--policies sb3:{path}"),
    "consensus": ("consensus_v0", ("horizon", "max_age", "z_max", "u_max"), "consensus controller",
                  "--env consensus --controller sb3:{path}"),
}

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


def package_versions(modules=("stable_baselines3", "torch", "supersuit", "pettingzoo")) -> dict[str, str]:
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


def _check_problem(problem) -> str:
    if problem not in PROBLEMS:
        raise ValueError(f"problem must be one of {sorted(PROBLEMS)}, got {problem!r}")
    return problem


def _check_normalization(problem: str, normalization) -> None:
    from matbp_envs.envs.consensus_wrappers import ConsensusNormalization
    from matbp_envs.envs.scheduling_wrappers import SchedulingNormalization

    if problem == "scheduling":
        allowed, ok = "a SchedulingNormalization or None", normalization is None or isinstance(
            normalization, SchedulingNormalization)
    else:
        allowed, ok = "a ConsensusNormalization", isinstance(normalization, ConsensusNormalization)
    if not ok:
        raise TypeError(f"normalization of a {problem} artifact must be {allowed}, "
                        f"got {type(normalization).__name__}")


def write_artifact(path, problem: str, network: Network, env_config: dict[str, Any], normalization,
                   training: dict[str, Any] | None = None, evaluation: dict[str, Any] | None = None,
                   algorithm: str = "PPO") -> Path:
    """Write the sidecar ``NAME.json`` of the model saved (by SB3) at ``path`` = ``NAME[.zip]``.

    Args:
        problem: ``"scheduling"`` or ``"consensus"``.
        network: the network the model was trained on.
        env_config: the env's settings (the keys of the module's table; extra keys are kept).
        normalization: the wrapper's transforms the model was trained behind.
        training, evaluation: stored as given (JSON-able dicts), when not None.
        algorithm: the stable-baselines3 class that loads the zip.

    The file is written atomically (a temporary file, then a rename); returns its path.
    """
    env_id, keys, _, _ = PROBLEMS[_check_problem(problem)]
    if not isinstance(network, Network):
        raise TypeError(f"network must be a Network, got {network!r}")
    missing = [k for k in keys if k not in env_config]
    if missing:
        raise ValueError(f"env_config of a {problem} artifact lacks {missing} (needs {list(keys)})")
    _check_normalization(problem, normalization)
    data = {"format": ARTIFACT_FORMAT, "problem": problem, "algorithm": algorithm, "env_id": env_id,
            "network": network_to_dict(network), "env": dict(env_config),
            "normalization": None if normalization is None else normalization.as_dict()}
    if training is not None:
        data["training"] = training
    if evaluation is not None:
        data["evaluation"] = evaluation
    data["versions"] = package_versions()
    side = sidecar_path(path)
    side.parent.mkdir(parents=True, exist_ok=True)
    tmp = side.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    tmp.replace(side)
    return side


def read_artifact(path, problem: str | None = None) -> dict[str, Any]:
    """The sidecar of the model at ``path`` (with or without ``.zip``), checked.

    ``problem`` (``"scheduling"`` or ``"consensus"``), when given, must be the artifact's; every
    failure is a one-line ``ValueError`` (for the CLI).
    """
    if problem is not None:
        _check_problem(problem)
    side = sidecar_path(path)
    if not side.is_file():
        raise ValueError(f"no sidecar {side} beside the model {model_path(path)} (the training scripts "
                         "write one; it describes the network, the env and the normalisation)")
    try:
        data = json.loads(side.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"sidecar {side} is not valid JSON: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != ARTIFACT_FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"sidecar {side} has format {found!r}, expected {ARTIFACT_FORMAT!r}")
    found = data.get("problem")
    if found not in PROBLEMS:
        raise ValueError(f"sidecar {side} has problem {found!r}, expected one of {sorted(PROBLEMS)}")
    if problem is not None and found != problem:
        _, _, what, flag = PROBLEMS[found]
        raise ValueError(f"{model_path(path)} is a {what}, not a {PROBLEMS[problem][2]}; use "
                         + flag.format(path=path))
    return data


def make_env_from_artifact(path, num_envs: int | None = None, **overrides):
    """Rebuild the training env of the artifact at ``path``, behind its normalisation wrapper.

    Scheduling: the single env (``num_envs=None``) or the native vector env of ``num_envs``
    sub-envs. Consensus: the parallel env (``num_envs`` must be None). ``overrides`` replace env
    arguments (e.g. ``horizon``).
    """
    meta = read_artifact(path)
    env = meta["env"]
    kwargs = dict(network=network_from_dict(meta["network"]), horizon=env["horizon"],
                  max_age=env["max_age"])
    norm = meta["normalization"]
    if meta["problem"] == "consensus":
        from matbp_envs.envs.consensus_v0 import parallel_env
        from matbp_envs.envs.consensus_wrappers import ConsensusNormalization, NormalizeConsensus

        if num_envs is not None:
            raise ValueError(f"num_envs must be None for a consensus artifact (one parallel env), "
                             f"got {num_envs!r}; see make_consensus_vec_env for vector envs")
        kwargs.update(z_max=env["z_max"], u_max=env["u_max"], z_prior=env.get("z_prior", "mean"),
                      scheduler=env.get("scheduler", "matbp"))
        kwargs.update(overrides)
        return NormalizeConsensus(parallel_env(**kwargs), ConsensusNormalization.from_dict(norm))
    from matbp_envs.envs.scheduling_v0 import SchedulingEnv
    from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
    from matbp_envs.envs.scheduling_wrappers import (NormalizeScheduling, NormalizeSchedulingVector,
                                                     SchedulingNormalization)

    kwargs.update(overrides)
    single = num_envs is None
    base = SchedulingEnv(**kwargs) if single else SchedulingVectorEnv(num_envs=num_envs, **kwargs)
    if norm is None:
        return base
    norm = SchedulingNormalization.from_dict(norm)
    return NormalizeScheduling(base, norm) if single else NormalizeSchedulingVector(base, norm)


def trained_network(meta: dict[str, Any], network: Network | None, what: str,
                    any_size: bool = False) -> Network:
    """The network to evaluate a loaded model on: the training one by default; another one must
    have the same N (unless ``any_size``: a model whose input does not depend on N) and number of
    types (ValueError). With ``any_size`` only other agent types warn (N, C and p may differ);
    otherwise any difference warns."""
    import warnings

    trained = meta["network"]
    if network is None:
        return network_from_dict(trained)
    described = trained.get("describe", "another network")
    n_trained, k_trained = sum(trained["counts"]), len(trained["types"])
    if any_size:
        if network.n_types != k_trained:
            raise ValueError(f"the {what} was trained on {described}: it needs agents of {k_trained} "
                             f"types, got {network.describe()} (observation shape mismatch)")
        ours = network_to_dict(network)["types"]
        if any(np.shape(a[f]) != np.shape(b[f]) or not np.allclose(a[f], b[f])
               for a, b in zip(ours, trained["types"]) for f in _TYPE_FIELDS):
            warnings.warn(f"evaluating a {what} trained on {described} on other agent types: "
                          f"{network.describe()}", stacklevel=3)
        return network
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
