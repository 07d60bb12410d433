"""Controllers of the consensus game: batched maps from decoder estimates to controls.

Interface: :class:`~matbp_envs.core.consensus.Controller`, what the batched consensus core, the
PettingZoo env and the harness drive (re-exported here)::

    def reset(self, n_runs: int) -> None
    def control(self, z, age, k) -> U
        # z: (R, N, n) decoder estimates Z_k after slot k's delivery; age: (R, N) int AoI;
        # k: slot index; returns U_k, shape (R, N, m)

Agents are ordered by type (as in :class:`~matbp_envs.model.Network`). Every controller here is a
:class:`DecentralisedController`: agent i's U_k depends only on its own Z_k, its type and k, which
is exactly what an RL agent of ``consensus_v0`` observes; each also has a ``name``.

| name   | control                                                        |
|--------|----------------------------------------------------------------|
| `mfe`  | U_k = -K_1 Z_k - K_2 g_{k+1} (the MFE policy, the paper's MFE policy)  |
| `zero` | U_k = 0 (the obvious baseline)                                 |
| `sb3:PATH` | a trained stable-baselines3 controller (``PATH.zip`` + ``PATH.json``) |

``sb3:PATH`` loads through :data:`SB3_CONTROLLER_LOADER`
(:func:`matbp_envs.integrations.sb3_controller.load_sb3_controller`, imported when called).

The MFE controller stores its open-loop term K_2 g_{k+1} for every slot of its horizon, so
``make_controller("mfe", network, horizon)`` refuses, with a ``ValueError`` before any work, a
horizon with (horizon + 1) x n_types x n above :data:`MFE_MAX_VALUES` = 4,000,000 values
(1,333,332 slots for the paper's three scalar types); tighter averages come from more runs.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from matbp_envs.core.consensus import Controller, LinearFeedback
from matbp_envs.model import Network, check_int
from matbp_envs.policies.entry_points import load_entry_point, sb3_path
from matbp_envs.theory.mfe import MeanFieldEquilibrium, check_game_dims, mean_field_equilibrium

__all__ = [
    "Controller",
    "DecentralisedController",
    "MFEController",
    "ZeroController",
    "CONTROLLERS",
    "SB3_CONTROLLER_LOADER",
    "MFE_MAX_VALUES",
    "check_mfe_horizon",
    "make_controller",
]

SB3_CONTROLLER_LOADER = "matbp_envs.integrations.sb3_controller:load_sb3_controller"

# The MFE's trajectories are stored for every slot: (horizon + 1) x n_types x n values, about ten
# float64 arrays of that size at the solve's peak. The cap keeps the solve within a few hundred MB.
MFE_MAX_VALUES = 4_000_000


class DecentralisedController(Controller):
    """Base of the controllers here: agent i's U_k from its own Z_k, its type and k.

    Implements :class:`~matbp_envs.core.consensus.Controller` for a batch of R runs of N agents
    of ``network``; :meth:`act_one` gives one agent's control.
    """

    name = ""

    def __init__(self, network: Network):
        if not isinstance(network, Network):
            raise TypeError(f"network must be a Network, got {network!r}")
        self.network = network
        self.state_dim, self.control_dim = check_game_dims(network)
        self.type_index = network.type_index
        bounds = np.concatenate(([0], np.cumsum(network.counts)))
        self._slices = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]

    def reset(self, n_runs: int) -> None:
        """Start of an episode; the controllers here are stateless."""

    def control(self, z: np.ndarray, age: np.ndarray, k: int) -> np.ndarray:
        raise NotImplementedError

    def act_one(self, z_agent, type_index: int, k: int) -> np.ndarray:
        """U (m,) for one agent of type ``type_index`` with estimate ``z_agent`` (n,) at slot k."""
        z_agent = np.asarray(z_agent, dtype=float).reshape(-1)
        if z_agent.shape != (self.state_dim,):
            raise ValueError(f"z_agent must have shape ({self.state_dim},), got {np.shape(z_agent)}")
        if not (0 <= int(type_index) < self.network.n_types):
            raise ValueError(f"type_index must be in [0, {self.network.n_types}), got {type_index}")
        return self._control_type(z_agent[None, None, :], int(type_index), k)[0, 0]

    def _control_type(self, z: np.ndarray, t: int, k: int) -> np.ndarray:
        raise NotImplementedError

    def _check(self, z: np.ndarray, age: np.ndarray | None, k) -> tuple[np.ndarray, int]:
        z = np.asarray(z, dtype=float)
        N = self.network.n_agents
        if z.ndim != 3 or z.shape[1:] != (N, self.state_dim):
            raise ValueError(f"z must have shape (R, {N}, {self.state_dim}), got {z.shape}")
        if age is not None and np.shape(age) != z.shape[:2]:
            raise ValueError(f"age must have shape {z.shape[:2]}, got {np.shape(age)}")
        return z, check_int("k", k, 0)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.network.describe()})"


class MFEController(DecentralisedController):
    """The MFE policy U_k = -K_1(phi) Z_k - K_2(phi) g^phi_{k+1}, batched per type.

    Args:
        network: the game (agents ordered by type; its types must be the equilibrium's).
        equilibrium: a :class:`~matbp_envs.theory.mfe.MeanFieldEquilibrium` of these types; it covers
            slots k = 0..equilibrium.horizon.
    """

    name = "mfe"

    def __init__(self, network: Network, equilibrium: MeanFieldEquilibrium):
        super().__init__(network)
        if not isinstance(equilibrium, MeanFieldEquilibrium):
            raise TypeError(f"equilibrium must be a MeanFieldEquilibrium, got {equilibrium!r}")
        if len(equilibrium.types) != network.n_types or any(
            a is not b and not _same_type(a, b) for a, b in zip(equilibrium.types, network.types)
        ):
            raise ValueError("the equilibrium was solved for other types than the network's")
        self.equilibrium = equilibrium
        self.horizon = equilibrium.horizon
        self._K1T = [g.K_1.T.copy() for g in equilibrium.gains]  # (n, m) per type
        self._offsets = np.ascontiguousarray(equilibrium.offsets)  # (T+1, n_types, m)

    def control(self, z, age, k):
        z, k = self._check(z, age, k)
        self._check_k(k)
        U = np.empty(z.shape[:2] + (self.control_dim,))
        for t, sl in enumerate(self._slices):
            if sl.start == sl.stop:
                continue
            _feedback(z[:, sl, :], self._K1T[t], U[:, sl, :])
            U[:, sl, :] += self._offsets[k, t]
        np.negative(U, out=U)
        return U

    def _control_type(self, z, t, k):
        self._check_k(k)
        U = np.empty(z.shape[:-1] + (self.control_dim,))
        _feedback(z, self._K1T[t], U)
        return -(U + self._offsets[k, t])

    def linear_feedback(self, n_slots: int) -> LinearFeedback | None:
        """The policy as data for the compiled rollout over slots 0..n_slots-1 (the same bits
        as :meth:`control`); None for a subclass that changes ``control``."""
        if type(self).control is not MFEController.control:
            return None
        self._check_k(n_slots - 1)
        return LinearFeedback("linear", np.stack(self._K1T), self._offsets)

    def _check_k(self, k):
        if not (0 <= k <= self.horizon):
            raise ValueError(
                f"slot k = {k} is beyond the equilibrium's horizon {self.horizon} (solve the MFE with a longer horizon)"
            )


class ZeroController(DecentralisedController):
    """U = 0 for every agent."""

    name = "zero"

    def control(self, z, age, k):
        z, k = self._check(z, age, k)
        return np.zeros(z.shape[:2] + (self.control_dim,))

    def _control_type(self, z, t, k):
        return np.zeros(z.shape[:2] + (self.control_dim,))

    def linear_feedback(self, n_slots: int) -> LinearFeedback | None:
        if type(self).control is not ZeroController.control:
            return None
        shape = (self.network.n_types, self.state_dim, self.control_dim)
        return LinearFeedback("zero", np.zeros(shape), np.zeros((1,) + shape[::2]))


def _feedback(z: np.ndarray, gain: np.ndarray, out: np.ndarray) -> None:
    """out = z @ gain as explicit products summed in order (a BLAS product may fuse them
    differently), so that the compiled rollout gives the same bits."""
    for j in range(gain.shape[1]):
        u = out[..., j]
        np.multiply(z[..., 0], gain[0, j], out=u)
        for p in range(1, gain.shape[0]):
            u += z[..., p] * gain[p, j]


def _same_type(a, b) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("A", "B", "C_W", "Q", "R", "x0_mean", "x0_cov"))


def check_mfe_horizon(network: Network, horizon) -> int:
    """``horizon`` if the MFE over slots 0..horizon fits :data:`MFE_MAX_VALUES`, else a ValueError
    that gives the longest horizon this network allows."""
    horizon = check_int("horizon", horizon, 1)
    n, _ = check_game_dims(network)
    per_slot = network.n_types * n
    if (horizon + 1) * per_slot > MFE_MAX_VALUES:
        raise ValueError(
            f"horizon = {horizon} slots (burn-in included) is too long for the MFE controller: it "
            f"precomputes its open-loop term for every slot, {per_slot} values per slot "
            f"({network.n_types} types x n = {n}), at most {MFE_MAX_VALUES:,} values in all, so at "
            f"most {MFE_MAX_VALUES // per_slot - 1} slots for this network; average over more runs "
            "(seeds) instead of one longer run"
        )
    return horizon


def _make_mfe(network: Network, horizon: int, equilibrium: MeanFieldEquilibrium | None = None, **kw) -> MFEController:
    if equilibrium is None:
        equilibrium = mean_field_equilibrium(network, check_mfe_horizon(network, horizon), **kw)
    elif kw:
        raise ValueError(f"give an equilibrium or solver options, not both (got {sorted(kw)})")
    elif equilibrium.horizon < horizon:
        raise ValueError(f"the equilibrium covers {equilibrium.horizon} slots, {horizon} needed")
    return MFEController(network, equilibrium)


def _make_zero(network: Network, horizon: int, **kw) -> ZeroController:
    if kw:
        raise ValueError(f"the zero controller takes no options, got {sorted(kw)}")
    return ZeroController(network)


CONTROLLERS: dict[str, Callable[..., Controller]] = {"mfe": _make_mfe, "zero": _make_zero}


def make_controller(name: str, network: Network, horizon: int, **kw) -> Controller:
    """Build a controller by name ("mfe", "zero", "sb3:PATH") for ``network`` over slots 0..horizon.

    For "mfe", ``kw`` goes to :func:`~matbp_envs.theory.mfe.mean_field_equilibrium` (tol, method,
    weights, tail), or pass ``equilibrium=`` to reuse a solved one; the solve stores every slot,
    so (horizon + 1) x n_types x n may not exceed :data:`MFE_MAX_VALUES` (ValueError otherwise,
    before any work). By default the MF trajectory
    uses the network's own shares P(phi) = counts / N. For "sb3:PATH", ``kw`` goes to the loader
    (``device``); ``horizon`` is the episode length whose k / horizon the policy sees.
    """
    if not isinstance(name, str):
        raise TypeError(f"name must be a controller name (str), got {name!r}")
    path = sb3_path(name)
    if path is not None:
        return load_entry_point(SB3_CONTROLLER_LOADER)(path, network, horizon, **kw)
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {sorted(CONTROLLERS)} or sb3:PATH")
    return CONTROLLERS[name](network, horizon, **kw)
