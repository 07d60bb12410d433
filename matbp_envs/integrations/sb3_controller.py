"""Trained SB3 consensus policies as batched controllers (``matbp evaluate --env consensus --controller sb3:PATH``).

A parameter-shared policy trained by ``train/consensus_ppo.py`` is saved as ``NAME.zip`` (SB3's
format) with the sidecar ``NAME.json`` of :mod:`matbp_envs.integrations.artifacts`
(``"problem": "consensus"``).

:func:`load_sb3_controller` returns an :class:`SB3Controller`, a
:class:`~matbp_envs.core.consensus.Controller` (``reset(n_runs)``, ``control(z, age, k)`` over (R, N)): it builds
for all R x N agents at once the observation ``consensus_v0`` emits (Z clipped to +-z_max in
float32, AoI, k / horizon, type one-hot), applies the training normalisation
(:class:`~matbp_envs.envs.consensus_wrappers.ConsensusNormalization`), runs
``policy.predict(..., deterministic=True)`` on the R x N rows in one call, and maps the actions to
U exactly as :class:`~matbp_envs.envs.consensus_wrappers.NormalizeConsensus` does (then clips to
+-u_max, as the env does). So ``simulate_consensus(net, "matbp", controller, [s], T)`` equals stepping
the wrapped env for seed s with the same policy (bit for bit for one run; for R > 1 runs the
network's forward pass sees a larger batch, which may change float32 round-off in the last bits).
``make_controller("sb3:PATH", network, horizon)`` loads it through this module.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from matbp_envs.core.consensus import Controller
from matbp_envs.core.observations import ConsensusObservation
from matbp_envs.envs.consensus_wrappers import ConsensusNormalization
from matbp_envs.integrations.artifacts import model_path, read_artifact, trained_network
from matbp_envs.integrations.sb3_model import load_sb3_model, predict_actions
from matbp_envs.model import Network, check_int

__all__ = ["SB3Controller", "load_sb3_controller"]


class SB3Controller(Controller):
    """A trained parameter-shared SB3 policy as a batched consensus controller (deterministic).

    Implements :class:`~matbp_envs.core.consensus.Controller`; a NaN action is a ``ValueError``
    naming the policy.

    Args:
        model: an SB3 model (anything with ``predict(obs, deterministic=True)`` and
            ``observation_space``), trained behind :class:`NormalizeConsensus`.
        network: the game to control (same N and number of types as in training).
        meta: the sidecar (its ``env`` and ``normalization`` entries are used).
        horizon: the episode length whose k / horizon the env would show (default: training's).
    """

    def __init__(self, model, network: Network, meta: dict[str, Any], horizon: int | None = None, name: str = "sb3"):
        self.model = model
        self.network = network
        self.meta = meta
        self.name = name
        env = meta["env"]
        self.train_horizon = int(env["horizon"])
        self.horizon = self.train_horizon if horizon is None else check_int("horizon", horizon, 1)
        self.z_max = float(env["z_max"])
        self.u_max = float(env["u_max"])
        self.normalization = ConsensusNormalization.from_dict(meta["normalization"])
        norm = self.normalization
        if norm.n_types != network.n_types:
            raise ValueError(f"the policy was trained on {norm.n_types} types, the network has {network.n_types}")
        n = norm.state_dim
        if norm.time_mode == "horizon" and self.horizon != self.train_horizon:
            warnings.warn(
                f"the policy sees k / horizon and was trained with horizon "
                f"{self.train_horizon}; evaluating with horizon {self.horizon} changes "
                "that feature",
                stacklevel=2,
            )
        self.type_index = np.asarray(network.type_index)
        self._obs = ConsensusObservation(network, n, self.horizon, self.z_max)
        expected = tuple(model.observation_space.shape)
        if expected != (norm.obs_dim,):
            raise ValueError(
                f"the policy expects observations of shape {expected}, the network gives ({norm.obs_dim},)"
            )
        self.n_runs = None

    def reset(self, n_runs: int) -> None:
        """Start of an episode (the policy is stateless)."""
        self.n_runs = int(n_runs)

    def raw_observation(self, z: np.ndarray, age: np.ndarray, k: int) -> np.ndarray:
        """The env's (unnormalised) observations, float32 (R, N, n + 2 + n_types)."""
        z = np.asarray(z)
        n = self.normalization.state_dim
        N = self.network.n_agents
        if z.ndim != 3 or z.shape[1:] != (N, n):
            raise ValueError(f"z must have shape (R, {N}, {n}), got {z.shape}")
        if np.shape(age) != z.shape[:2]:
            raise ValueError(f"age must have shape {z.shape[:2]}, got {np.shape(age)}")
        return self._obs(z, age, k)

    def observation(self, z, age, k) -> np.ndarray:
        """The normalised observations the policy sees, float32 (R, N, obs_dim)."""
        return self.normalization.observation(self.raw_observation(z, age, k), self.horizon)

    def control(self, z, age, k) -> np.ndarray:
        obs = self.observation(z, age, k)
        R, N, d = obs.shape
        actions = predict_actions(self.model, obs.reshape(R * N, d), self.name)
        U = self.normalization.action(actions.reshape(R, N, self.normalization.control_dim), self.type_index)
        np.clip(U, -self.u_max, self.u_max, out=U)  # finite: NaN was refused, inf clipped to +-1
        return U

    def __repr__(self) -> str:
        return f"SB3Controller({self.name!r}, {self.network.describe()})"


def load_sb3_controller(
    path, network: Network | None = None, horizon: int | None = None, device: str = "cpu"
) -> SB3Controller:
    """Load ``PATH.zip`` (+ ``PATH.json``) as a consensus controller for ``network``.

    ``network`` defaults to the training network. The policy reads one agent's row, whose size does
    not depend on N: any N, C and p with the same number of types is accepted, other agent types
    with a warning (the policy then generalises, or not). ``horizon`` is the episode
    length of the evaluation (it sets the k / horizon feature; the default time feature of the
    normalisation does not depend on it). Errors are one-line ``ValueError`` s, for the CLI.
    """
    zip_path = model_path(path)
    if not zip_path.is_file():
        raise ValueError(f"no SB3 model at {zip_path}")
    meta = read_artifact(zip_path, "consensus")
    network = trained_network(meta, network, "controller", zip_path, any_size=True)
    model = load_sb3_model(zip_path, meta, device)
    return SB3Controller(model, network, meta, horizon, name=f"sb3:{path}")
