"""Saved-model artifacts of both envs: ``NAME.zip`` (SB3's format) and the sidecar ``NAME.json``.

One format for trained scheduling policies (``train/scheduling_ppo.py``) and consensus
controllers (``train/consensus_ppo.py``); ``problem`` says which, so a loader given the other one
says so. The sidecar describes everything needed to rebuild the policy's inputs without the
training script: the network, the env and the normalisation it was trained behind.

```json
{"format": "matbp-sb3/1", "problem": "scheduling", "algorithm": "PPO",
 "env_id": "matbp/Scheduling-v0",
 "network": {"types": [{"name": "A=0.5", "A": [[0.5]], "B": ..., "erasure_prob": 0.2, "share": 0.333}, ...],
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

The sidecar also holds a ``fingerprint``: the SHA-256 of each of ``problem``, ``algorithm``,
``env_id``, ``network``, ``env`` and ``normalization`` as written. Most edits of the normalisation
(``age_mode`` log or linear, ``max_age``, the time and action scales) leave the model's observation
space as it was, so no check of the zip alone could see them; the fingerprint does, and a sidecar
edited by hand is refused instead of silently feeding the policy other inputs than in training.

:func:`save_policy` saves a trained SB3 model and its sidecar in one call, reading the network, the
env settings and the normalisation off the env it was trained on; :func:`write_artifact` writes
the sidecar of settings given explicitly, :func:`read_artifact` reads and checks it (keys,
values, fingerprint), and :func:`make_env_from_artifact` rebuilds the (wrapped) training env.
:mod:`matbp_envs.integrations.sb3_model` checks the zip against the sidecar and loads it.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from matbp_envs.envs.consensus_wrappers import ConsensusNormalization, NormalizeConsensus
from matbp_envs.envs.scheduling_wrappers import NormalizeScheduling, NormalizeSchedulingVector, SchedulingNormalization
from matbp_envs.envs.spec import ConsensusSpec, ProblemSpec, SchedulingSpec
from matbp_envs.model import Network, check_choice, check_game_dims, check_int, check_real
from matbp_envs.model.network_json import (
    NETWORK_KEYS,
    TYPE_FIELDS,
    json_digest,
    network_from_dict,
    network_to_dict,
    same_network,
)

__all__ = [
    "ARTIFACT_FORMAT",
    "PROBLEMS",
    "ALGORITHMS",
    "SIDECAR_KEYS",
    "FINGERPRINTED",
    "save_policy",
    "write_artifact",
    "read_artifact",
    "check_sidecar",
    "fingerprint",
    "make_env_from_artifact",
    "network_to_dict",
    "network_from_dict",
    "same_network",
    "model_path",
    "sidecar_path",
    "package_versions",
    "sb3_algorithm",
    "trained_network",
    "sidecar_env",
    "spec_from_sidecar",
]

ARTIFACT_FORMAT = "matbp-sb3/1"


class Problem(NamedTuple):
    """What an artifact of a problem holds and how it is checked and loaded."""

    env_id: str
    env_keys: tuple[str, ...]  # the keys its sidecar's env entry must have
    what: str  # what the model is
    flag: str  # how the CLI takes it
    spec: type  # its spec class
    normalization: type  # its normalisation's class
    needs_normalization: bool  # the model cannot be run without it
    bounds: tuple[str, ...]  # env keys that are positive numbers


PROBLEMS = {
    "scheduling": Problem(
        "matbp/Scheduling-v0",
        ("horizon", "max_age"),
        "scheduling policy",
        "--policies sb3:{path}",
        SchedulingSpec,
        SchedulingNormalization,
        False,
        (),
    ),
    "consensus": Problem(
        "consensus_v0",
        ("horizon", "max_age", "z_max", "u_max"),
        "consensus controller",
        "--env consensus --controller sb3:{path}",
        ConsensusSpec,
        ConsensusNormalization,
        True,
        ("z_max", "u_max"),
    ),
}

# The stable-baselines3 algorithms for Box actions (both problems act in a Box); DQN needs Discrete.
ALGORITHMS = ("A2C", "DDPG", "PPO", "SAC", "TD3")
SIDECAR_KEYS = ("format", "problem", "algorithm", "env_id", "network", "env", "normalization", "fingerprint")
# The entries that decide what the policy sees and how it is loaded (not training, evaluation,
# versions: those describe the run and are rewritten after the final evaluation).
FINGERPRINTED = ("problem", "algorithm", "env_id", "network", "env", "normalization")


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
    return check_choice("problem", problem, sorted(PROBLEMS))


def _check_algorithm(algorithm) -> str:
    # ALGORITHMS: the stable-baselines3 algorithms for Box actions
    return check_choice("algorithm", algorithm, ALGORITHMS)


def _check_normalization(problem: str, normalization) -> None:
    cls, needed = PROBLEMS[problem].normalization, PROBLEMS[problem].needs_normalization
    allowed = f"a {cls.__name__}" + ("" if needed else " or None")
    if not (isinstance(normalization, cls) or (normalization is None and not needed)):
        raise TypeError(f"normalization of a {problem} artifact must be {allowed}, got {type(normalization).__name__}")


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def fingerprint(data: dict[str, Any]) -> dict[str, str]:
    """The SHA-256 (hex) of each :data:`FINGERPRINTED` entry of a sidecar, over its canonical JSON
    (sorted keys, no spaces): layout and key order do not count, any change of a value does."""
    return {key: json_digest(data.get(key)) for key in FINGERPRINTED}


def write_artifact(
    path,
    problem: str,
    network: Network,
    env_config: dict[str, Any],
    normalization,
    training: dict[str, Any] | None = None,
    evaluation: dict[str, Any] | None = None,
    algorithm: str = "PPO",
) -> Path:
    """Write the sidecar ``NAME.json`` of the model saved (by SB3) at ``path`` = ``NAME[.zip]``.

    Args:
        problem: ``"scheduling"`` or ``"consensus"``.
        network: the network the model was trained on.
        env_config: the env's settings (the keys of the module's table; extra keys are kept).
        normalization: the wrapper's transforms the model was trained behind.
        training: stored as given (a JSON-able dict), when not None.
        evaluation: stored as given (a JSON-able dict), when not None.
        algorithm: the stable-baselines3 class that loads the zip, one of :data:`ALGORITHMS`.

    The sidecar gets the :func:`fingerprint` of what it holds and passes :func:`check_sidecar`
    before it is written, atomically (a temporary file, then a rename); returns its path.
    """
    entry = PROBLEMS[_check_problem(problem)]
    env_id, keys = entry.env_id, entry.env_keys
    _check_algorithm(algorithm)
    if not isinstance(network, Network):
        raise TypeError(f"network must be a Network, got {network!r}")
    if not isinstance(env_config, dict):
        raise TypeError(f"env_config must be a dict, got {type(env_config).__name__}")
    missing = [k for k in keys if k not in env_config]
    if missing:
        raise ValueError(f"env_config of a {problem} artifact lacks {missing} (needs {list(keys)})")
    _check_normalization(problem, normalization)
    data = {
        "format": ARTIFACT_FORMAT,
        "problem": problem,
        "algorithm": algorithm,
        "env_id": env_id,
        "network": network_to_dict(network),
        "env": dict(env_config),
        "normalization": None if normalization is None else normalization.as_dict(),
    }
    if training is not None:
        data["training"] = training
    if evaluation is not None:
        data["evaluation"] = evaluation
    data["versions"] = package_versions()
    data = json.loads(json.dumps(data, default=_jsonable))  # fingerprint what the file will hold
    data["fingerprint"] = fingerprint(data)
    side = sidecar_path(path)
    check_sidecar(data, f"the sidecar {side} to write")
    side.parent.mkdir(parents=True, exist_ok=True)
    tmp = side.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(side)
    return side


def _training_env(env):
    """(base env, normalisation or None) of an env as a training script holds it: the env itself,
    behind the package's normalisation wrappers, Gymnasium's wrappers, SB3's VecEnv wrappers,
    the SB3 adapter or SuperSuit's vector envs."""
    from matbp_envs.envs.consensus_v0 import ConsensusEnv
    from matbp_envs.envs.scheduling_v0 import SchedulingEnv
    from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv

    normalization, seen = None, 0
    while not isinstance(env, (SchedulingEnv, SchedulingVectorEnv, ConsensusEnv)):
        if normalization is None and dataclasses.is_dataclass(getattr(env, "normalization", None)):
            normalization = env.normalization
        inner = None
        for name in ("env", "venv", "par_env", "aec_env"):
            inner = env.__dict__.get(name) if hasattr(env, "__dict__") else None
            if inner is not None:
                break
        for name in ("vec_envs", "envs"):  # SuperSuit's concatenated copies, SB3's DummyVecEnv
            if inner is None and isinstance(getattr(env, name, None), list) and getattr(env, name):
                inner = getattr(env, name)[0]
        seen += 1
        if inner is None or seen > 64:
            raise TypeError(
                f"env must be the env the model was trained on (matbp/Scheduling-v0, its vector env or "
                f"consensus_v0, possibly wrapped), got {type(env).__name__}, which wraps none of them"
            )
        env = inner
    return env, normalization


def save_policy(model, env, path, training: dict[str, Any] | None = None, evaluation: dict[str, Any] | None = None):
    """Save a trained stable-baselines3 ``model`` as ``NAME.zip`` and its sidecar ``NAME.json``, what
    ``matbp evaluate --policies sb3:NAME.zip`` (or ``--controller sb3:NAME.zip``) needs.

    Args:
        model: the SB3 model (its class, e.g. PPO, is the sidecar's ``algorithm``).
        env: the env it was trained on, as the script holds it: ``gym.make("matbp/Scheduling-v0")``,
            the native vector env, ``make_scheduling_vec_env``'s or ``make_consensus_vec_env``'s
            result, ``consensus_v0.parallel_env``, each possibly behind the normalisation wrapper
            (whose settings are saved) and other wrappers; None: ``model.get_env()``.
        path: ``NAME`` or ``NAME.zip``.
        training: stored in the sidecar as given (a JSON-able dict).
        evaluation: stored in the sidecar as given (a JSON-able dict).

    Returns the sidecar's path. The network, the horizon, the AoI cap and (for the game) the
    bounds, scheduler and prior are read off the env.
    """

    if not callable(getattr(model, "save", None)):
        raise TypeError(f"model must be a stable-baselines3 model (with .save), got {type(model).__name__}")
    algorithm = type(model).__name__
    _check_algorithm(algorithm)
    base, normalization = _training_env(model.get_env() if env is None else env)
    spec = base.problem_spec
    if isinstance(spec, ConsensusSpec) and normalization is None:
        raise ValueError(
            "a consensus controller is trained behind NormalizeConsensus (make_consensus_vec_env "
            "puts it there); env has none, so the controller's inputs cannot be rebuilt"
        )
    zip_path = model_path(path)
    zip_path.parent.mkdir(parents=True, exist_ok=True)
    model.save(str(zip_path))
    return write_artifact(
        zip_path,
        spec.PROBLEM,
        spec.network,
        sidecar_env(spec),
        normalization,
        training,
        evaluation,
        algorithm=algorithm,
    )


def sidecar_env(spec: ProblemSpec) -> dict[str, Any]:
    """The ``env`` entry of a sidecar: the spec's fields but the network (an entry of its own) and
    the core (which changes no result); a scheduler object is kept by its name, if it has one."""
    data = {name: getattr(spec, name) for name in spec.setting_names() if name != "core"}
    if not isinstance(data.get("scheduler", ""), str):
        name = getattr(data.pop("scheduler"), "name", "")
        if name:
            data["scheduler"] = name
    return data


def spec_from_sidecar(meta: dict[str, Any]) -> ProblemSpec:
    """The spec a model was trained on, from its checked sidecar (:func:`read_artifact`); keys of
    ``env`` that are no field of the spec are left out, fields a sidecar lacks take their defaults."""
    cls = PROBLEMS[meta["problem"]].spec
    names = cls.setting_names()
    return cls.from_dict({"network": meta["network"], **{k: v for k, v in meta["env"].items() if k in names}})


def _kind(value) -> str:
    """What a parsed JSON value is, in JSON's words."""
    if value is None:
        return "null"
    # bool before int: a JSON boolean parses to a Python bool, a subclass of int
    for types, name in (
        (bool, "a boolean"),
        (dict, "an object"),
        (list, "a list"),
        (str, "a string"),
        ((int, float), "a number"),
    ):
        if isinstance(value, types):
            return name
    return type(value).__name__


def _names(keys) -> str:
    return ", ".join(repr(k) for k in keys)


def _entry(label: str, where: str, value, keys: tuple[str, ...], owner: str):
    """``value`` if it is a JSON object with every one of ``keys``, else a ValueError naming them."""
    if not isinstance(value, dict):
        raise ValueError(f"{label}: {where} must be a JSON object, got {_kind(value)}")
    missing = [k for k in keys if k not in value]
    if missing:
        raise ValueError(
            f"{label}: {where} lacks the key{'s' * (len(missing) > 1)} {_names(missing)} "
            f"({owner} has {', '.join(keys)})"
        )
    return value


def check_sidecar(data, label: str = "sidecar") -> None:
    """Check a parsed sidecar; a ``ValueError`` of one line starting with ``label`` if it is not valid.

    In this order: a JSON object of :data:`ARTIFACT_FORMAT`; every key of :data:`SIDECAR_KEYS`; a
    known ``problem``, its ``env_id`` and an ``algorithm`` of :data:`ALGORITHMS`; the keys of
    ``network`` (and of each type), of ``env`` (the problem's) and of ``normalization``; the
    :func:`fingerprint`; then the values (the network and the normalisation are rebuilt; a consensus
    normalisation must have the network's n, m and number of types).
    """
    if not isinstance(data, dict):
        raise ValueError(f"{label} holds {_kind(data)}, not an object: it is not a {ARTIFACT_FORMAT} sidecar")
    if "format" in data and data["format"] != ARTIFACT_FORMAT:
        raise ValueError(f"{label} has format {data['format']!r}, expected {ARTIFACT_FORMAT!r}")
    missing = [k for k in SIDECAR_KEYS if k not in data]
    if missing:
        raise ValueError(
            f"{label} lacks the key{'s' * (len(missing) > 1)} {_names(missing)} "
            f"(a {ARTIFACT_FORMAT} sidecar has {', '.join(SIDECAR_KEYS)})"
        )
    problem = data["problem"]
    if not isinstance(problem, str) or problem not in PROBLEMS:
        raise ValueError(f"{label} has problem {problem!r}, expected one of {sorted(PROBLEMS)}")
    env_id, env_keys = PROBLEMS[problem].env_id, PROBLEMS[problem].env_keys
    if data["env_id"] != env_id:
        raise ValueError(f"{label} has env_id {data['env_id']!r}; a {problem} artifact has {env_id!r}")
    if not isinstance(data["algorithm"], str) or data["algorithm"] not in ALGORITHMS:
        raise ValueError(
            f"{label} names the algorithm {data['algorithm']!r}; the loaders take "
            f"{', '.join(ALGORITHMS)} (the stable-baselines3 algorithms for Box actions)"
        )
    network = _entry(label, "network", data["network"], NETWORK_KEYS, "a network")
    types = network["types"]
    if not isinstance(types, list) or not types:
        raise ValueError(f"{label}: network.types must be a non-empty list, got {_kind(types)}")
    for i, t in enumerate(types):
        _entry(label, f"network.types[{i}]", t, TYPE_FIELDS + ("share", "name"), "a type")
    env = _entry(label, "env", data["env"], env_keys, f"the env of a {problem} artifact")
    norm_cls = PROBLEMS[problem].normalization
    norm = data["normalization"]
    if norm is None and PROBLEMS[problem].needs_normalization:
        raise ValueError(f"{label}: normalization is null; a consensus artifact has a {norm_cls.__name__}")
    if norm is not None:
        _entry(
            label, "normalization", norm, tuple(f.name for f in dataclasses.fields(norm_cls)), f"a {norm_cls.__name__}"
        )
    recorded = data["fingerprint"]
    if not isinstance(recorded, dict):
        raise ValueError(f"{label}: fingerprint must be an object of SHA-256 digests, got {_kind(recorded)}")
    edited = [k for k, digest in fingerprint(data).items() if recorded.get(k) != digest]
    if edited:
        raise ValueError(
            f"{label}: {_names(edited)} no longer match{'es' * (len(edited) == 1)} the "
            "fingerprint written with the model (edited since?): the model would be evaluated "
            "with other settings than it was trained with; restore the sidecar or retrain"
        )
    _check_values(label, problem, network, env, norm_cls, norm)


def _check_values(label: str, problem: str, network: dict, env: dict, norm_cls, norm) -> None:
    try:
        net = network_from_dict(network)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{label}: network: {exc}") from None
    try:
        check_int("env.horizon", env["horizon"], 1)
        check_int("env.max_age", env["max_age"], 1)
        for key in PROBLEMS[problem].bounds:
            check_real(f"env.{key}", env[key], 0.0, open_lo=True)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{label}: {exc}") from None
    if norm is None:
        return
    try:
        normalization = norm_cls.from_dict(norm)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{label}: normalization: {exc}") from None
    if hasattr(normalization, "state_dim"):  # a game's: it fixes the network's dimensions
        try:
            n, m = check_game_dims(net)
        except ValueError as exc:
            raise ValueError(f"{label}: network: {exc}") from None
        got = (normalization.state_dim, normalization.control_dim, normalization.n_types)
        if got != (n, m, net.n_types):
            raise ValueError(
                f"{label}: the normalization is for (n, m, n_types) = {got}, the network has {(n, m, net.n_types)}"
            )


def read_artifact(path, problem: str | None = None) -> dict[str, Any]:
    """The sidecar of the model at ``path`` (with or without ``.zip``), checked by :func:`check_sidecar`.

    ``problem`` (``"scheduling"`` or ``"consensus"``), when given, must be the artifact's; every
    failure is a one-line ``ValueError`` naming the file (for the CLI).
    """
    if problem is not None:
        _check_problem(problem)
    side = sidecar_path(path)
    if not side.is_file():
        raise ValueError(
            f"no sidecar {side} beside the model {model_path(path)}: it describes the network, the env "
            "and the normalisation; the training scripts write one, and for a model of your own "
            "matbp_envs.integrations.artifacts.save_policy(model, env, path) saves both"
        )
    try:
        data = json.loads(side.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"sidecar {side} is not valid JSON: {exc}") from None
    except (OSError, UnicodeDecodeError, RecursionError) as exc:
        raise ValueError(f"sidecar {side} cannot be read: {type(exc).__name__}: {exc}") from None
    check_sidecar(data, f"sidecar {side}")
    found = data["problem"]
    if problem is not None and found != problem:
        what, flag = PROBLEMS[found].what, PROBLEMS[found].flag
        raise ValueError(
            f"{model_path(path)} is a {what}, not a {PROBLEMS[problem].what}; use " + flag.format(path=path)
        )
    return data


def make_env_from_artifact(path, num_envs: int | None = None, **overrides):
    """Rebuild the training env of the artifact at ``path``, behind its normalisation wrapper.

    Scheduling: the single env (``num_envs=None``) or the native vector env of ``num_envs``
    sub-envs. Consensus: the parallel env (``num_envs`` must be None). ``overrides`` replace env
    arguments (e.g. ``horizon``).
    """
    meta = read_artifact(path)
    spec = spec_from_sidecar(meta)
    fields = {"network", *spec.setting_names()}
    spec = spec.replace(**{k: v for k, v in overrides.items() if k in fields})
    kwargs = {k: v for k, v in overrides.items() if k not in fields}
    norm = meta["normalization"]
    if isinstance(spec, ConsensusSpec):
        from matbp_envs.envs.consensus_v0 import parallel_env

        if num_envs is not None:
            raise ValueError(
                f"num_envs must be None for a consensus artifact (one parallel env), "
                f"got {num_envs!r}; see make_consensus_vec_env for vector envs"
            )
        return NormalizeConsensus(parallel_env(problem_spec=spec, **kwargs), ConsensusNormalization.from_dict(norm))
    from matbp_envs.envs.scheduling_v0 import SchedulingEnv
    from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv

    kwargs["problem_spec"] = spec
    single = num_envs is None
    base = SchedulingEnv(**kwargs) if single else SchedulingVectorEnv(num_envs=num_envs, **kwargs)
    if norm is None:
        return base
    norm = SchedulingNormalization.from_dict(norm)
    return NormalizeScheduling(base, norm) if single else NormalizeSchedulingVector(base, norm)


def trained_network(
    meta: dict[str, Any], network: Network | None, what: str, path=None, any_size: bool = False
) -> Network:
    """The network to evaluate a loaded model on: the training one by default; another one must
    have the same N (unless ``any_size``: a model whose input does not depend on N) and number of
    types (ValueError, naming the model at ``path`` if given). With ``any_size`` only other agent
    types warn (N, C and p may differ); otherwise any difference warns."""
    import warnings

    trained = meta["network"]
    if network is None:
        return network_from_dict(trained)
    described = network_from_dict(trained).describe()
    n_trained, k_trained = sum(trained["counts"]), len(trained["types"])
    if any_size:
        if network.n_types != k_trained:
            raise ValueError(
                f"the {what} was trained on {described}: it needs agents of {k_trained} "
                f"types, got {network.describe()} (observation shape mismatch)"
            )
        ours = network_to_dict(network)["types"]
        if any(
            np.shape(a[f]) != np.shape(b[f]) or not np.allclose(a[f], b[f])
            for a, b in zip(ours, trained["types"])
            for f in TYPE_FIELDS
        ):
            warnings.warn(
                f"evaluating a {what} trained on {described} on other agent types: {network.describe()}", stacklevel=3
            )
        return network
    if (network.n_agents, network.n_types) != (n_trained, k_trained):
        where = "" if path is None else f"{model_path(path)}: "
        raise ValueError(
            f"{where}the {what} was trained on {described}: it needs N = {n_trained} agents "
            f"of {k_trained} types, got {network.describe()} (observation shape mismatch)"
        )
    if not same_network(network_to_dict(network), trained):
        warnings.warn(f"evaluating a {what} trained on {described} on {network.describe()}", stacklevel=3)
    return network


def sb3_algorithm(name: str):
    """The stable-baselines3 class of an algorithm of :data:`ALGORITHMS`; ValueError if unavailable."""
    _check_algorithm(name)
    try:
        import stable_baselines3
    except ImportError:
        raise ValueError(
            "loading an sb3: model needs stable-baselines3: pip install torch==2.13.0 "
            "&& pip install 'matbp-envs[train]' (torch first: see the README)"
        ) from None
    return getattr(stable_baselines3, name)
