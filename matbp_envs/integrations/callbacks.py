"""Training callbacks shared by ``train/scheduling_ppo.py`` and ``train/consensus_ppo.py``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable

__all__ = ["training_callbacks"]


def training_callbacks(total: int, unit: str, progress: bool, checkpoint_dir: str | None,
                       checkpoint_freq: int, prefix: str, save_checkpoint: Callable[[Path, int], None]):
    """(progress callback, callback list): a tqdm bar over ``total`` steps showing the raw cost
    per agent-slot of the last rollout (``info["cost"]``; ``progress.history`` keeps
    (steps, cost) of every rollout: the training curve), and a checkpoint every
    ``checkpoint_freq`` steps (``save_checkpoint(path, num_timesteps)`` saves model + sidecar)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Progress(BaseCallback):
        def __init__(self):
            super().__init__()
            self.cost_sum, self.cost_n = 0.0, 0
            self.rollout_cost = float("nan")
            self.history: list[tuple[int, float]] = []
            self.bar = None

        def _on_training_start(self) -> None:
            if progress:
                from tqdm.auto import tqdm

                self.bar = tqdm(total=total, unit=unit, unit_scale=True, dynamic_ncols=True, file=sys.stderr)

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                c = info.get("cost")
                if c is not None:
                    self.cost_sum += c
                    self.cost_n += 1
            if self.bar is not None:
                self.bar.update(self.training_env.num_envs)
            return True

        def _on_rollout_end(self) -> None:
            if self.cost_n:
                self.rollout_cost = self.cost_sum / self.cost_n
                self.history.append((int(self.num_timesteps), float(self.rollout_cost)))
                self.logger.record("rollout/cost_per_agent_slot", self.rollout_cost)
                self.cost_sum, self.cost_n = 0.0, 0
                if self.bar is not None:
                    self.bar.set_postfix(cost=f"{self.rollout_cost:.4g}", refresh=False)

        def _on_training_end(self) -> None:
            if self.bar is not None:
                self.bar.close()

    class Checkpoint(BaseCallback):
        def __init__(self):
            super().__init__()
            self.directory, self.next = Path(checkpoint_dir), checkpoint_freq

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next:
                self.directory.mkdir(parents=True, exist_ok=True)
                path = self.directory / f"{prefix}_{self.num_timesteps}_steps.zip"
                self.model.save(path)
                save_checkpoint(path, int(self.num_timesteps))
                self.next += checkpoint_freq
            return True

    bar = Progress()
    return bar, [bar] + ([Checkpoint()] if checkpoint_dir else [])
