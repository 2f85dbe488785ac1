"""LightningModule of the vanilla planner: wiring only (the math is in ``losses.py``).

It builds the planner, calls the losses, logs, and sets up AdamW with linear warmup + cosine decay.
Gradient clipping and bf16 autocast are the Trainer's (``train/loop.py``).
"""

from __future__ import annotations

import lightning as L
import torch
from torch.optim.lr_scheduler import LambdaLR

from dynflowdrive.config import Config, config_to_dict
from dynflowdrive.data.sample import Batch
from dynflowdrive.losses import trajectory_distance, vanilla_loss
from dynflowdrive.model.planner import PlannerOutput, build_planner
from dynflowdrive.train.schedule import warmup_cosine


class PlannerModule(L.LightningModule):
    """Trains :class:`~dynflowdrive.model.planner.Planner` with the vanilla loss."""

    def __init__(self, config: Config) -> None:
        super().__init__()
        self.config = config
        self.save_hyperparameters(config_to_dict(config))  # plain containers only
        self.planner = build_planner(config.model, config.data.num_future)

    def _losses(self, batch: Batch) -> tuple[PlannerOutput, dict[str, torch.Tensor]]:
        output = self.planner.forward_batch(batch)
        losses = vanilla_loss(output.trajectories, output.scores, batch.gt_trajectory,
                              batch.gt_trajectory_mask, self.config.loss.score_weight)
        return output, losses

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        """One optimiser step's loss; logs its parts."""
        _, losses = self._losses(batch)
        self.log("train/loss", losses["loss"], batch_size=len(batch), prog_bar=True)
        self.log("train/trajectory", losses["trajectory"], batch_size=len(batch))
        self.log("train/score", losses["score"], batch_size=len(batch))
        return losses["loss"]

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        """Validation losses and L2 (mean over valid steps, metres) of the plan and of the closest mode."""
        output, losses = self._losses(batch)
        gt, mask = batch.gt_trajectory, batch.gt_trajectory_mask
        distances = trajectory_distance(output.trajectories, gt, mask)  # (B, N)
        plan = distances.gather(1, output.best_mode[:, None])[:, 0]  # (B,)
        metrics = {
            "val/loss": losses["loss"], "val/trajectory": losses["trajectory"], "val/score": losses["score"],
            "val/l2": plan.mean(), "val/min_l2": distances.min(dim=1).values.mean(),
            "val/score_accuracy": (output.best_mode == losses["winner"]).float().mean(),
        }
        self.log_dict(metrics, batch_size=len(batch), prog_bar=False)

    def configure_optimizers(self) -> dict:
        """AdamW with linear warmup + cosine decay, stepped every optimiser step."""
        train = self.config.train
        optimizer = torch.optim.AdamW(self.planner.parameters(), lr=train.lr, weight_decay=train.weight_decay)
        total = int(self.trainer.estimated_stepping_batches)
        schedule = LambdaLR(optimizer, lambda step: warmup_cosine(step, train.warmup_steps, total,
                                                                  train.min_lr_ratio))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}
