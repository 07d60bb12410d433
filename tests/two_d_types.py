"""The two 2-dimensional agent types several test folders build networks from.

Every matrix has an off-diagonal entry and B a zero entry, so a test that mixes up rows and
columns, or a type's matrices with the other's, fails. Each test file tunes what it checks
(``x0_cov``, shares, names, N) through ``AgentType.replace``.
"""

from __future__ import annotations

import numpy as np

from matbp_envs.model import AgentType


def two_d_types() -> tuple[AgentType, AgentType]:
    """(v1, v2): equal shares, x0_cov the identity."""
    v1 = AgentType(
        A=[[1.0, 0.1], [0.0, 0.9]],
        B=[[0.0], [0.2]],
        C_W=[[1.0, 0.2], [0.2, 0.5]],
        Q=[[2.0, 0.5], [0.5, 1.0]],
        R=1.5,
        x0_mean=[1.0, -1.0],
        x0_cov=np.eye(2),
        share=0.5,
        name="v1",
    )
    return v1, v1.replace(A=[[0.5, 0.0], [0.3, 1.1]], x0_mean=[-2.0, 0.5], name="v2")
