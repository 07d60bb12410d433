"""Training callbacks shared by ``train/scheduling_ppo.py`` and ``train/consensus_ppo.py``."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

try:
    from stable_baselines3.common.callbacks import BaseCallback
except ImportError as exc:  # pragma: no cover - exercised only without the train extra
    raise ImportError(
        "matbp_envs.integrations.callbacks needs stable-baselines3: "
        "pip install 'matbp-envs[train]' (torch first, pinned: see the README)"
    ) from exc

__all__ = ["ArtifactCheckpoint", "CostProgress", "training_callbacks"]


class CostProgress(BaseCallback):
    """The raw cost per agent-slot of the last rollout (the mean of the steps' ``info["cost"]``),
    logged as ``rollout/cost_per_agent_slot``, and a tqdm bar over ``total`` steps showing it (no
    bar if ``progress`` is False). ``history`` keeps (steps, cost) of every rollout: the training
    curve."""

    def __init__(self, total: int, unit: str, progress: bool = True):
        super().__init__()
        self.total, self.unit, self.progress = total, unit, progress
        self.cost_sum, self.cost_n = 0.0, 0
        self.rollout_cost = float("nan")
        self.history: list[tuple[int, float]] = []
        self.bar = None

    def _on_training_start(self) -> None:
        if self.progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=self.total, unit=self.unit, unit_scale=True, dynamic_ncols=True, file=sys.stderr)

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


class ArtifactCheckpoint(BaseCallback):
    """Every ``freq`` steps, the model saved as ``directory/PREFIX_STEPS_steps.zip`` and
    ``save_checkpoint(path, num_timesteps)`` called (to write its sidecar)."""

    def __init__(self, directory, freq: int, prefix: str, save_checkpoint: Callable[[Path, int], None]):
        super().__init__()
        self.directory, self.freq, self.prefix = Path(directory), freq, prefix
        self.save_checkpoint = save_checkpoint
        self.next = freq

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next:
            self.directory.mkdir(parents=True, exist_ok=True)
            path = self.directory / f"{self.prefix}_{self.num_timesteps}_steps.zip"
            self.model.save(path)
            self.save_checkpoint(path, int(self.num_timesteps))
            self.next += self.freq
        return True


def training_callbacks(
    total: int,
    unit: str,
    progress: bool,
    checkpoint_dir: str | None,
    checkpoint_freq: int,
    prefix: str,
    save_checkpoint: Callable[[Path, int], None],
):
    """(progress callback, callback list): a :class:`CostProgress` over ``total`` steps and, if
    ``checkpoint_dir`` is given, an :class:`ArtifactCheckpoint` every ``checkpoint_freq`` steps
    (``save_checkpoint(path, num_timesteps)`` saves the sidecar beside the model)."""
    bar = CostProgress(total, unit, progress)
    if not checkpoint_dir:
        return bar, [bar]
    return bar, [bar, ArtifactCheckpoint(checkpoint_dir, checkpoint_freq, prefix, save_checkpoint)]
