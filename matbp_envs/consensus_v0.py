"""``matbp_envs.consensus_v0``: the PettingZoo consensus game (see :mod:`matbp_envs.envs.consensus_v0`)."""

from matbp_envs.envs.consensus_v0 import ConsensusEnv, env, parallel_env, raw_env

__all__ = ["ConsensusEnv", "env", "parallel_env", "raw_env"]
