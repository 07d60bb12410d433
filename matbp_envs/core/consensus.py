"""The batched consensus-game core: R independent runs of N agents, one slot at a time.

One slot k of the game (docs/theory.md §5.3), for every run at once:

1. the state is X_k (true plant states), the BS knows the ages tau_k;
2. **observe**: the BS schedules from the ages (``scheduler.scores(age, scheduler_rngs)`` ->
   :meth:`SchedulingModel.step <matbp_envs.core.scheduling.SchedulingModel.step>`, the one
   scheduling implementation of the suite); a delivered packet makes Z_k = X_k, otherwise
   Z_k = A Z_{k-1} + B U_{k-1}; the ages become tau_{k+1} (0 after a delivery);
3. **apply**: the controllers apply U_k (computed from the observation of slot k); each agent pays
   ||X_k - mu^N_k||^2_Q + ||U_k||^2_R, mu^N_k the mean of X_k over the N agents of its run; then
   X_{k+1} = A X_k + B U_k + W_k, W_k ~ N(0, C_W), and k -> k + 1.

The split into :meth:`ConsensusModel.observe` and :meth:`ConsensusModel.apply` serves both faces:
the PettingZoo env gets U_k from outside between the two calls, the harness calls
:meth:`ConsensusModel.step` (or :meth:`ConsensusModel.rollout`) with a controller inside.

Conventions (choices the paper leaves open):

- The decoder's estimate before any information, used as Z_0 when slot 0 delivers nothing, is
  the type's initial mean x0_mean (``z_prior="mean"``: the MMS estimate, so E[Z_k] = E[X_k] at
  every k), or 0 (``z_prior="zero"``: the paper's literal convention Z_{-1} = U_{-1} = 0).
- The age an agent sees next to Z_k is the age *after* slot k's delivery, tau_{k+1} (what
  ``SchedulingModel.step`` returns, and what the BS schedules from in slot k+1): 0 if Z_k = X_k,
  else the number of slots since the last delivery; w(tau_{k+1}) is the variance of X_k - Z_k.
- X and Z saturate at +-``STATE_BOUND`` = 1e100 per coordinate (as the AoI saturates at
  ``max_age``), so a destabilising policy meets large finite numbers, never inf or NaN. No
  stabilising controller comes near the bound.

Randomness and batching: run r draws only from its own three generators
(:func:`matbp_envs.core.streams.run_streams` of its seed: channel, scheduler, noise), and how much
it draws depends only on its own state. The channel and a reference scheduler read them through
block-drawn :class:`~matbp_envs.core.streams.RawStream` objects, exactly as
``matbp/Scheduling-v0`` and the scheduling harness do (same values whatever the block size); a
user scheduler gets the list of per-run generators. Process noise is drawn per run in blocks of
``NOISE_BLOCK`` slots (one call per run and block); initial states come first from the same noise
stream. All arithmetic is elementwise over agents, or a reduction over one run's agents, so R
runs batched equal the same runs one by one, bit for bit.

Speed: agents are ordered by type; per-agent coefficients (one entry per agent, built from the
types) turn every matrix product into a few elementwise array operations (n^2 for n x n), with no
Python loop over agents; for scalar types (n = m = 1) X and Z are updated in place.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from matbp_envs.core.backend import resolve_backend
from matbp_envs.core.scheduling import SchedulingModel, SlotOutcome, check_scores, distinct_generators
from matbp_envs.core.streams import RawStream, run_streams
from matbp_envs.model import (
    Network,
    check_choice,
    check_game_dims,
    check_int,
    check_real_array,
    check_seed,
    renamed_attribute,
    renamed_keyword,
)
from matbp_envs.model.numerics import psd_factor

__all__ = [
    "ConsensusModel",
    "ConsensusState",
    "ConsensusRuns",
    "Controller",
    "LinearFeedback",
    "STATE_BOUND",
    "NOISE_BLOCK",
    "with_initial_state",
]

STATE_BOUND = 1e100
NOISE_BLOCK = 32


def _kernels():
    """The compiled kernels, imported (and numba with them) only when the numba core runs."""
    from matbp_envs.core import kernels

    return kernels


class Controller(Protocol):
    """What :meth:`ConsensusModel.step` and :meth:`ConsensusModel.rollout` drive.

    ``control(z, age, k)`` maps the decoder estimates Z_k (R, N, n) and ages tau_{k+1} (R, N) of
    slot k to the controls U_k (R, N, m); ``reset(n_runs)`` starts an episode. The reference
    controllers of :mod:`matbp_envs.policies.controllers` implement it; a plain callable
    ``f(z, age, k)`` is accepted as well.
    """

    def reset(self, n_runs: int) -> None: ...

    def control(self, z: np.ndarray, age: np.ndarray, k: int) -> np.ndarray: ...


@dataclass(frozen=True)
class LinearFeedback:
    """A controller as data, so that a compiled rollout computes it itself.

    ``kind="linear"``: U_k = -(Z_k G_t + g_{k, t}) for an agent of type t, with the products of
    Z_k G_t summed in the order of the state's coordinates; ``gain`` (n_types, n, m) holds the
    G_t, ``offsets`` (slots, n_types, m) the g_{k, t}. ``kind="zero"``: U = 0.
    """

    kind: str
    gain: np.ndarray
    offsets: np.ndarray


# ----------------------------------------------------------------------------- parameters


def _per_type(name: str, value, n_types: int) -> list:
    """A scalar (applies to every type) or one entry per type."""
    if value is None:
        return [None] * n_types
    if not isinstance(value, (list, tuple)) and np.ndim(value) == 0:  # np.ndim fails on ragged lists
        return [value] * n_types
    seq = list(value)
    if len(seq) != n_types:
        raise ValueError(f"{name} must be a scalar or have one entry per type ({n_types}), got {len(seq)} entries")
    return seq


def with_initial_state(network: Network, x0_mean=None, x0_std=None, x0_cov=None) -> Network:
    """``network`` with the initial-state law of some types replaced.

    Args:
        x0_mean: a scalar (every type, every coordinate) or one entry per type (a scalar or a
            length-n vector; None keeps that type's ``x0_mean``).
        x0_std: standard deviation, as ``x0_mean``; the covariance becomes std^2 I.
        x0_cov: covariance, a scalar or one n x n matrix per type (give x0_std or x0_cov).
    """
    if x0_mean is None and x0_std is None and x0_cov is None:
        return network
    if x0_std is not None and x0_cov is not None:
        raise ValueError("give x0_std or x0_cov, not both")
    k = network.n_types
    means = _per_type("x0_mean", x0_mean, k)
    if x0_std is not None:
        stds = _per_type("x0_std", x0_std, k)
        covs = []
        for i, s in enumerate(stds):
            if s is None:
                covs.append(None)
                continue
            s = np.asarray(s, dtype=float)
            if not np.all(np.isfinite(s)) or np.any(s < 0):
                raise ValueError(f"x0_std must be finite and >= 0, got {s.tolist()} for type {i}")
            n = network.types[i].state_dim
            covs.append(np.diag(np.broadcast_to(s * s, (n,)).astype(float)))
    else:
        covs = _per_type("x0_cov", x0_cov, k)
    types = []
    for t, mean, cov in zip(network.types, means, covs):
        changes = {}
        if mean is not None:
            changes["x0_mean"] = mean
        if cov is not None:
            c = np.asarray(cov, dtype=float)
            changes["x0_cov"] = c * np.eye(t.state_dim) if c.ndim == 0 else c
        types.append(t.replace(**changes) if changes else t)
    return Network(
        types=tuple(types), counts=network.counts, capacity=network.capacity, erasure_prob=network.erasure_prob
    )


class _AgentMatrix:
    """A matrix per agent (built per type), applied as ``out[..., a] = sum_b M[a, b] V[..., b]``.

    Each entry becomes a Python float when it is the same for every agent, else an (N,) vector
    that broadcasts over the agent axis; entries zero for every agent are skipped.
    """

    def __init__(self, mats: Sequence[np.ndarray], counts: Sequence[int]):
        full = np.concatenate([np.broadcast_to(np.asarray(m, float), (c,) + np.shape(m)) for m, c in zip(mats, counts)])
        self.shape = full.shape[1:]
        self.terms: list[list[tuple[int, Any]]] = []
        for a in range(self.shape[0]):
            row = []
            for b in range(self.shape[1]):
                col = full[:, a, b]
                if np.all(col == 0.0):
                    continue
                row.append((b, float(col[0]) if np.all(col == col[0]) else np.ascontiguousarray(col)))
            self.terms.append(row)

    def apply(self, v: np.ndarray) -> np.ndarray:
        """M v for v of shape (..., N, q): a new array (..., N, p)."""
        out = np.zeros(v.shape[:-1] + (self.shape[0],))
        self.add_to(out, v)
        return out

    def add_to(self, out: np.ndarray, v: np.ndarray) -> None:
        """out += M v (out must not alias v)."""
        for a, row in enumerate(self.terms):
            oa = out[..., a]
            for b, c in row:
                oa += c * v[..., b]

    def quad(self, v: np.ndarray) -> np.ndarray:
        """v^T M v per agent, shape v.shape[:-1] (M symmetric)."""
        out = np.zeros(v.shape[:-1])
        for a, row in enumerate(self.terms):
            for b, c in row:
                out += c * (v[..., a] * v[..., b])
        return out


# ----------------------------------------------------------------------------- state


@dataclass(eq=False)
class ConsensusState:
    """Everything that evolves, for R runs (arrays over runs and agents; agents ordered by type).

    The model updates these arrays in place: copy them (or the state, :meth:`copy`) to keep them.
    """

    X: np.ndarray  # (R, N, n) true states X_k
    Z: np.ndarray  # (R, N, n) decoder estimates: Z_k once slot k is observed, else Z_{k-1}
    U_prev: np.ndarray  # (R, N, m) U_{k-1} (zeros before the first control)
    age: np.ndarray  # (R, N) int64 AoI: tau_k before slot k is observed, tau_{k+1} after
    k: int  # the current slot
    observed: bool  # slot k scheduled (observe done), control pending
    channel_rngs: list  # per run: erasures and tie-breaks (= Scheduling-v0's np_random)
    scheduler_rngs: list  # per run: the scheduler's own randomness
    noise_rngs: list  # per run: initial state, then process noise
    channel_stream: RawStream  # block-drawn raw bits of channel_rngs (what SchedulingModel.step eats)
    scheduler_stream: RawStream | None  # the same over scheduler_rngs, for reference schedulers
    noise: np.ndarray  # (R, NOISE_BLOCK, N, n) process noise W of the current block
    outcome: SlotOutcome | None = None  # scheduling outcome of the last observed slot
    seeds: tuple | None = None

    @property
    def n_runs(self) -> int:
        return self.X.shape[0]

    def copy(self) -> ConsensusState:
        """A deep copy (arrays and generators): stepping one does not move the other."""
        return copy.deepcopy(self)


@dataclass(frozen=True)
class ConsensusRuns:
    """Per-run results of :meth:`ConsensusModel.rollout`, averaged over the slots after burn-in."""

    seeds: tuple | None
    mean_cost: np.ndarray  # (R,) cost per agent and slot
    mean_cost_by_type: np.ndarray  # (R, n_types)
    attempts_per_slot: np.ndarray  # (R,)
    deliveries_per_slot: np.ndarray
    max_attempts: int
    horizon: int
    burn_in: int
    capacity: int | None = None  # the network's C
    enforces_capacity: bool = True  # False under the relaxed scheduler
    run_max_attempts: np.ndarray | None = None  # (R,) the most attempts in a slot, per run

    @property
    def feasible(self) -> bool:
        """C enforced and never exceeded (the relaxed scheduler's game is not)."""
        return self.enforces_capacity and (self.capacity is None or self.max_attempts <= self.capacity)


# ----------------------------------------------------------------------------- model


class _CallableScheduler:
    """Adapter: a plain callable ``f(age, rngs) -> scores`` as a scheduler object."""

    enforces_capacity = True

    def __init__(self, fn: Callable):
        self.fn = fn
        self.name = getattr(fn, "__name__", "custom")

    def reset(self, n_runs: int = 1) -> None:
        pass

    def scores(self, age, rngs):
        return self.fn(age, rngs)


def _run_seed(j: int, seed) -> int:
    return check_seed(f"seeds[{j}]", seed, allow_none=False)


def _type_slices(counts: Sequence[int]) -> list[slice]:
    """The agents of each type (agents are ordered by type)."""
    slices = []
    start = 0
    for c in counts:
        slices.append(slice(start, start + c))
        start += c
    return slices


def _scheduler_for(scheduler: Any, network: Network, max_age: int):
    """``scheduler`` as an object with ``scores(age, rngs)``, checked against N and the AoI cap."""
    if not hasattr(scheduler, "scores"):
        if isinstance(scheduler, str) or not callable(scheduler):
            raise TypeError(
                "scheduler must be an object with scores(age, rngs) or a callable "
                f"f(age, rngs) (names resolve with matbp_envs.policies.make_scheduler); "
                f"got {scheduler!r}"
            )
        scheduler = _CallableScheduler(scheduler)
    built_for = getattr(getattr(scheduler, "network", None), "n_agents", network.n_agents)
    if built_for != network.n_agents:
        raise ValueError(
            f"the scheduler was built for N = {scheduler.network.n_agents} agents, the game has N = {network.n_agents}"
        )
    if getattr(scheduler, "max_age", max_age) < max_age:
        raise ValueError(
            f"the scheduler was built for max_age = {scheduler.max_age}, below the "
            f"game's AoI cap {max_age}: build it with max_age="
            f"{max_age} or give the game max_age={scheduler.max_age}"
        )
    return scheduler


def _with_capacity_rule(scheduling: SchedulingModel, scheduler, enforce_capacity: bool | None) -> SchedulingModel:
    """The scheduling model under ``enforce_capacity``, by default the scheduler's own rule."""
    if enforce_capacity is None:
        enforce_capacity = bool(getattr(scheduler, "enforces_capacity", True))
    if enforce_capacity:
        return scheduling
    return SchedulingModel(scheduling.network, max_age=scheduling.max_age, enforce_capacity=False, core=scheduling.core)


class ConsensusModel:
    """Precomputed per-agent arrays of one game and the batched slot.

    Args:
        network: the :class:`~matbp_envs.model.Network`; every type must share n and m.
        scheduler: an object with ``scores(age, rngs) -> (R, N) float32`` (and optionally
            ``reset(n_runs)``), such as a reference scheduler of :mod:`matbp_envs.policies`
            (``make_scheduler(name, network, max_age)``), or a callable ``f(age, rngs)``. Scores
            are checked (shape, finite) and clipped to [-1, 1], as ``matbp/Scheduling-v0`` does
            with actions, unless the scheduler declares ``raw_stream_scores = True``: then it is
            given the block-drawn :class:`~matbp_envs.core.streams.RawStream` of the scheduler
            streams and its scores are used as they are (the reference schedulers).
        x0_mean, x0_std, x0_cov: overrides of the types' initial-state law
            (:func:`with_initial_state`); the model's ``network`` carries the result.
        max_age: the AoI cap (default as the scheduling env chooses it).
        enforce_capacity: default: unless the scheduler says otherwise (``relaxed``).
        z_prior: ``"mean"`` (default) or ``"zero"``: the decoder's estimate before any packet.
        core: ``"numba"`` (compiled slots), ``"numpy"`` (the readable reference: the same
            bits) or None: numba if installed (:func:`~matbp_envs.core.backend.default_backend`);
            ``backend=`` is its old name.
    """

    backend = renamed_attribute("backend", "core")

    @renamed_keyword("backend", "core")
    def __init__(
        self,
        network: Network,
        scheduler: Any,
        *,
        x0_mean=None,
        x0_std=None,
        x0_cov=None,
        max_age: int | None = None,
        enforce_capacity: bool | None = None,
        z_prior: str = "mean",
        core: str | None = None,
    ):
        self.core = resolve_backend(core)
        network = with_initial_state(network, x0_mean=x0_mean, x0_std=x0_std, x0_cov=x0_cov)
        self.n, self.m = check_game_dims(network)
        self.network = network
        self.z_prior = check_choice("z_prior", z_prior, ("mean", "zero"))
        self.n_agents = network.n_agents
        self.type_index = network.type_index
        self.type_slices = _type_slices(network.counts)
        scheduling = SchedulingModel(network, max_age=max_age, core=self.core)
        self.scheduler = _scheduler_for(scheduler, network, scheduling.max_age)
        self._trusted_scores = bool(getattr(self.scheduler, "raw_stream_scores", False))
        self.scheduling = _with_capacity_rule(scheduling, self.scheduler, enforce_capacity)
        self.max_age = self.scheduling.max_age
        self._build_agent_coefficients(network)
        self._scratch: dict = {}

    def _build_agent_coefficients(self, network: Network) -> None:
        """A, B, Q, R, sqrt(C_W), sqrt(x0_cov) and x0_mean per agent; floats for scalar types."""
        counts, types = network.counts, network.types
        self.A = _AgentMatrix([t.A for t in types], counts)
        self.B = _AgentMatrix([t.B for t in types], counts)
        self.Q = _AgentMatrix([t.Q for t in types], counts)
        self.R = _AgentMatrix([t.R for t in types], counts)
        self.noise_sqrt = _AgentMatrix([psd_factor(t.C_W) for t in types], counts)
        self.x0_sqrt = _AgentMatrix([psd_factor(t.x0_cov) for t in types], counts)
        self.x0_mean = np.concatenate([np.broadcast_to(t.x0_mean, (c, self.n)) for t, c in zip(types, counts)])
        self._scalar = self.n == 1 and self.m == 1
        if self._scalar:  # coefficient vectors (or floats) of the scalar fast path
            self._a = self._coef(self.A)
            self._b = self._coef(self.B)
            self._q = self._coef(self.Q)
            self._r = self._coef(self.R)
            self._sd = self._coef(self.noise_sqrt)
        self._dense = {
            "A": _dense(self.A, self.n_agents),
            "B": _dense(self.B, self.n_agents),
            "Q": _dense(self.Q, self.n_agents),
            "R": _dense(self.R, self.n_agents),
            "terms_A": _term_mask(self.A),
            "terms_B": _term_mask(self.B),
            "terms_Q": _term_mask(self.Q),
            "terms_R": _term_mask(self.R),
            "W": _dense(self.noise_sqrt, self.n_agents),
            "terms_W": _term_mask(self.noise_sqrt),
            "scalar": self._scalar,
            "use_B": not self._scalar or not (isinstance(self._b, float) and self._b == 0.0),
        }

    @staticmethod
    def _coef(mat: _AgentMatrix):
        return mat.terms[0][0][1] if mat.terms[0] else 0.0

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_scratch"] = {}
        return state

    def _buffer(self, name: str, shape: tuple) -> np.ndarray:
        """A scratch array (never part of a state; overwritten by the next call)."""
        buf = self._scratch.get(name)
        if buf is None or buf.shape != shape:
            buf = self._scratch[name] = np.empty(shape)
        return buf

    # -- episode start --------------------------------------------------------------------

    def reset(self, seeds: Sequence[int] | None = None, *, streams: Sequence[tuple] | None = None) -> ConsensusState:
        """A new state at slot 0: one run per seed (or per (channel, scheduler, noise) triple).

        X_0 ~ N(x0_mean, x0_cov) per agent from the run's noise stream; ages 0; Z holds the
        decoder's prior; the scheduler is reset for R runs.
        """
        if (seeds is None) == (streams is None):
            raise ValueError("give seeds or streams (one entry per run)")
        if seeds is not None:
            flat = np.asarray(seeds, dtype=object).reshape(-1)  # Python ints of any size stay exact
            seeds = tuple(_run_seed(j, s) for j, s in enumerate(flat))
            streams = [run_streams(s) for s in seeds]
        streams = [tuple(s) for s in streams]
        if not streams or any(len(s) != 3 for s in streams):
            raise ValueError("need at least one run; streams are (channel, scheduler, noise) triples")
        r, N, n, m = len(streams), self.n_agents, self.n, self.m
        channel = [s[0] for s in streams]
        sched = [s[1] for s in streams]
        noise = [s[2] for s in streams]
        z0 = np.empty((r, N, n))
        for i, rng in enumerate(noise):
            rng.standard_normal(out=z0[i])
        X = self.x0_sqrt.apply(z0)
        X += self.x0_mean
        Z = np.broadcast_to(self.x0_mean, (r, N, n)).copy() if self.z_prior == "mean" else np.zeros((r, N, n))
        if hasattr(self.scheduler, "reset"):
            self.scheduler.reset(r)
        return ConsensusState(
            X=X,
            Z=Z,
            U_prev=np.zeros((r, N, m)),
            age=self.scheduling.initial_age(r),
            k=0,
            observed=False,
            channel_rngs=channel,
            scheduler_rngs=sched,
            noise_rngs=noise,
            channel_stream=self.scheduling.channel_stream(channel),
            scheduler_stream=RawStream(sched, N) if self._trusted_scores else None,
            noise=np.empty((r, NOISE_BLOCK, N, n)),
            seeds=seeds,
        )

    # -- the slot -------------------------------------------------------------------------

    def scores(self, state: ConsensusState) -> np.ndarray:
        """The scheduler's priority scores for slot k (float32 (R, N), checked for non-reference)."""
        if self._trusted_scores:
            return self.scheduler.scores(state.age, state.scheduler_stream)
        return check_scores(self.scheduler.scores(state.age, state.scheduler_rngs), state.age.shape, "scheduler scores")

    def observe(self, state: ConsensusState, scores: np.ndarray | None = None) -> SlotOutcome:
        """Slot k's scheduling and decoding: ages -> schedule -> Z_k; ages become tau_{k+1}.

        ``scores`` (float32 (R, N) in [-1, 1]) overrides the scheduler (an external BS policy).
        """
        if state.observed:
            raise RuntimeError(f"slot {state.k} is already observed: apply a control first")
        if scores is None:
            scores = self.scores(state)
        next_age, out = self.scheduling.step(state.age, scores, state.channel_stream, with_cost=False)
        if self.core == "numba":
            _kernels().consensus_observe(
                state.Z, state.X, state.U_prev, out.delivered, self._dense, state.k > 0, STATE_BOUND
            )
            state.age = next_age
            state.outcome = out
            state.observed = True
            return out
        Z = state.Z
        if state.k > 0:  # Z_k = A Z_{k-1} + B U_{k-1}; at k = 0, Z holds the prior
            if self._scalar:
                z, u = Z[..., 0], state.U_prev[..., 0]
                z *= self._a
                if not (isinstance(self._b, float) and self._b == 0.0):
                    tmp = self._buffer("tmp", z.shape)
                    np.multiply(u, self._b, out=tmp)
                    z += tmp
            else:
                Z = self.A.apply(Z)
                self.B.add_to(Z, state.U_prev)
            _saturate(Z)
        idx = np.flatnonzero(out.delivered)
        if idx.size:
            zf = Z.reshape(-1, self.n)
            zf[idx] = state.X.reshape(-1, self.n)[idx]
        state.Z = Z
        state.age = next_age
        state.outcome = out
        state.observed = True
        return out

    def check_control(self, state: ConsensusState, U) -> np.ndarray:
        """U as a float64 (R, N, m) array; ValueError for a wrong shape or NaN/inf, TypeError
        for values that are not real numbers."""
        return check_real_array("U", U, (state.n_runs, self.n_agents, self.m)).astype(np.float64, copy=False)

    def apply(self, state: ConsensusState, U, check: bool = True) -> np.ndarray:
        """Apply U_k: returns each agent's slot cost (R, N); X -> X_{k+1}, k -> k + 1."""
        if not state.observed:
            raise RuntimeError(f"slot {state.k} is not observed yet: call observe first")
        U = self.check_control(state, U) if check else np.asarray(U, dtype=np.float64)
        slot = state.k % NOISE_BLOCK
        if slot == 0:
            self._draw_noise(state)
        X = state.X
        if self.core == "numba":
            cost = _kernels().consensus_apply(X, U, state.noise[:, slot], self._dense, STATE_BOUND)
            np.copyto(state.U_prev, U)
            state.k += 1
            state.observed = False
            return cost
        if self._scalar:
            x, u = X[..., 0], U[..., 0]
            cost = np.subtract(x, x.mean(axis=1, keepdims=True))
            np.square(cost, out=cost)
            if not isinstance(self._q, float) or self._q != 1.0:
                cost *= self._q
            tmp = self._buffer("tmp", x.shape)
            np.square(u, out=tmp)
            tmp *= self._r
            cost += tmp
            x *= self._a
            np.multiply(u, self._b, out=tmp)
            x += tmp
            x += state.noise[:, slot, :, 0]
        else:
            d = X - X.mean(axis=1, keepdims=True)
            cost = self.Q.quad(d)
            cost += self.R.quad(U)
            X = self.A.apply(X)
            self.B.add_to(X, U)
            X += state.noise[:, slot]
        _saturate(X)
        state.X = X
        np.copyto(state.U_prev, U)
        state.k += 1
        state.observed = False
        return cost

    def _draw_noise(self, state: ConsensusState) -> None:
        buf = state.noise
        if self.core == "numba":
            _kernels().fill_standard_normal(state.noise_rngs, buf)
        else:
            for i, rng in enumerate(state.noise_rngs):
                rng.standard_normal(out=buf[i])
        if self._scalar:
            if not (isinstance(self._sd, float) and self._sd == 1.0):
                buf[..., 0] *= self._sd
        else:
            state.noise = self.noise_sqrt.apply(buf)

    def step(self, state: ConsensusState, controller: Controller | Callable) -> tuple[np.ndarray, SlotOutcome]:
        """One whole slot with the controller inside: observe, U = control(Z, age, k), apply."""
        out = self.observe(state)
        control = getattr(controller, "control", controller)
        cost = self.apply(state, control(state.Z, state.age, state.k))
        return cost, out

    def rollout(
        self,
        controller: Controller | Callable,
        horizon: int,
        seeds: Sequence[int] | None = None,
        *,
        streams: Sequence[tuple] | None = None,
        burn_in: int = 0,
    ) -> ConsensusRuns:
        """Run ``burn_in + horizon`` slots for every run; statistics streamed (no (R, N, T) arrays)."""
        horizon, burn_in = check_int("horizon", horizon, 1), check_int("burn_in", burn_in, 0)
        state = self.reset(seeds, streams=streams)
        if hasattr(controller, "reset"):
            controller.reset(state.n_runs)
        fused = self._fused_rollout(state, controller, horizon, burn_in)
        if fused is not None:
            return fused
        control = getattr(controller, "control", controller)
        r = state.n_runs
        by_type = np.zeros((r, self.network.n_types))
        attempts = np.zeros(r)
        deliveries = np.zeros(r)
        max_attempts = np.zeros(r, dtype=np.int64)
        for k in range(burn_in + horizon):
            out = self.observe(state)
            cost = self.apply(state, control(state.Z, state.age, k))
            if k >= burn_in:
                for t, sl in enumerate(self.type_slices):
                    by_type[:, t] += cost[:, sl].sum(axis=1)
                attempts += out.attempts
                deliveries += out.deliveries
            np.maximum(max_attempts, out.attempts, out=max_attempts)
        return self._runs(state, by_type, attempts, deliveries, max_attempts, horizon, burn_in)

    def _fused_rollout(self, state, controller, horizon, burn_in) -> ConsensusRuns | None:
        """The whole rollout in one compiled call, when the numba core runs a reference
        scheduler and a controller that describe themselves as data; else None."""
        if self.core != "numba" or not self._trusted_scores:
            return None
        rule = getattr(self.scheduler, "score_rule", lambda: None)()
        feedback = getattr(controller, "linear_feedback", lambda n: None)(burn_in + horizon)
        if rule is None or feedback is None:
            return None
        if not distinct_generators(state.channel_rngs, state.scheduler_rngs, state.noise_rngs):
            return None  # runs that share a generator draw in the slot-by-slot order
        sch = self.scheduling
        by_type, attempts, deliveries, max_attempts = _kernels().game_rollout(
            rule,
            feedback,
            state,
            sch.capacity,
            sch.age_bits,
            sch.erasure_cuts,
            sch.max_age,
            self._dense,
            self.type_index,
            np.concatenate(([0], np.cumsum(self.network.counts))),
            burn_in,
            horizon,
            STATE_BOUND,
        )
        return self._runs(state, by_type, attempts, deliveries, max_attempts, horizon, burn_in)

    def _runs(self, state, by_type, attempts, deliveries, max_attempts, horizon, burn_in) -> ConsensusRuns:
        counts = np.maximum(np.asarray(self.network.counts, dtype=float), 1.0)
        return ConsensusRuns(
            seeds=state.seeds,
            mean_cost=by_type.sum(axis=1) / (self.n_agents * horizon),
            mean_cost_by_type=by_type / (counts * horizon),
            attempts_per_slot=attempts / horizon,
            deliveries_per_slot=deliveries / horizon,
            max_attempts=int(max_attempts.max()),
            horizon=int(horizon),
            burn_in=int(burn_in),
            capacity=self.network.capacity,
            enforces_capacity=self.scheduling.enforce_capacity,
            run_max_attempts=max_attempts,
        )


def _dense(mat: _AgentMatrix, n_agents: int) -> np.ndarray:
    """The per-agent matrices (N, p, q) of an _AgentMatrix (zero where it has no term)."""
    out = np.zeros((n_agents,) + mat.shape)
    for a, row in enumerate(mat.terms):
        for b, c in row:
            out[:, a, b] = c
    return out


def _term_mask(mat: _AgentMatrix) -> np.ndarray:
    """Which entries the reference multiplies (those not zero for every agent)."""
    mask = np.zeros(mat.shape, dtype=np.bool_)
    for a, row in enumerate(mat.terms):
        for b, _ in row:
            mask[a, b] = True
    return mask


def _saturate(a: np.ndarray) -> None:
    """Clip to +-STATE_BOUND in place, only when needed (a max/min check is cheaper than a clip)."""
    if a.max() > STATE_BOUND or a.min() < -STATE_BOUND:
        np.clip(a, -STATE_BOUND, STATE_BOUND, out=a)
