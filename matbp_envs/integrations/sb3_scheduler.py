"""Trained SB3 scheduling policies as reference-style schedulers (``matbp evaluate --policies sb3:PATH``).

A policy trained by ``train/scheduling_ppo.py`` is saved as ``NAME.zip`` (SB3's format) with the
sidecar ``NAME.json`` of :mod:`matbp_envs.integrations.artifacts` (``"problem": "scheduling"``).
:func:`load_sb3_scheduler` returns a :class:`~matbp_envs.policies.schedulers.Scheduler`: it runs
the policy deterministically on the (normalised) observation the env would emit for the given
ages, so the harness and the CLI evaluate it exactly like MATB-P or the Whittle index.
``make_scheduler("sb3:PATH", network)`` loads it through this module.

An agent-wise policy (:class:`~matbp_envs.integrations.agentwise.AgentwisePolicy`) has weights
that do not depend on N: it is evaluated at any N, C and p (same number of types) by calling its
networks directly (SB3's ``predict`` would refuse an observation shape other than the training
one). A flat MLP policy reads exactly the training N: another N is a shape error.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from matbp_envs.core.observations import SchedulingObservation
from matbp_envs.envs.scheduling_wrappers import SchedulingNormalization
from matbp_envs.integrations.agentwise import is_agentwise
from matbp_envs.integrations.artifacts import model_path, read_artifact, trained_network
from matbp_envs.integrations.sb3_model import load_sb3_model, predict_actions
from matbp_envs.model import Network
from matbp_envs.policies.schedulers import Scheduler

__all__ = ["SB3Scheduler", "load_sb3_scheduler"]


class SB3Scheduler(Scheduler):
    """A trained SB3 policy behind the :class:`Scheduler` interface (deterministic actions).

    ``scores(age, rngs)`` builds the observations the env emits for ``age`` (AoI column and type
    one-hot; ages above the training AoI cap are clipped to it), applies the training
    normalisation, and returns the policy's mean action clipped to [-1, 1] as float32 (R, N); a
    NaN action is a ``ValueError`` naming the policy. ``rngs`` is not used.
    """

    def __init__(self, model, network: Network, meta: dict[str, Any], max_age: int | None = None, name: str = "sb3"):
        super().__init__(network, max_age)
        self.model = model
        self.meta = meta
        self.name = name
        self.train_max_age = int(meta["env"]["max_age"])
        norm = meta.get("normalization")
        self.normalization = None if norm is None else SchedulingNormalization.from_dict(norm)
        n, k = network.n_agents, network.n_types
        self._obs = SchedulingObservation(network)
        expected = tuple(model.observation_space.shape)
        self.agentwise = is_agentwise(model)
        if self.agentwise:
            if expected[-1] != self._obs.template.shape[-1]:
                raise ValueError(
                    f"the agent-wise policy reads rows of {expected[-1]} features "
                    f"(AoI and {expected[-1] - 1} types), the network gives "
                    f"{self._obs.template.shape[-1]} ({k} types)"
                )
        elif expected != self._obs.template.shape:
            raise ValueError(
                f"the policy expects observations of shape {expected}, the network gives "
                f"{self._obs.template.shape} (N = {n}, {k} types)"
            )

    def observation(self, age: np.ndarray) -> np.ndarray:
        obs = self._obs(np.minimum(age, self.train_max_age))
        return obs if self.normalization is None else self.normalization.observation(obs)

    def scores(self, age, rngs=None):
        if self.agentwise:
            actions = np.asarray(self.model.policy.scores(self.observation(np.asarray(age))))
            if np.isnan(actions).any():
                raise ValueError(f"the trained policy {self.name} produced NaN actions")
        else:
            actions = predict_actions(self.model, self.observation(age), self.name)
        return np.clip(actions.astype(np.float32).reshape(np.shape(age)), -1.0, 1.0)


def load_sb3_scheduler(
    path, network: Network | None = None, max_age: int | None = None, device: str = "cpu"
) -> SB3Scheduler:
    """Load ``PATH.zip`` (+ ``PATH.json``) as a scheduler for ``network`` (default: the training one).

    A network other than the training one (same N and number of types) is allowed, with a warning:
    the policy then generalises, or not. An agent-wise policy also takes another N (any C and p;
    other agent types warn). Errors (missing files, mismatched shapes, SB3 missing) are
    ``ValueError`` s with one-line messages, so the CLI can report them.
    """
    zip_path = model_path(path)
    if not zip_path.is_file():
        raise ValueError(f"no SB3 model at {zip_path}")
    meta = read_artifact(zip_path, "scheduling")
    try:  # the network is checked first: its message names the training network
        checked, mismatch = trained_network(meta, network, "policy", zip_path), None
    except ValueError as exc:
        checked, mismatch = None, exc
    if mismatch is None:
        model = load_sb3_model(zip_path, meta, device)
    else:
        model = _any_size_model(zip_path, meta, device, mismatch)
        checked = trained_network(meta, network, "policy", zip_path, any_size=True)
    return SB3Scheduler(model, checked, meta, max_age, name=f"sb3:{path}")


def _any_size_model(zip_path, meta, device, mismatch: ValueError):
    """The model, if it is agent-wise (its input does not depend on N); else the network's error."""
    try:
        model = load_sb3_model(zip_path, meta, device)
    except ValueError:
        raise mismatch from None
    if not is_agentwise(model):
        raise mismatch
    return model
