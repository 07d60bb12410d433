"""The SB3 zip of a saved-model artifact, checked against its sidecar, then loaded.

Both loaders (:func:`~matbp_envs.integrations.sb3_scheduler.load_sb3_scheduler` and
:func:`~matbp_envs.integrations.sb3_controller.load_sb3_controller`) read the sidecar with
:func:`~matbp_envs.integrations.artifacts.read_artifact`, then call :func:`load_sb3_model`, which
checks before stable-baselines3 reads any weight:

1. the zip: a zip archive (not empty, not cut short) whose members pass their CRC check and that
   holds SB3's ``data`` and ``policy.pth``;
2. the policy class recorded in ``data`` is one the sidecar's ``algorithm`` loads (a PPO zip is
   not read as SAC);
3. the model's observation and action spaces are those of the sidecar's network, env and
   normalisation (:func:`expected_spaces`), so a sidecar that belongs to another model is refused;

then loads the model and checks that its weights are finite. Every failure is a ``ValueError`` of
one line naming the file.
"""

from __future__ import annotations

import json
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from matbp_envs.integrations.artifacts import model_path, network_from_dict, sb3_algorithm

__all__ = ["SB3_MEMBERS", "expected_spaces", "load_sb3_model", "predict_actions"]

# What stable-baselines3's save() always writes into the zip (and load() needs).
SB3_MEMBERS = ("data", "policy.pth")
_MESSAGE_CHARS = 300


def _one_line(exc: BaseException) -> str:
    """``Type: message`` on one line, cut to a readable length (torch's can run to pages)."""
    text = " ".join(str(exc).split())
    if len(text) > _MESSAGE_CHARS:
        text = text[: _MESSAGE_CHARS - 3] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def expected_spaces(meta: dict[str, Any]):
    """(observation space, action space) of the policy the sidecar ``meta`` describes: the spaces
    of its env (network, ``max_age``, ``z_max``) behind its normalisation, as in training."""
    network = network_from_dict(meta["network"])
    env, norm = meta["env"], meta["normalization"]
    if meta["problem"] == "scheduling":
        from matbp_envs.envs.scheduling_v0 import SchedulingEnv
        from matbp_envs.envs.scheduling_wrappers import SchedulingNormalization

        base = SchedulingEnv(network=network, horizon=env["horizon"], max_age=env["max_age"])
        if norm is None:
            return base.observation_space, base.action_space
        return (SchedulingNormalization.from_dict(norm).observation_space(base.observation_space), base.action_space)
    from matbp_envs.envs.consensus_wrappers import ConsensusNormalization

    norm = ConsensusNormalization.from_dict(norm)
    return norm.observation_space(float(env["z_max"])), norm.action_space()


def _space_difference(got, expected) -> str | None:
    """How the Box ``got`` differs from the Box ``expected`` (as Box equality compares), or None."""
    from gymnasium import spaces

    if not isinstance(got, spaces.Box):
        return f"is a {type(got).__name__}, expected a Box"
    if got.shape != expected.shape:
        return f"has shape {got.shape}, expected {expected.shape}"
    if got.dtype != expected.dtype:
        return f"has dtype {got.dtype}, expected {expected.dtype}"
    for bound in ("low", "high"):
        a, b = getattr(got, bound), getattr(expected, bound)
        bad = np.argwhere(~np.isclose(a, b))
        if bad.size:
            i = tuple(int(j) for j in bad[0])
            return f"has {bound}{list(i)} = {float(a[i]):g}, expected {float(b[i]):g}"
    return None


def _read_data(zip_path: Path) -> dict[str, Any]:
    """SB3's ``data`` entry of the zip (JSON), once the archive is known to be whole."""
    if zip_path.stat().st_size == 0:
        raise ValueError(f"{zip_path} is empty: not a model saved by stable-baselines3")
    if not zipfile.is_zipfile(zip_path):
        raise ValueError(f"{zip_path} is not a zip archive (cut short, or not a model saved by stable-baselines3)")
    try:
        with zipfile.ZipFile(zip_path) as archive:
            names = set(archive.namelist())
            missing = [m for m in SB3_MEMBERS if m not in names]
            bad = None if missing else archive.testzip()
            text = None if missing or bad else archive.read("data").decode("utf-8")
    except Exception as exc:  # a damaged archive fails in many ways: BadZipFile, EOFError, zlib.error, ...
        raise ValueError(f"{zip_path} is a damaged zip archive ({_one_line(exc)})") from exc
    if missing:
        raise ValueError(
            f"{zip_path} lacks {', '.join(missing)} (cut short, or not a model saved by stable-baselines3)"
        )
    if bad is not None:
        raise ValueError(f"{zip_path} is corrupt: its member {bad!r} fails the CRC or header check")
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ValueError(f"{zip_path}: SB3's data entry is not valid JSON ({_one_line(exc)})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{zip_path}: SB3's data entry is not a JSON object")
    return data


def _model_objects(zip_path: Path, data: dict[str, Any]) -> dict[str, Any]:
    """The policy class and the spaces recorded in ``data`` (cloudpickled by SB3), nothing else."""
    from stable_baselines3.common.save_util import json_to_data

    keys = ("policy_class", "observation_space", "action_space")
    missing = [k for k in keys if k not in data]
    if missing:
        raise ValueError(f"{zip_path}: SB3's data entry lacks {', '.join(missing)}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # json_to_data warns and drops what it cannot read
            objects = json_to_data(json.dumps({k: data[k] for k in keys}))
    except Exception as exc:  # unpickling damaged bytes raises whatever the bytes decode to
        raise ValueError(f"{zip_path}: SB3's data entry cannot be read ({_one_line(exc)})") from exc
    unread = [k for k in keys if k not in objects]
    if unread:
        raise ValueError(f"{zip_path}: SB3's data entry cannot be read: {', '.join(unread)}")
    return objects


def load_sb3_model(path, meta: dict[str, Any], device: str = "cpu"):
    """The stable-baselines3 model in ``PATH.zip``, checked against its sidecar ``meta``.

    ``meta`` is the sidecar as :func:`~matbp_envs.integrations.artifacts.read_artifact` returns it
    (already checked). See the module docstring for the checks; every failure is a one-line
    ``ValueError`` naming the zip.
    """
    zip_path = model_path(path)
    if not zip_path.is_file():
        raise ValueError(f"no SB3 model at {zip_path}")
    algorithm = meta["algorithm"]
    cls = sb3_algorithm(algorithm)
    objects = _model_objects(zip_path, _read_data(zip_path))
    policy = objects["policy_class"]
    accepted = tuple(set(cls.policy_aliases.values()))
    if not (isinstance(policy, type) and issubclass(policy, accepted)):
        name = getattr(policy, "__name__", type(policy).__name__)
        raise ValueError(
            f"{zip_path} holds a {name}, which {algorithm} (the sidecar's algorithm) does not "
            "load: a model of another algorithm?"
        )
    try:
        observation, action = expected_spaces(meta)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{zip_path}: the sidecar's env: {exc}") from None
    for what, got, expected in (
        ("observation", objects["observation_space"], observation),
        ("action", objects["action_space"], action),
    ):
        difference = _space_difference(got, expected)
        if difference is not None:
            raise ValueError(
                f"{zip_path}: the model's {what} space {difference} from the sidecar's "
                "network, env and normalization: the sidecar of another model?"
            )
    # torch warns about what it finds in damaged weights: kept for a model that loads, dropped
    # with the error for one that does not (the error says it all, in one line)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            model = cls.load(str(zip_path), device=device)
        except Exception as exc:  # SB3 and torch report damaged weights in many ways
            raise ValueError(
                f"{zip_path}: stable-baselines3 cannot load the {algorithm} model ({_one_line(exc)}): corrupt weights?"
            ) from exc
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno, source=w.source)
    if not all(bool(p.isfinite().all()) for p in model.policy.parameters()):
        raise ValueError(f"{zip_path}: the policy's weights hold NaN or inf (corrupt weights?)")
    return model


def predict_actions(model, obs: np.ndarray, name: str) -> np.ndarray:
    """The deterministic actions of ``model`` for ``obs``; a one-line ``ValueError`` naming
    ``name`` if one is NaN (a trained policy never hands NaN on as a score or a control).

    torch's distributions refuse a NaN mean themselves (PPO, A2C, SAC), the deterministic actors
    (TD3, DDPG) return it: either way the error names the policy.
    """
    try:
        actions, _ = model.predict(obs, deterministic=True)
    except ValueError as exc:
        raise ValueError(f"the trained policy {name} could not act: {_one_line(exc)}") from exc
    actions = np.asarray(actions)
    if np.isnan(actions).any():
        raise ValueError(f"the trained policy {name} produced NaN actions")
    return actions
