"""The world model's terms of a batch and the mode n* they select: one implementation for training and diagnostics.

Training (``train/module.py``), the pictures (``viz/figures.py``) and the health metrics
(``evaluation/world_health.py``) all call :func:`world_terms` and :func:`selected_modes`, so the n* a
diagnostic reports is the n* that supervised the score head. :func:`world_terms` forms the inputs every world
model reads and asks the run's world model for its terms (``model/world_interface.py``); it names none.

Dimensions: B batch, M modes, T waypoints, Ns latent tokens, D width.
"""

from __future__ import annotations

import torch
from torch import Tensor

from dynflowdrive.config import Config
from dynflowdrive.data.sample import Batch
from dynflowdrive.losses import closest_mode, world_model_term
from dynflowdrive.model.planner import PlannerOutput
from dynflowdrive.model.world_features import FrozenVaeLatents, SceneEncoderFn
from dynflowdrive.model.world_interface import WorldModel, WorldTerms, world_inputs
from dynflowdrive.selection import selection_criterion, trajectory_error, winner_mode


def world_terms(world_model: WorldModel | None, features: FrozenVaeLatents | None, config: Config, batch: Batch,
                output: PlannerOutput, encode_scene: SceneEncoderFn, with_flow_loss: bool = True,
                generator: torch.Generator | None = None) -> WorldTerms | None:
    """z_w(t), z_w(t + delta) and the world model's terms of every mode; None without a world model.

    Args:
        world_model: the run's world model (``model/world_models.py``), or None (vanilla).
        features: the world features (None: the planner's scene queries).
        config: the run's config (the world_model section).
        batch: the batch (images, next_images, next_valid).
        output: the planner's output of ``batch``.
        encode_scene: the planner's scene encoder (the target of ``features: scene``).
        with_flow_loss: also compute L_flow (training); diagnostics skip it.
        generator: for the world model's noise (L_flow's eps and s, an anchor rollout's eps); None uses the
            global RNG.
    """
    if world_model is None:
        return None
    inputs = world_inputs(features, config.world_model, batch, output, encode_scene)
    return world_model.terms(inputs, with_flow_loss, generator)


def loss_terms(config: Config, batch: Batch, terms: WorldTerms, selected: Tensor,
               closest: Tensor) -> tuple[Tensor, Tensor | None]:
    """L_rec and L_flow of the loss (scalars; L_flow None for a world model that gives none), per ``loss_modes``.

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
