"""LightningModule of the planner and, for training only, the world model: wiring only.

The math is in ``losses.py`` and ``selection.py``. One training step (docs/design.md sections 3.3-4):

1. planner forward -> the command's N modes T_n, their scores and the scene queries;
2. world latents z_w(t), z_w(t+delta) (``world_features.world_latents``: frozen-VAE features, or the scene
   queries themselves with ``world_model.features: scene``);
3. the world model's terms per mode (``train/world_terms.py``, the interface of ``model/world_interface.py``):
   ``flow`` conditions once, then L_flow and the K-step rollout share that condition (L_rec,n from the
   rollout's end, the stability S_n under no_grad); ``static`` regresses z_hat(t+delta) (L_rec,n only);
4. the selection criterion C_n -> n* (no gradient); the score head is trained against n*, or against the
   L2-closest mode with ``selection.criterion: none`` (the vanilla rule);
5. L = L_traj + lambda_score L_score + lambda_rec L_rec + lambda_flow L_flow, L_rec and L_flow masked by
   ``batch.next_valid`` and averaged over modes (or n* only, ``world_model.loss_modes: winner``).
   With ``loss.route_weight`` > 0, a training-only head adds route_weight · L1 of the route ahead predicted from
   the scene queries (``model/route_head.py``).

A NaN or inf in any loss term stops training at that step, before the optimiser steps on it
(``train/faults.py``). Under DDP the logged values are averaged over the processes, so the curves are those
of the global batch.

The VAE is frozen and never reaches the optimiser; the planner is the only part a checkpoint holds
(``train/checkpoint.py``), so inference builds neither the VAE nor the world model.
AdamW with linear warmup + cosine decay; bf16 autocast is the Trainer's (``train/loop.py``). Gradients are
clipped to ``train.grad_clip`` per part, the planner's apart from the world's (:meth:`configure_gradient_clipping`),
so the world model's gradients never rescale the planner's.

Paired seeds: the planner is built from the global RNG; the world features and the world model initialise from
a stream of their own, and their noise (L_flow's eps and s, an anchor rollout's eps) comes from generators of
their own, all seeded from ``seed``: one for training, whose state the resume checkpoint keeps, and one drawn
afresh for each validation pass. So with the same seed every variant gets the same planner initialisation, data
order and dropout masks, and a variant whose world model does not reach the planner leaves it exactly as
vanilla's (tests/test_variants.py).

Dimensions: B batch, M (= N) modes, T waypoints, Ns latent tokens, D width.
"""

from __future__ import annotations

from typing import Any

import lightning as L
import torch
from torch import Tensor
from torch.optim.lr_scheduler import LambdaLR

from dynflowdrive.config import Config, config_to_dict
from dynflowdrive.data.sample import Batch
from dynflowdrive.losses import (
    score_loss,
    score_regression,
    total_loss,
    trajectory_distance,
    winner_l1,
    world_model_term,
)
from dynflowdrive.model.planner import PlannerOutput, build_planner
from dynflowdrive.model.route_head import RouteHead, route_l1
from dynflowdrive.model.world_features import build_world_features
from dynflowdrive.model.world_models import check_world_model
from dynflowdrive.train.faults import CHECKED_TERMS, NonFiniteLossError, non_finite_flags, non_finite_loss_message
from dynflowdrive.train.schedule import adamw, warmup_cosine
from dynflowdrive.train.world_terms import loss_terms, mode_criterion, selected_modes, world_terms

# the world model's noise streams: the run's seed plus these, apart from the global RNG the planner draws from
INIT_STREAM, TRAIN_NOISE_STREAM, VAL_NOISE_STREAM = 1_009, 7_919, 104_729
GENERATOR_KEY = "world_noise_generator"  # its state in the resume checkpoint


class PlannerModule(L.LightningModule):
    """Trains :class:`~dynflowdrive.model.planner.Planner`, with the world model of ``config.world_model``."""

    def __init__(self, config: Config) -> None:
        super().__init__()
        self.config = config
        self.save_hyperparameters(config_to_dict(config))  # plain containers only
        model, world = config.model, config.world_model
        self.planner = build_planner(model, config.data.num_future, config.selection)
        if model.trunk:  # after the planner's own initialisation, so that its other parts start as without it
            from dynflowdrive.model.trunk_store import load_trunk
            from dynflowdrive.train.checkpoint import read_checkpoint

            load_trunk(self.planner.encoder, read_checkpoint(model.trunk)[0], model.trunk)
        world_class = check_world_model(config)  # None: the vanilla planner
        self.world_features = None
        with torch.random.fork_rng(devices=[]):  # the world's parts initialise apart from the planner's stream
            torch.manual_seed(config.seed + INIT_STREAM)
            if world_class is not None:
                self.world_features = build_world_features(world, config.vae, model.width, model.max_views,
                                                           config.seed)
            self.world_model = None if world_class is None else world_class.from_config(config)
            self.route_head = None  # training only, like the world model: the checkpoint's planner never holds it
            if config.loss.route_weight > 0 and not model.route_input:  # else the planner's own head learns it
                self.route_head = RouteHead(model.width, config.data.route_points, scale=model.trajectory_scale)
        self._noise: dict[str, torch.Generator] = {}  # "train" / "val" -> the world model's noise generator
        self._noise_state: Tensor | None = None  # a resumed training generator's state, until its first use

    def noise_generator(self, stream: str, device: torch.device) -> torch.Generator:
        """The world model's noise generator of ``stream`` ("train" or "val") on ``device``, seeded from the run's
        seed on first use (a resumed training one from its saved state)."""
        generator = self._noise.get(stream)
        if generator is None or generator.device != device:
            offset = TRAIN_NOISE_STREAM if stream == "train" else VAL_NOISE_STREAM
            generator = torch.Generator(device=device).manual_seed(self.config.seed + offset)
            if stream == "train" and self._noise_state is not None:
                generator.set_state(self._noise_state)
                self._noise_state = None
            self._noise[stream] = generator
        return generator

    def on_validation_epoch_start(self) -> None:
        """Every validation pass draws the same noise, whenever it runs."""
        self._noise.pop("val", None)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Keep the training noise generator's state, so that a resumed run draws what the uninterrupted one would."""
        if "train" in self._noise:
            checkpoint[GENERATOR_KEY] = self._noise["train"].get_state()

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Restore the training noise generator's state (applied on its next use)."""
        self._noise_state = checkpoint.get(GENERATOR_KEY)
        self._noise.pop("train", None)

    def _losses(self, batch: Batch, output: PlannerOutput | None = None,
                stream: str = "train") -> tuple[PlannerOutput, dict[str, Tensor]]:
        """The total loss and its parts; ``selected`` is n*, ``closest`` the L2-closest mode (both (B,)).

        ``output`` is the planner's output of ``batch`` when the caller already has it (the NavSim agent);
        ``stream`` the world model's noise generator (:meth:`noise_generator`).
        """
        config, selection = self.config, self.config.selection
        output = self.planner.forward_batch(batch) if output is None else output
        generator = self.noise_generator(stream, batch.images.device) if self.world_model is not None else None
        terms = world_terms(self.world_model, self.world_features, config, batch, output, self.planner.encoder,
                            generator=generator)
        gt, mask, valid = batch.gt_trajectory, batch.gt_trajectory_mask, batch.next_valid
        selected, closest = selected_modes(config, batch, output, terms)  # eq. 14
        trajectory_winner = closest if selection.trajectory_winner == "closest" else selected
        trajectory = winner_l1(output.trajectories, gt, mask, trajectory_winner)
        target, temperature = config.loss.score_target, config.loss.score_temperature
        if target == "winner" and temperature == 0:  # the paper's: the cross-entropy against n*
            score = score_loss(output.scores, selected, valid=mask.any(dim=1))
        else:  # every mode's criterion, regressed or as a soft target in which modes near n* share
            criterion = mode_criterion(config, batch, output, terms)
            if target == "criterion":
                score = score_regression(output.scores, criterion, mask.any(dim=1))
            else:
                soft = torch.softmax(-(criterion - criterion.min(dim=1, keepdim=True).values) / temperature, dim=1)
                score = score_loss(output.scores, soft, valid=mask.any(dim=1))
        zero = trajectory.new_zeros(())
        reconstruction = flow = stability = change = zero
        if terms is not None:
            change = terms.change
            reconstruction, flow_term = loss_terms(config, batch, terms, selected, closest)
            flow = zero if flow_term is None else flow_term
            if terms.stability is not None:
                stability = world_model_term(terms.stability, valid)
        route = zero
        predicted = output.route  # model.route_input: the route the planner read; else the training-only head's
        if predicted is None and self.route_head is not None:
            predicted = self.route_head(output.scene, batch.command)
        if predicted is not None:  # against the route's first P points
            route = route_l1(predicted, batch.route[:, : predicted.shape[1]])
        loss = total_loss(trajectory, score, reconstruction, flow, config.loss.score_weight,
                          config.world_model.rec_weight, config.world_model.flow_weight)
        loss = loss + config.loss.route_weight * route
        return output, {"loss": loss, "trajectory": trajectory, "score": score, "rec": reconstruction,
                        "flow": flow, "stability": stability, "latent_change": change, "route": route,
                        "selected": selected, "closest": closest}

    @property
    def _distributed(self) -> bool:
        return self._trainer is not None and self.trainer.world_size > 1

    def _log_terms(self, prefix: str, losses: dict[str, Tensor], batch_size: int) -> None:
        names = ["loss", "trajectory", "score"]
        world = self.world_model
        if world is not None:  # the terms it declares it gives
            names += ["rec", *(["flow"] if world.gives_flow_loss else []),
                      *(["stability"] if world.gives_stability else []), "latent_change"]
        if self.config.loss.route_weight > 0:
            names.append("route")
        sync = self._distributed  # the mean over processes: the global batch's value
        for name in names:
            self.log(f"{prefix}/{name}", losses[name], batch_size=batch_size, prog_bar=name == "loss", sync_dist=sync)
        if self.config.selection.criterion != "none":
            changed = (losses["selected"] != losses["closest"]).float().mean()
            self.log(f"{prefix}/selection_changed", changed, batch_size=batch_size, sync_dist=sync)

    def _stop_on_non_finite(self, losses: dict[str, Tensor], batch: Batch, batch_idx: int) -> None:
        """Raise NonFiniteLossError when a loss term is NaN or inf on any process (all of them raise)."""
        flags = non_finite_flags(losses)  # (len(CHECKED_TERMS),)
        if self._distributed:
            flags = self.trainer.strategy.reduce(flags, reduce_op="sum")
        if bool(flags.any()):
            bad = [name for name, flag in zip(CHECKED_TERMS, flags.tolist(), strict=True) if flag]
            samples = [m.get("token", m.get("index", "?")) for m in batch.meta]
            raise NonFiniteLossError(non_finite_loss_message(losses, bad, self.trainer.global_step,
                                                             self.current_epoch, batch_idx, samples))

    def training_step(self, batch: Batch, batch_idx: int) -> Tensor:
        """One optimiser step's loss; logs its parts and stops on a NaN or inf."""
        _, losses = self._losses(batch)
        self._stop_on_non_finite(losses, batch, batch_idx)
        self._log_terms("train", losses, len(batch))
        return losses["loss"]

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        """Validation losses and L2 (mean over valid steps, metres) of the plan and of the closest mode."""
        output, losses = self._losses(batch, stream="val")
        self._log_terms("val", losses, len(batch))
        gt, mask = batch.gt_trajectory, batch.gt_trajectory_mask
        distances = trajectory_distance(output.trajectories, gt, mask)  # (B, N)
        plan = trajectory_distance(output.best_trajectory[:, None], gt, mask)[:, 0]  # (B,), refined or not
        metrics = {"val/l2": plan.mean(), "val/min_l2": distances.min(dim=1).values.mean(),
                   "val/score_accuracy": (output.best_mode == losses["selected"]).float().mean()}
        self.log_dict(metrics, batch_size=len(batch), prog_bar=False, sync_dist=self._distributed)  # weighted mean

    def configure_gradient_clipping(self, optimizer: torch.optim.Optimizer, gradient_clip_val: float | None = None,
                                    gradient_clip_algorithm: str | None = None) -> None:
        """Clip the gradient norm of the planner and of the world's trainable parts each on its own: one norm
        over both would let the world model's gradients scale the planner's down, so a world model that never
        reaches the planner would still change it (paired seeds)."""
        if not gradient_clip_val:
            return
        parts = (self.world_features, self.world_model, self.route_head)
        world = [p for part in parts if part is not None for p in part.parameters()]
        for parameters in (list(self.planner.parameters()), world):
            grads = [p for p in parameters if p.grad is not None]
            if grads:
                torch.nn.utils.clip_grad_norm_(grads, gradient_clip_val)

    def configure_optimizers(self) -> dict:
        """AdamW over the planner, the world features' trainable part and the world model (not the VAE)."""
        train = self.config.train
        # fused only at full precision: Lightning's mixed-precision clipping refuses a fused optimiser
        optimizer = adamw(self.parameters(), train.lr, train.weight_decay, fused=self.trainer.precision == "32-true")
        total = int(self.trainer.estimated_stepping_batches)
        schedule = LambdaLR(optimizer, lambda step: warmup_cosine(step, train.warmup_steps, total,
                                                                  train.min_lr_ratio))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}
