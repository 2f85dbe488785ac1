"""Stability-aware multi-mode selection (docs/design.md section 4, paper eq. 14), as pure functions.

Per mode n of a sample: C_n = lambda_traj L_traj,n + lambda_rec L_rec,n + lambda_theta S_n, and the mode
n* = argmin_n C_n supervises the score head (no gradient through the argmin). The paper's ablation of the
selection criteria is the ``criterion`` argument:

- ``none``: no world-model term; the trajectory error alone decides. With the ``l2`` metric this is the
  vanilla planner's rule (``losses.closest_mode``); in this multi-mode planner it selects the same mode as ``l2``;
- ``l2``: C = lambda_traj L_traj;
- ``l2_rec``: + lambda_rec L_rec (needs a world model's predicted latents);
- ``l2_rec_stability``: + lambda_theta S (needs the flow's velocities).

Samples without a world-model target (no frame at t + delta) drop the reconstruction and stability terms
and are selected by trajectory error alone.

Dimensions: B batch, M modes, T waypoints, N latent tokens, D latent width. Poses are (x, y, yaw) in the
ego frame at t, metres and radians.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from dynflowdrive.config import CRITERIA, Criterion
from dynflowdrive.losses import trajectory_distance, wrap_angle


def trajectory_error(trajectories: Tensor, gt: Tensor, mask: Tensor, metric: Literal["l2", "l1"] = "l2") -> Tensor:
    """L_traj,n: each mode's error against the GT over the valid steps.

    Args:
        trajectories: (B, M, T, 3) predicted poses.
        gt: (B, T, 3) GT poses.
        mask: (B, T) bool, True at valid steps.
        metric: ``l2``, the mean Euclidean distance of (x, y) (ADE, metres); or ``l1``, the mean absolute
            error of x, y and the wrapped yaw (the L_traj loss's form).
    Returns:
        (B, M); 0 for a sample without valid steps.
    """
    if metric == "l2":
        return trajectory_distance(trajectories, gt, mask)
    if metric != "l1":
        raise ValueError(f"metric must be 'l2' or 'l1', got {metric!r}")
    shapes_ok = trajectories.ndim == 4 and trajectories.shape[-1] == 3 and mask.shape == gt.shape[:2]
    if not shapes_ok or gt.shape != (len(trajectories), *trajectories.shape[2:]):
        raise ValueError(f"trajectories, gt, mask must be (B, M, T, 3), (B, T, 3), (B, T), got "
                         f"{tuple(trajectories.shape)}, {tuple(gt.shape)}, {tuple(mask.shape)}")
    error = trajectories - gt[:, None]  # (B, M, T, 3)
    error = torch.cat([error[..., :2], wrap_angle(error[..., 2:])], dim=-1).abs().mean(dim=-1)  # (B, M, T)
    weight = mask[:, None, :].to(error.dtype)  # (B, 1, T)
    return (error * weight).sum(-1) / weight.sum(-1).clamp(min=1.0)


def reconstruction_error(predicted: Tensor, target: Tensor) -> Tensor:
    """L_rec,n: mean squared error of each mode's predicted next latent against z_w(t+1).

    Args:
        predicted: (B, M, N, D) a world model's z_hat(t+1) per mode.
        target: (B, N, D) z_w(t+1), or (B, M, N, D) one per mode (counterfactual futures).
    Returns:
        (B, M) mean over tokens and channels.
    """
    if target.ndim == 4 and predicted.shape == target.shape:
        return (predicted - target).pow(2).mean(dim=(2, 3))
    if predicted.ndim != 4 or target.ndim != 3 or predicted.shape[:1] + predicted.shape[2:] != target.shape:
        raise ValueError(f"predicted must be (B, M, N, D) and target (B, N, D) or (B, M, N, D) alike, got "
                         f"{tuple(predicted.shape)} and {tuple(target.shape)}")
    return (predicted - target[:, None]).pow(2).mean(dim=(2, 3))


def _check_term(name: str, value: Tensor | None, like: Tensor, criterion: str) -> Tensor:
    if value is None:
        raise ValueError(f"criterion {criterion!r} needs {name}, got None")
    if value.shape != like.shape:
        raise ValueError(f"{name} must be (B, M) = {tuple(like.shape)}, got {tuple(value.shape)}")
    return value


def spread_normalised(term: Tensor, trajectory: Tensor, eps: float = 1e-12) -> Tensor:
    """A world term (B, M) in units of the sample's trajectory-error spread: centred across its modes, divided
    by its std there and multiplied by the std of ``trajectory`` (B, M) across the same modes."""
    centred = term - term.mean(dim=1, keepdim=True)
    return centred / term.std(dim=1, keepdim=True, correction=0).clamp(min=eps) * trajectory.std(
        dim=1, keepdim=True, correction=0)


def selection_criterion(criterion: Criterion, trajectory: Tensor, reconstruction: Tensor | None = None,
                        stability: Tensor | None = None, world_valid: Tensor | None = None, *,
                        traj_weight: float = 1.0, rec_weight: float = 1.0, stability_weight: float = 1.0,
                        normalise: Literal["none", "spread"] = "none") -> Tensor:
    """C_n per sample and mode (eq. 14).

    Args:
        criterion: which terms enter, see the module docstring.
        trajectory: (B, M) L_traj,n from :func:`trajectory_error`.
        reconstruction: (B, M) L_rec,n from :func:`reconstruction_error`; needed from ``l2_rec`` on.
        stability: (B, M) S_n in radians (``flow.stability``); needed for ``l2_rec_stability``.
        world_valid: optional (B,) bool, False where the sample has no world-model target.
        traj_weight: lambda_traj (``none`` ignores it).
        rec_weight: lambda_rec.
        stability_weight: lambda_theta.
        normalise: ``spread`` puts L_rec and S in units of the sample's L_traj spread first
            (:func:`spread_normalised`), so the weights count in typical mode gaps; ``none`` takes them as they are.
    Returns:
        (B, M) criterion values, lower is better.
    """
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {', '.join(CRITERIA)}, got {criterion!r}")
    if trajectory.ndim != 2:
        raise ValueError(f"trajectory must be (B, M), got {tuple(trajectory.shape)}")
    if criterion == "none":
        return trajectory
    values = traj_weight * trajectory
    world = torch.zeros_like(trajectory)
    if normalise not in ("none", "spread"):
        raise ValueError(f"normalise must be 'none' or 'spread', got {normalise!r}")

    def scaled(term: Tensor) -> Tensor:
        return spread_normalised(term, trajectory) if normalise == "spread" else term

    if criterion in ("l2_rec", "l2_rec_stability"):
        world = world + rec_weight * scaled(_check_term("reconstruction", reconstruction, trajectory, criterion))
    if criterion == "l2_rec_stability":
        world = world + stability_weight * scaled(_check_term("stability", stability, trajectory, criterion))
    if world_valid is not None:
        if world_valid.shape != trajectory.shape[:1]:
            raise ValueError(f"world_valid must be (B,) with B={trajectory.shape[0]}, got {tuple(world_valid.shape)}")
        world = torch.where(world_valid[:, None], world, torch.zeros_like(world))
    return values + world


def winner_mode(criterion_values: Tensor) -> Tensor:
    """n* = argmin_n C_n, without gradient.

    Args:
        criterion_values: (B, M) from :func:`selection_criterion`.
    Returns:
        (B,) int64 mode index (the first one on ties).
    """
    if criterion_values.ndim != 2:
        raise ValueError(f"criterion_values must be (B, M), got {tuple(criterion_values.shape)}")
    with torch.no_grad():
        return criterion_values.detach().argmin(dim=1)
