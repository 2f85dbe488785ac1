"""Training losses of the planner (docs/design.md section 4, paper eq. 7), as pure functions.

The vanilla objective (no world model): L = L_traj + lambda_score L_score, where L_traj is the L1 error of
the winner mode, the mode closest to the GT over the valid steps, and L_score the cross-entropy of the
command's N scores against that mode. The world-model terms and the stability-aware winner n* plug into
the same functions: :func:`winner_l1` and :func:`score_loss` take the winner as an argument;
:func:`world_model_term` reduces L_rec / L_flow over modes and samples, :func:`total_loss` adds them up
(docs/design.md section 4: L = L_traj + lambda_score L_score + lambda_rec L_rec + lambda_flow L_flow).

Dimensions: B batch, M modes, T waypoints. Poses are (x, y, yaw) in the ego frame at t, metres and radians.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torch.nn import functional as F


def _check_trajectories(trajectories: Tensor, gt: Tensor, mask: Tensor) -> None:
    if trajectories.ndim != 4 or trajectories.shape[-1] != 3:
        raise ValueError(f"trajectories must be (B, M, T, 3), got {tuple(trajectories.shape)}")
    batch, _, steps, _ = trajectories.shape
    if gt.shape != (batch, steps, 3):
        raise ValueError(f"gt must be (B, T, 3) = ({batch}, {steps}, 3), got {tuple(gt.shape)}")
    if mask.shape != (batch, steps):
        raise ValueError(f"mask must be (B, T) = ({batch}, {steps}), got {tuple(mask.shape)}")


def wrap_angle(angle: Tensor) -> Tensor:
    """Angles mapped to [-pi, pi)."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def trajectory_distance(trajectories: Tensor, gt: Tensor, mask: Tensor) -> Tensor:
    """Mean L2 distance of the (x, y) waypoints to the GT over the valid steps (ADE), per mode.

    Args:
        trajectories: (B, M, T, 3) predicted poses.
        gt: (B, T, 3) GT poses.
        mask: (B, T) bool, True at valid steps.
    Returns:
        (B, M) metres; 0 for a sample without valid steps.
    """
    _check_trajectories(trajectories, gt, mask)
    distance = (trajectories[..., :2] - gt[:, None, :, :2]).norm(dim=-1)  # (B, M, T)
    weight = mask[:, None, :].to(distance.dtype)  # (B, 1, T)
    return (distance * weight).sum(-1) / weight.sum(-1).clamp(min=1.0)


def closest_mode(trajectories: Tensor, gt: Tensor, mask: Tensor) -> Tensor:
    """(B,) int64 index of the mode with the smallest :func:`trajectory_distance` (no gradient)."""
    with torch.no_grad():
        return trajectory_distance(trajectories, gt, mask).argmin(dim=1)


def winner_l1(trajectories: Tensor, gt: Tensor, mask: Tensor, winner: Tensor) -> Tensor:
    """L1 error of the winner mode: mean over the valid steps of the batch and the x, y, yaw components.

    The yaw difference is wrapped to [-pi, pi) first.

    Args:
        trajectories: (B, M, T, 3).
        gt: (B, T, 3).
        mask: (B, T) bool.
        winner: (B,) int64 mode index per sample.
    Returns:
        Scalar, metres / radians; 0 when no step is valid.
    """
    _check_trajectories(trajectories, gt, mask)
    if winner.shape != trajectories.shape[:1]:
        raise ValueError(f"winner must be (B,) with B={trajectories.shape[0]}, got {tuple(winner.shape)}")
    chosen = trajectories[torch.arange(len(winner), device=winner.device), winner]  # (B, T, 3)
    error = chosen - gt
    error = torch.cat([error[..., :2], wrap_angle(error[..., 2:])], dim=-1).abs()  # (B, T, 3)
    weight = mask[..., None].to(error.dtype)  # (B, T, 1)
    return (error * weight).sum() / (weight.sum() * 3).clamp(min=1.0)


def score_loss(scores: Tensor, winner: Tensor, valid: Tensor | None = None) -> Tensor:
    """Cross-entropy of the mode scores against the winner mode, averaged over the valid samples.

    Args:
        scores: (B, M) logits.
        winner: (B,) int64 target mode, or (B, M) a target distribution over the modes (soft targets).
        valid: optional (B,) bool; samples without a valid GT step should not teach the score head.
    Returns:
        Scalar; 0 when no sample is valid.
    """
    if scores.ndim != 2 or winner.shape not in (scores.shape[:1], scores.shape):
        raise ValueError(f"scores must be (B, M) and winner (B,) or (B, M), got {tuple(scores.shape)} and "
                         f"{tuple(winner.shape)}")
    target = winner if winner.ndim == 1 else winner.float()  # an index, or a probability per mode
    per_sample = F.cross_entropy(scores.float(), target, reduction="none")  # (B,)
    if valid is None:
        return per_sample.mean()
    weight = valid.to(per_sample.dtype)
    return (per_sample * weight).sum() / weight.sum().clamp(min=1.0)


def score_regression(scores: Tensor, criterion: Tensor, valid: Tensor) -> Tensor:
    """L_score with ``loss.score_target: criterion``: the smooth-L1 error of -score against each mode's
    criterion C_n (no gradient into C_n), averaged over the modes and the valid samples.

    The highest score then marks the mode with the least expected criterion (for the vanilla rule, the least
    expected ADE), where the cross-entropy marks the mode most often exactly the winner.

    Args:
        scores: (B, M) the score head's outputs.
        criterion: (B, M) C_n of each mode (lower is better).
        valid: (B,) bool; the other samples contribute nothing.
    Returns:
        Scalar; 0 when no sample is valid.
    """
    if scores.ndim != 2 or criterion.shape != scores.shape or valid.shape != scores.shape[:1]:
        raise ValueError(f"scores and criterion must be (B, M) and valid (B,), got {tuple(scores.shape)}, "
                         f"{tuple(criterion.shape)} and {tuple(valid.shape)}")
    per_sample = F.smooth_l1_loss(-scores.float(), criterion.detach().float(), reduction="none").mean(dim=1)
    per_sample = torch.where(valid, per_sample, torch.zeros_like(per_sample))
    return per_sample.sum() / valid.sum().clamp(min=1).to(per_sample.dtype)


def world_model_term(per_mode: Tensor, valid: Tensor, winner: Tensor | None = None) -> Tensor:
    """L_rec or L_flow of a batch: per sample the mean over modes (or the winner's value), then the mean
    over the samples that have a world-model target.

    Args:
        per_mode: (B, M) the term per sample and mode (``selection.reconstruction_error``,
            ``FlowWorldModel.flow_loss``).
        valid: (B,) bool, ``batch.next_valid``; the other samples contribute nothing (not even gradient).
        winner: optional (B,) int64; given, only that mode of each sample counts (``loss_modes: winner``).
    Returns:
        Scalar; 0 when no sample is valid.
    """
    if per_mode.ndim != 2 or valid.shape != per_mode.shape[:1]:
        raise ValueError(f"per_mode must be (B, M) and valid (B,), got {tuple(per_mode.shape)} and "
                         f"{tuple(valid.shape)}")
    if winner is None:
        per_sample = per_mode.mean(dim=1)  # (B,)
    else:
        if winner.shape != valid.shape:
            raise ValueError(f"winner must be (B,) with B={len(valid)}, got {tuple(winner.shape)}")
        per_sample = per_mode.gather(1, winner[:, None])[:, 0]  # (B,)
    # where, not a multiplication: a non-finite value of an invalid sample must not leak in as NaN
    per_sample = torch.where(valid, per_sample, torch.zeros_like(per_sample))
    return per_sample.sum() / valid.sum().clamp(min=1).to(per_sample.dtype)


def total_loss(trajectory: Tensor, score: Tensor, reconstruction: Tensor, flow: Tensor, score_weight: float,
               rec_weight: float, flow_weight: float) -> Tensor:
    """L = L_traj + lambda_score L_score + lambda_rec L_rec + lambda_flow L_flow (paper defaults 0.5 / 0.2 / 0.1).

    Args:
        trajectory: scalar L_traj (:func:`winner_l1`).
        score: scalar L_score (:func:`score_loss`).
        reconstruction: scalar L_rec (:func:`world_model_term`), 0 without a world model.
        flow: scalar L_flow (:func:`world_model_term`), 0 without the flow world model.
        score_weight: lambda_score.
        rec_weight: lambda_rec.
        flow_weight: lambda_flow.
    Returns:
        Scalar.
    """
    return trajectory + score_weight * score + rec_weight * reconstruction + flow_weight * flow
