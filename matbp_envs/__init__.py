"""matbp-envs: RL environments for "Large Population Games on Constrained Unreliable Networks".

``import matbp_envs`` registers ``matbp/Scheduling-v0`` with Gymnasium.
"""

from matbp_envs.model import AgentType, Network, make_network, paper_types
from matbp_envs.theory.relaxed import RelaxedSolution, relaxed_solution
from matbp_envs.policies.schedulers import SCHEDULERS, make_scheduler
from matbp_envs.theory.whittle import whittle_index

__version__ = "0.1.0"

__all__ = ["AgentType", "Network", "make_network", "paper_types", "RelaxedSolution",
           "relaxed_solution", "SCHEDULERS", "make_scheduler", "whittle_index", "__version__"]


def _register() -> None:
    import gymnasium

    if "matbp/Scheduling-v0" not in gymnasium.registry:
        gymnasium.register(id="matbp/Scheduling-v0",
                           entry_point="matbp_envs.envs.scheduling_v0:SchedulingEnv",
                           vector_entry_point="matbp_envs.envs.scheduling_vector:SchedulingVectorEnv")


_register()
