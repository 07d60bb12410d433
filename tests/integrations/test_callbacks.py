"""The training callbacks: the last rollout's cost per agent-slot and the checkpoints."""

from __future__ import annotations

import numpy as np
import pytest

from matbp_envs.model import make_network

pytest.importorskip("stable_baselines3", reason="stable-baselines3 not installed (train extra)")

NET = make_network(n_agents=6, capacity=2, erasure_prob=0.2)


def test_the_callbacks_report_the_rollout_cost_and_save_checkpoints_on_schedule(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from matbp_envs.integrations.callbacks import ArtifactCheckpoint, CostProgress, training_callbacks
    from matbp_envs.integrations.sb3 import make_scheduling_vec_env

    class Costs(BaseCallback):
        """The steps' costs, kept per rollout (the reference the progress callback is checked on)."""

        def __init__(self):
            super().__init__()
            self.rollouts = [[]]

        def _on_step(self):
            self.rollouts[-1].extend(info["cost"] for info in self.locals["infos"])
            return True

        def _on_rollout_end(self):
            self.rollouts.append([])

    saved = []
    progress, callbacks = training_callbacks(
        384, "step", False, str(tmp_path / "ckpt"), 100, "m", lambda path, steps: saved.append((path.name, steps))
    )
    assert isinstance(progress, CostProgress) and callbacks[0] is progress
    assert isinstance(callbacks[1], ArtifactCheckpoint)
    costs = Costs()
    venv, _ = make_scheduling_vec_env(2, seed=0, network=NET, horizon=20)
    model = PPO(
        "MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu", policy_kwargs={"net_arch": [8]}
    )
    model.learn(384, callback=[costs, *callbacks])
    assert len(costs.rollouts[-2]) == 128  # 64 steps of 2 sub-envs
    assert progress.rollout_cost == pytest.approx(np.mean(costs.rollouts[-2]), rel=1e-12)
    # num_timesteps moves by 2: a checkpoint at the first count >= 100, 200, 300
    assert saved == [(f"m_{s}_steps.zip", s) for s in (100, 200, 300)]
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == sorted(name for name, _ in saved)
    _, only = training_callbacks(10, "step", False, None, 5, "m", lambda path, steps: None)
    assert len(only) == 1 and isinstance(only[0], CostProgress)
