"""The frozen spec of each problem: every setting of an env, checked once, with its spaces and JSON.

A spec is to an env what gymnax's ``EnvParams`` is: an immutable value that the single env, the
vector env, the evaluation harness, the trained models' sidecars and the CLI all take, so that a
setting is validated and resolved in one place (the AoI cap ``max_age`` included) and travels as
one object. Each env keeps its keyword constructor as a thin front (``SchedulingSpec.from_kwargs``).

| spec               | env                                         | what it fixes                        |
|--------------------|---------------------------------------------|--------------------------------------|
| `SchedulingSpec`   | `matbp/Scheduling-v0`, `SchedulingVectorEnv` | network, horizon, max_age, core      |
| `ConsensusSpec`    | `consensus_v0`, `ConsensusVectorEnv`         | the above, scheduler, bounds, z_prior |

``spec.to_dict()`` is plain JSON (``to_json``/``from_json`` round-trip it); the network part is
:func:`~matbp_envs.model.network_json.network_to_dict`. ``core`` (which simulation core runs) changes no
result and is left out of the JSON when not set.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from matbp_envs.core.backend import BACKENDS
from matbp_envs.core.consensus import ConsensusModel, with_initial_state
from matbp_envs.core.observations import ConsensusObservation, SchedulingObservation
from matbp_envs.core.scheduling import SchedulingModel, aoi_cap
from matbp_envs.model import Network, check_choice, check_game_dims, check_int, check_real, resolve_network
from matbp_envs.model.network_json import network_from_dict, network_to_dict
from matbp_envs.policies.schedulers import as_scheduler

__all__ = ["ProblemSpec", "SchedulingSpec", "ConsensusSpec", "NETWORK_ARGUMENTS", "U_MAX", "Z_MAX", "spec_from_dict"]

# the arguments of make_network that the envs' keyword fronts take besides network=
NETWORK_ARGUMENTS = ("n_agents", "capacity", "capacity_ratio", "erasure_prob", "agent_types", "preset", "counts")
U_MAX = 1e4  # default action bound of the game
Z_MAX = 1e5  # default observation bound of Z (Z is clipped to it in the observation)
HORIZON = 500  # default slots per episode, both problems (the paper's T)


def _check_bound(name: str, value) -> float:
    v = check_real(name, value)
    with np.errstate(over="ignore"):  # beyond float32: inf, refused below
        v = float(np.float32(v))  # representable in float32, so clipped float32 values stay inside
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive finite float32 number, got {value!r}")
    return v


def _set(spec, name: str, value) -> None:
    object.__setattr__(spec, name, value)  # a frozen dataclass normalising its own fields


@dataclass(frozen=True, eq=False)
class ProblemSpec:
    """What both problems fix: who is served (``network``), for how long and with which AoI cap.

    Args:
        network: the agents, their types, C and p (:func:`~matbp_envs.model.make_network`).
        horizon: slots per episode (truncation), an integer >= 1.
        max_age: the AoI cap; None resolves, once, to the largest tau <= 1000 with c(tau) <= 1e100
            for every type, and the spec then holds that number.
        core: the simulation core, ``"numba"`` or ``"numpy"`` (the same bits); None: numba if it works.
    """

    PROBLEM: ClassVar[str] = ""
    INITIAL_STATE: ClassVar[tuple[str, ...]] = ()  # keywords of from_kwargs that set the network's x0
    network: Network
    horizon: int = HORIZON
    max_age: int | None = None
    core: str | None = None

    def __post_init__(self):
        if not isinstance(self.network, Network):
            raise TypeError(f"network must be a Network (see make_network), got {self.network!r}")
        _set(self, "horizon", check_int("horizon", self.horizon, 1))
        _set(self, "max_age", aoi_cap(self.network, self.max_age))
        check_choice("core", self.core, (None, *BACKENDS))

    @classmethod
    def from_kwargs(cls, *, network: Network | None = None, **kwargs):
        """The spec of an env's keyword arguments: ``network`` or the arguments of
        :data:`NETWORK_ARGUMENTS`, and the spec's other fields."""
        given = {k: kwargs.pop(k) for k in NETWORK_ARGUMENTS if k in kwargs}
        return cls(resolve_network(network, **given), **cls._settings(kwargs))

    @classmethod
    def of(cls, problem_spec=None, **kwargs):
        """The spec an env's keyword front was given: ``problem_spec`` as it is (every other
        argument then left out or at its default), or :meth:`from_kwargs` of the arguments given
        (None counts as not given)."""
        defaults = {f.name: f.default for f in dataclasses.fields(cls)}
        given = {k: v for k, v in kwargs.items() if v is not None}
        if problem_spec is None:
            return cls.from_kwargs(**given)
        if not isinstance(problem_spec, cls):  # a variant of the problem is a subclass of its spec
            raise TypeError(f"problem_spec must be a {cls.__name__}, got {problem_spec!r}")
        extra = [k for k, v in given.items() if not (isinstance(v, (str, int, float)) and v == defaults.get(k))]
        if extra:
            raise ValueError(
                f"problem_spec= already fixes every setting of the problem; give either problem_spec "
                f"or the arguments, got also {', '.join(f'{k}={given[k]!r}' for k in extra)}"
            )
        return problem_spec

    @classmethod
    def setting_names(cls) -> tuple[str, ...]:
        """The fields but ``network``: what a spec fixes besides who is served."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.name != "network")

    @classmethod
    def keywords(cls, arguments: dict) -> dict:
        """The entries of ``arguments`` (an env constructor's ``locals()``) that :meth:`of` takes."""
        names = {*NETWORK_ARGUMENTS, "network", *cls.setting_names(), *cls.INITIAL_STATE}
        return {k: v for k, v in arguments.items() if k in names}

    @classmethod
    def _settings(cls, kwargs: dict) -> dict:
        fields = set(cls.setting_names())
        unknown = sorted(set(kwargs) - fields)
        if unknown:
            raise TypeError(
                f"{cls.__name__} got unexpected argument(s) {', '.join(unknown)}; it takes "
                f"{', '.join(NETWORK_ARGUMENTS)}, network and {', '.join(sorted(fields))}"
            )
        return kwargs

    @property
    def default_max_age(self) -> bool:
        """Whether ``max_age`` is the network's default cap (a results store keys it as None)."""
        return self.max_age == aoi_cap(self.network)

    def __eq__(self, other) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        mine, theirs = (
            [network_to_dict(x.network)] + [getattr(x, name) for name in x.setting_names()] for x in (self, other)
        )
        return mine == theirs

    def __hash__(self) -> int:
        return hash((type(self), self.network.n_agents, self.horizon, self.max_age))

    def replace(self, **changes):
        """A copy with ``changes`` (checked again)."""
        return dataclasses.replace(self, **changes)

    # -- JSON ---------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON: ``problem``, ``network`` (:func:`network_to_dict`) and the other fields."""
        out = {"problem": self.PROBLEM, "network": network_to_dict(self.network)}
        for name in self.setting_names():
            value = getattr(self, name)
            if not (name == "core" and value is None):
                out[name] = value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        """The spec of :meth:`to_dict` (a ``problem`` key, if any, must be this one's)."""
        if not isinstance(data, dict):
            raise TypeError(f"a {cls.__name__} is read from a dict, got {type(data).__name__}")
        data = dict(data)
        problem = data.pop("problem", cls.PROBLEM)
        if problem != cls.PROBLEM:
            raise ValueError(f"problem is {problem!r}; a {cls.__name__} has problem {cls.PROBLEM!r}")
        if "network" not in data:
            raise ValueError(f"a {cls.__name__} needs a network, got the keys {sorted(data)}")
        return cls(network_from_dict(data.pop("network")), **cls._settings(data))

    def to_json(self, **dumps) -> str:
        return json.dumps(self.to_dict(), allow_nan=False, **dumps)

    @classmethod
    def from_json(cls, text: str):
        return cls.from_dict(json.loads(text))


@dataclass(frozen=True, eq=False)
class SchedulingSpec(ProblemSpec):
    """The scheduling problem (``matbp/Scheduling-v0``): :class:`ProblemSpec`'s fields."""

    PROBLEM: ClassVar[str] = "scheduling"

    def model(self, enforce_capacity: bool = True) -> SchedulingModel:
        """The batched core of this problem."""
        return SchedulingModel(self.network, max_age=self.max_age, enforce_capacity=enforce_capacity, core=self.core)

    def spaces(self) -> tuple[spaces.Box, spaces.Box]:
        """(action space, observation space), new objects (each env seeds its own): one priority
        score per agent in [-1, 1]; per agent its AoI in [0, max_age] and the one-hot of its type."""
        n, k = self.network.n_agents, self.network.n_types
        high = np.ones((n, 1 + k), dtype=np.float32)
        high[:, 0] = self.max_age
        return spaces.Box(-1.0, 1.0, (n,), np.float32), spaces.Box(np.zeros_like(high), high, dtype=np.float32)

    def observation(self) -> SchedulingObservation:
        """The map from the agents' ages to the observation."""
        return SchedulingObservation(self.network)


@dataclass(frozen=True, eq=False)
class ConsensusSpec(ProblemSpec):
    """The game: the scheduling problem's settings, the BS's scheduler and the agents' bounds.

    Args (besides :class:`ProblemSpec`'s):
        scheduler: the BS's scheduler inside the game, a name (``"matbp"``, ``"whittle"``,
            ``"sb3:PATH"``, ...) or an object with ``scores(age, rngs)``; only a name has a JSON form.
        u_max: the action bound (a positive float32 number).
        z_max: the observation bound of the decoder's estimate Z.
        z_prior: a decoder's estimate before its first delivery, ``"mean"`` (the prior mean) or ``"zero"``.

    The initial state is the network's (``from_kwargs`` takes ``x0_mean``, ``x0_std``, ``x0_cov``
    and sets it in the network's types).
    """

    PROBLEM: ClassVar[str] = "consensus"
    INITIAL_STATE: ClassVar[tuple[str, ...]] = ("x0_mean", "x0_std", "x0_cov")
    scheduler: Any = "matbp"
    u_max: float = U_MAX
    z_max: float = Z_MAX
    z_prior: str = "mean"

    def __post_init__(self):
        super().__post_init__()
        check_game_dims(self.network)
        _set(self, "u_max", _check_bound("u_max", self.u_max))
        _set(self, "z_max", _check_bound("z_max", self.z_max))
        check_choice("z_prior", self.z_prior, ("mean", "zero"))

    @classmethod
    def from_kwargs(cls, *, network: Network | None = None, x0_mean=None, x0_std=None, x0_cov=None, **kwargs):
        """As :meth:`ProblemSpec.from_kwargs`, and the initial-state law of the types."""
        given = {k: kwargs.pop(k) for k in NETWORK_ARGUMENTS if k in kwargs}
        network = with_initial_state(resolve_network(network, **given), x0_mean=x0_mean, x0_std=x0_std, x0_cov=x0_cov)
        return cls(network, **cls._settings(kwargs))

    @property
    def state_dim(self) -> int:
        return check_game_dims(self.network)[0]

    @property
    def control_dim(self) -> int:
        return check_game_dims(self.network)[1]

    def model(self, enforce_capacity: bool | None = None) -> ConsensusModel:
        """The batched core of the game, its scheduler resolved for the network and the cap."""
        scheduler = as_scheduler(self.scheduler, self.network, self.max_age)
        return ConsensusModel(
            self.network,
            scheduler,
            max_age=self.max_age,
            enforce_capacity=enforce_capacity,
            z_prior=self.z_prior,
            core=self.core,
        )

    def spaces(self) -> tuple[spaces.Box, spaces.Box]:
        """One agent's (action space, observation space), new objects (every agent has the same):
        its control in [-u_max, u_max]^m; Z, its AoI, the slot and its type (:class:`ConsensusObservation`)."""
        n, k = self.state_dim, self.network.n_types
        low = np.zeros(n + 2 + k, dtype=np.float32)
        high = np.ones(n + 2 + k, dtype=np.float32)
        low[:n], high[:n], high[n] = -self.z_max, self.z_max, self.max_age
        action = spaces.Box(-self.u_max, self.u_max, (self.control_dim,), dtype=np.float32)
        return action, spaces.Box(low, high, dtype=np.float32)

    def observation(self) -> ConsensusObservation:
        return ConsensusObservation(self.network, self.state_dim, self.horizon, self.z_max)

    def to_dict(self) -> dict[str, Any]:
        if not isinstance(self.scheduler, str):
            raise TypeError(
                f"a ConsensusSpec with a scheduler object ({self.scheduler!r}) has no JSON form; "
                "give the scheduler by name"
            )
        return super().to_dict()


SPECS = {spec.PROBLEM: spec for spec in (SchedulingSpec, ConsensusSpec)}


def spec_from_dict(data: dict[str, Any]) -> ProblemSpec:
    """The spec of a :meth:`SchedulingSpec.to_dict` or :meth:`ConsensusSpec.to_dict`, by its ``problem``."""
    if not isinstance(data, dict):
        raise TypeError(f"a spec is read from a dict, got {type(data).__name__}")
    problem = data.get("problem")
    if problem not in SPECS:
        raise ValueError(f"problem must be one of {sorted(SPECS)}, got {problem!r}")
    return SPECS[problem].from_dict(data)
