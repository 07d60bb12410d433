"""matbp-envs: RL environments for "Large Population Games on Constrained Unreliable Networks".

``import matbp_envs`` registers ``matbp/Scheduling-v0`` (and its vector entry point) with
Gymnasium. The names below are re-exported from their layers and imported on first use, so that
``import matbp_envs.theory`` loads no policy or core module (Gymnasium itself is loaded by the
registration).
"""

from __future__ import annotations

import importlib

__version__ = "0.2.0"

_EXPORTS = {
    "AgentType": "matbp_envs.model",
    "Network": "matbp_envs.model",
    "make_network": "matbp_envs.model",
    "paper_types": "matbp_envs.model",
    "RelaxedSolution": "matbp_envs.theory.relaxed",
    "relaxed_solution": "matbp_envs.theory.relaxed",
    "whittle_index": "matbp_envs.theory.whittle",
    "OptimalSolution": "matbp_envs.theory.optimal",
    "optimal_solution": "matbp_envs.theory.optimal",
    "SCHEDULERS": "matbp_envs.policies.schedulers",
    "make_scheduler": "matbp_envs.policies.schedulers",
}

# the env modules, as PettingZoo's families export theirs: ``from matbp_envs import consensus_v0``
_MODULES = {"consensus_v0": "matbp_envs.envs.consensus_v0", "scheduling_v0": "matbp_envs.envs.scheduling_v0"}

__all__ = [*_EXPORTS, *_MODULES, "__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    if name in _MODULES:
        value = importlib.import_module(_MODULES[name])
        globals()[name] = value
        return value
    raise AttributeError(f"module 'matbp_envs' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS) | set(_MODULES))


def _register() -> None:
    import gymnasium

    if "matbp/Scheduling-v0" not in gymnasium.registry:
        gymnasium.register(
            id="matbp/Scheduling-v0",
            entry_point="matbp_envs.envs.scheduling_v0:SchedulingEnv",
            vector_entry_point="matbp_envs.envs.scheduling_vector:SchedulingVectorEnv",
            # Gymnasium's PassiveEnvChecker marks its first reset done before it runs, so a refused
            # one (a bad seed) broke every later step; the env checks its inputs itself, and its
            # tests run gymnasium's check_env
            disable_env_checker=True,
        )


_register()
