"""``consensus_v0`` for Ray RLlib: an importable env creator (Ray workers rebuild envs from it).

```python
from ray.tune.registry import register_env
from matbp_envs.integrations.rllib import ENV_NAME, make_rllib_env
register_env(ENV_NAME, make_rllib_env)
config = PPOConfig().environment(ENV_NAME, env_config={"n_agents": 100, "capacity_ratio": 0.45})
```

The creator returns ``ParallelPettingZooEnv(NormalizeConsensus(consensus_v0.parallel_env(**env_kwargs)))``
(RLlib's wrapper adds its ``"__all__"`` keys itself; the PettingZoo env never emits them).
``env_config`` holds the keyword arguments of :func:`matbp_envs.envs.consensus_v0.parallel_env`
plus an optional ``"normalization"`` entry (a dict of
:class:`~matbp_envs.envs.consensus_wrappers.ConsensusNormalization` options, or None for the
defaults, or False for the raw env). Ray is imported only when the creator runs, so this module
imports without ray (``pip install 'matbp-envs[rllib]'``, in an environment of its own: ray[rllib]
pins gymnasium 1.2.2).
"""

from __future__ import annotations

from typing import Any

__all__ = ["ENV_NAME", "make_parallel_env", "make_rllib_env", "register"]

ENV_NAME = "matbp_consensus_v0"


def make_parallel_env(config: dict[str, Any] | None = None):
    """The (normalised) PettingZoo parallel env for an RLlib ``env_config``."""
    from matbp_envs.envs.consensus_v0 import parallel_env
    from matbp_envs.envs.consensus_wrappers import NormalizeConsensus

    kwargs = {k: v for k, v in dict(config or {}).items()}
    norm = kwargs.pop("normalization", None)
    env = parallel_env(**kwargs)
    if norm is False:
        return env
    return NormalizeConsensus(env, **(norm or {}))


def make_rllib_env(config: dict[str, Any] | None = None):
    """RLlib ``MultiAgentEnv`` (``ParallelPettingZooEnv``) of :func:`make_parallel_env`."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    return ParallelPettingZooEnv(make_parallel_env(config))


def register(name: str = ENV_NAME) -> str:
    """``ray.tune.registry.register_env(name, make_rllib_env)``; returns the name."""
    from ray.tune.registry import register_env

    register_env(name, make_rllib_env)
    return name
