"""The world model's terms of a batch and the mode n* they select: one implementation for training and diagnostics.

Training (``train/module.py``), the pictures (``viz/figures.py``) and the health metrics
(``evaluation/world_health.py``) all call :func:`world_terms` and :func:`selected_modes`, so the n* a
diagnostic reports is the n* that supervised the score head.

Dimensions: B batch, M modes, T waypoints, Ns latent tokens, D width.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from dynflowdrive.config import Config
from dynflowdrive.data.sample import Batch
from dynflowdrive.losses import closest_mode, world_model_term
from dynflowdrive.model.ego_warp import PixelSource
from dynflowdrive.model.flow_world_model import FlowRollout
from dynflowdrive.model.planner import PlannerOutput
from dynflowdrive.model.world_features import SceneEncoderFn, latent_change, sample_keys, world_latents
from dynflowdrive.selection import reconstruction_error, selection_criterion, trajectory_error, winner_mode


@dataclass
class WorldTerms:
    """The world model's per-mode quantities of a batch.

    Attributes:
        reconstruction: (B, M) L_rec,n, differentiable.
        z_t: (B, Ns, D) the world latent at t.
        z_next: (B, Ns, D) its target at t + delta (mask it with ``batch.next_valid``).
        flow: (B, M) L_flow per mode (flow only, and only when asked for), differentiable.
        stability: (B, M) S_n in radians (flow only), no gradient.
        rollout: the K-step rollout per mode (flow only).
        change: () how far the world latent moves from t to t + delta (``world_features.latent_change``).
        gt_reconstruction: (B, 1) L_rec of the rollout conditioned on the GT trajectory (``loss_modes: gt``).
        gt_flow: (B, 1) L_flow conditioned on the GT trajectory (``loss_modes: gt``, when asked for).
        counterfactual_reconstruction: (B, A) L_rec of each counterfactual alternative against its own future
            (``counterfactuals``, training samples that have them).
        counterfactual_flow: (B, A) L_flow of each alternative toward its own future (when asked for).
        counterfactual_valid: (B,) the samples that have counterfactual futures.
        source: what the flow's ego-motion warp moves: (B, V, h, w, D) the finer grid (``warp_source: latent``),
            the cameras at t (``pixels``), else None; pass it to every rollout of z_t.
    """

    reconstruction: Tensor
    z_t: Tensor
    z_next: Tensor
    flow: Tensor | None = None
    stability: Tensor | None = None
    rollout: FlowRollout | None = None
    change: Tensor | None = None
    gt_reconstruction: Tensor | None = None
    gt_flow: Tensor | None = None
    counterfactual_reconstruction: Tensor | None = None
    counterfactual_flow: Tensor | None = None
    counterfactual_valid: Tensor | None = None
    source: Tensor | PixelSource | None = None


def world_terms(world_model: nn.Module | None, features: nn.Module | None, config: Config, batch: Batch,
                output: PlannerOutput, encode_scene: SceneEncoderFn, with_flow_loss: bool = True,
                generator: torch.Generator | None = None) -> WorldTerms | None:
    """z_w(t), z_w(t + delta) and the world model's terms of every mode; None without a world model.

    Args:
        world_model: the run's ``static`` or ``flow`` world model, or None (vanilla).
        features: the world features (None: the planner's scene queries).
        config: the run's config (the world_model section).
        batch: the batch (images, next_images, next_valid).
        output: the planner's output of ``batch``.
        encode_scene: the planner's scene encoder (the target of ``features: scene``).
        with_flow_loss: also compute L_flow (training); diagnostics skip it.
        generator: for the world model's noise (L_flow's eps and s, an anchor rollout's eps); None uses the
            global RNG.
    """
    world = config.world_model
    if world_model is None:
        return None
    scene, trajectories = output.scene, output.trajectories  # (B, Ns, D), (B, M, T, 3)
    if not world.planner_gradient:  # "MS only": the world model must not shape the planner
        scene, trajectories = scene.detach(), trajectories.detach()
    next_scene = None
    if world.target_queries == "next" and features is not None:
        with torch.no_grad():  # "the same procedure" on the frame at t + delta
            next_scene = encode_scene(batch.next_images, batch.intrinsics, batch.extrinsics)
    z_t, z_next = world_latents(features, batch, scene, encode_scene, world.stop_gradient_target,
                                next_scene)  # (B, Ns, D) each
    change = latent_change(z_t, z_next, batch.next_valid)
    gt = batch.gt_trajectory[:, None].to(trajectories.dtype)  # (B, 1, T, 3): the trajectory the log followed
    teacher = world.loss_modes == "gt"
    # teacher-forced conditions: the GT toward the logged future, then each counterfactual toward its own
    conditions, targets, alternatives = gt, z_next, None
    if teacher and world.counterfactuals and features is not None:
        alternatives = features.counterfactuals(sample_keys(batch), scene)
        if alternatives is not None:
            conditions = torch.cat([gt, alternatives[0].to(gt.dtype)], dim=1)  # (B, 1+A, T, 3)
            targets = torch.cat([z_next[:, None], alternatives[1].to(z_next.dtype)], dim=1)  # (B, 1+A, Ns, D)
    if world.kind == "static":
        predicted = world_model(z_t, trajectories)  # (B, M, Ns, D)
        terms = WorldTerms(reconstruction_error(predicted, z_next), z_t, z_next, change=change)
        if teacher:
            _teacher_terms(terms, reconstruction_error(world_model(z_t, conditions), targets), None, alternatives)
        return terms
    source = None
    if world.ego_warp and world.warp_source == "latent":
        source = features.fine_grid(batch.images, sample_keys(batch))  # (B, V, h, w, D)
    elif world.ego_warp and world.warp_source == "pixels":
        source = PixelSource(batch.images, features.encode_frames)
    condition = world_model.condition(z_t, trajectories, source)  # projected once, shared by loss and rollout
    flow = (world_model.flow_loss(z_t, z_next, trajectories, condition, generator)
            if with_flow_loss and not teacher else None)
    rollout = world_model.rollout(z_t, trajectories, condition, generator=generator)
    with torch.no_grad():
        stability = rollout.stability  # (B, M), eq. 13
    terms = WorldTerms(reconstruction_error(rollout.final, z_next), z_t, z_next, flow, stability, rollout, change,
                       source=source)
    if teacher:
        stored = None  # the teacher-forced trajectories are the same at every visit: their pixel starts are stored
        if isinstance(source, PixelSource):
            stored = features.warped_starts(sample_keys(batch), conditions[:, :, world_model.delta - 1])
        teacher_condition = world_model.condition(z_t, conditions, source, stored)
        teacher_flow = (world_model.flow_loss(z_t, targets, conditions, teacher_condition, generator)
                        if with_flow_loss else None)
        teacher_rollout = world_model.rollout(z_t, conditions, teacher_condition, generator=generator)
        teacher_rec = reconstruction_error(teacher_rollout.final, targets)
        _teacher_terms(terms, teacher_rec, teacher_flow, alternatives)
    return terms


def _teacher_terms(terms: WorldTerms, reconstruction: Tensor, flow: Tensor | None,
                   alternatives: tuple[Tensor, Tensor, Tensor] | None) -> None:
    """Split the teacher-forced terms (B, 1 [+ A]) into the GT's and the counterfactual alternatives'."""
    terms.gt_reconstruction = reconstruction[:, :1]
    terms.gt_flow = None if flow is None else flow[:, :1]
    if alternatives is not None:
        terms.counterfactual_reconstruction = reconstruction[:, 1:]
        terms.counterfactual_flow = None if flow is None else flow[:, 1:]
        terms.counterfactual_valid = alternatives[2]


def loss_terms(config: Config, batch: Batch, terms: WorldTerms, selected: Tensor,
               closest: Tensor) -> tuple[Tensor, Tensor | None]:
    """L_rec and L_flow of the loss (scalars; L_flow None for the static model), per ``loss_modes``.

    Masked by ``batch.next_valid``; with ``gt`` also by a complete GT trajectory, and with counterfactual futures
    the GT's term and the alternatives' term (over the samples that have them) count half each.
    """
    modes, valid = config.world_model.loss_modes, batch.next_valid
    if modes == "gt":
        valid = valid & batch.gt_trajectory_mask.all(dim=1)
        reconstruction = world_model_term(terms.gt_reconstruction, valid)
        flow = None if terms.gt_flow is None else world_model_term(terms.gt_flow, valid)
        if terms.counterfactual_reconstruction is None:
            return reconstruction, flow
        # the logged future and the counterfactual ones count half each
        others = terms.counterfactual_valid
        reconstruction = 0.5 * (reconstruction + world_model_term(terms.counterfactual_reconstruction, others))
        if flow is not None:
            flow = 0.5 * (flow + world_model_term(terms.counterfactual_flow, others))
        return reconstruction, flow
    only = {"winner": selected, "closest": closest}.get(modes)
    flow = None if terms.flow is None else world_model_term(terms.flow, valid, only)
    return world_model_term(terms.reconstruction, valid, only), flow


def mode_criterion(config: Config, batch: Batch, output: PlannerOutput, terms: WorldTerms | None) -> Tensor:
    """C_n of every mode (B, M), without gradient: the selection criterion, or with ``selection.criterion:
    none`` the ADE to the GT (the vanilla rule's)."""
    selection = config.selection
    gt, mask = batch.gt_trajectory, batch.gt_trajectory_mask
    if selection.criterion == "none":
        return trajectory_error(output.trajectories.detach(), gt, mask, "l2")
    errors = trajectory_error(output.trajectories.detach(), gt, mask, selection.trajectory_metric)  # (B, M)
    return selection_criterion(
        selection.criterion, errors, None if terms is None else terms.reconstruction.detach(),
        None if terms is None else terms.stability, batch.next_valid, traj_weight=selection.traj_weight,
        rec_weight=selection.rec_weight, stability_weight=selection.stability_weight,
        normalise=selection.normalise).detach()


def selected_modes(config: Config, batch: Batch, output: PlannerOutput,
                   terms: WorldTerms | None) -> tuple[Tensor, Tensor]:
    """n* (the score head's target, eq. 14) and the L2-closest mode, (B,) each, without gradient.

    With ``selection.criterion: none`` n* is the L2-closest mode (the vanilla rule).
    """
    closest = closest_mode(output.trajectories, batch.gt_trajectory, batch.gt_trajectory_mask)  # (B,)
    if config.selection.criterion == "none":
        return closest, closest
    return winner_mode(mode_criterion(config, batch, output, terms)), closest
