"""The vanilla planner losses on hand-built trajectories whose values are worked out here."""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

from dynflowdrive.losses import (
    closest_mode,
    score_loss,
    score_regression,
    total_loss,
    trajectory_distance,
    winner_l1,
    wrap_angle,
)


def vanilla_loss(trajectories: Tensor, scores: Tensor, gt: Tensor, mask: Tensor,
                 score_weight: float) -> dict[str, Tensor]:
    """The vanilla planner's objective as training composes it: L1 on the closest mode + weighted score CE.

    Args:
        trajectories: (B, M, T, 3) the command's modes.
        scores: (B, M) their logits.
        gt: (B, T, 3).
        mask: (B, T) bool.
        score_weight: lambda_score.
    Returns:
        loss (total), trajectory (L_traj), score (L_score): scalars; winner: (B,) int64.
    """
    winner = closest_mode(trajectories, gt, mask)
    trajectory = winner_l1(trajectories, gt, mask, winner)
    score = score_loss(scores, winner, valid=mask.any(dim=1))
    zero = torch.zeros(())
    return {"loss": total_loss(trajectory, score, zero, zero, score_weight, 0.2, 0.1), "trajectory": trajectory,
            "score": score, "winner": winner}


def straight(offset_x: float = 0.0, offset_y: float = 0.0, steps: int = 4) -> torch.Tensor:
    """(T, 3) poses x = k + offset_x, y = offset_y, yaw 0."""
    t = torch.arange(1, steps + 1, dtype=torch.float32)
    return torch.stack([t + offset_x, torch.full_like(t, offset_y), torch.zeros_like(t)], dim=1)


def test_distance_is_mean_l2_over_valid_steps():
    gt = straight()[None]  # (1, T, 3)
    modes = torch.stack([straight(3.0, 4.0), straight(), straight(0.0, 1.0)])[None]  # (1, 3, T, 3)
    mask = torch.ones(1, 4, dtype=torch.bool)
    assert trajectory_distance(modes, gt, mask).tolist() == [[5.0, 0.0, 1.0]]
    # a mode that is wrong only at masked steps has no error; a sample without valid steps reads 0
    wrong_late = straight()
    wrong_late[2:, 1] = 10.0
    mask = torch.tensor([[True, True, False, False], [False, False, False, False]])
    modes = torch.stack([wrong_late, straight(0.0, 2.0)])[None].expand(2, -1, -1, -1)
    assert trajectory_distance(modes, gt.expand(2, -1, -1), mask).tolist() == [[0.0, 2.0], [0.0, 0.0]]


def test_closest_mode_picks_the_smallest_distance():
    gt = straight()[None].expand(2, -1, -1)
    modes = torch.stack([torch.stack([straight(0, 2), straight(0, 1), straight(0, -3)]),
                         torch.stack([straight(0, 2), straight(0, 1), straight(0, -0.5)])])  # (2, 3, T, 3)
    assert closest_mode(modes, gt, torch.ones(2, 4, dtype=torch.bool)).tolist() == [1, 2]


def test_winner_l1_by_hand():
    gt = straight()[None]
    winner_mode = straight(1.0, -2.0)  # |dx| = 1, |dy| = 2, yaw 0.3
    winner_mode[:, 2] = 0.3
    modes = torch.stack([straight(50.0), winner_mode])[None]
    mask = torch.ones(1, 4, dtype=torch.bool)
    loss = winner_l1(modes, gt, mask, torch.tensor([1]))
    assert loss.item() == pytest.approx((1 + 2 + 0.3) / 3)
    # only valid steps count: the mean over 2 valid steps is the same here; other modes never matter
    mask = torch.tensor([[True, False, True, False]])
    assert winner_l1(modes, gt, mask, torch.tensor([1])).item() == pytest.approx((1 + 2 + 0.3) / 3)
    assert winner_l1(modes, gt, torch.zeros(1, 4, dtype=torch.bool), torch.tensor([1])).item() == 0.0


def test_yaw_error_wraps_around_pi():
    assert wrap_angle(torch.tensor([math.pi + 0.1, -math.pi - 0.1, 0.5])).tolist() == pytest.approx(
        [-math.pi + 0.1, math.pi - 0.1, 0.5], abs=1e-6)
    gt = straight()[None]
    gt[..., 2] = -math.pi + 0.1
    mode = straight()
    mode[:, 2] = math.pi - 0.1  # 0.2 rad away across the cut, not 2 pi - 0.2
    loss = winner_l1(mode[None, None], gt, torch.ones(1, 4, dtype=torch.bool), torch.tensor([0]))
    assert loss.item() == pytest.approx(0.2 / 3, abs=1e-6)


def test_score_loss_is_cross_entropy_over_valid_samples():
    uniform = torch.zeros(2, 4)
    assert score_loss(uniform, torch.tensor([0, 3])).item() == pytest.approx(math.log(4))
    sure = torch.tensor([[2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    winner = torch.tensor([0, 2])
    expected_first = math.log(1 + 3 * math.exp(-2))
    assert score_loss(sure, winner, valid=torch.tensor([True, False])).item() == pytest.approx(expected_first)
    assert score_loss(sure, winner, valid=torch.tensor([False, False])).item() == 0.0


def test_score_regression_by_hand():
    scores = torch.tensor([[-1.0, -3.0], [0.0, 0.0]], requires_grad=True)
    criterion = torch.tensor([[1.0, 2.5], [9.0, 9.0]])
    # sample 0: -score - C = 0 and 0.5 -> smooth L1 0 and 0.5 * 0.5^2; sample 1 is not valid
    loss = score_regression(scores, criterion, torch.tensor([True, False]))
    assert loss.item() == pytest.approx((0 + 0.125) / 2)
    loss.backward()
    torch.testing.assert_close(scores.grad, torch.tensor([[0.0, -0.25], [0.0, 0.0]]))  # of 0.5 (-s - C)^2 / 2
    assert score_regression(scores, criterion, torch.tensor([False, False])).item() == 0.0
    with pytest.raises(ValueError, match=r"criterion must be \(B, M\)"):
        score_regression(scores, criterion[:, :1], torch.tensor([True, True]))


def test_vanilla_loss_trains_only_the_closest_mode_and_targets_its_score():
    gt = straight()[None]
    modes = torch.stack([straight(0, 3), straight(0, 1), straight(0, -2)])[None].requires_grad_(True)
    scores = torch.zeros(1, 3, requires_grad=True)
    mask = torch.ones(1, 4, dtype=torch.bool)
    losses = vanilla_loss(modes, scores, gt, mask, score_weight=0.5)
    assert losses["winner"].tolist() == [1]
    assert losses["trajectory"].item() == pytest.approx(1 / 3)  # |dy| = 1 on one of three components
    assert losses["score"].item() == pytest.approx(math.log(3))
    assert losses["loss"].item() == pytest.approx(1 / 3 + 0.5 * math.log(3))
    losses["loss"].backward()
    assert modes.grad[0, [0, 2]].abs().sum().item() == 0.0
    assert modes.grad[0, 1, :, 1].tolist() == pytest.approx([1 / 12] * 4)  # d/dy of mean |dy| over 12 terms
    assert scores.grad[0].tolist() == pytest.approx([0.5 / 3, -0.5 * 2 / 3, 0.5 / 3])


def test_shape_errors_name_the_argument():
    gt, mask = torch.zeros(4, 6, 3), torch.ones(4, 6, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"trajectories must be \(B, M, T, 3\), got \(4, 6, 3\)"):
        trajectory_distance(torch.zeros(4, 6, 3), gt, mask)
    with pytest.raises(ValueError, match=r"gt must be \(B, T, 3\) = \(4, 6, 3\), got \(4, 5, 3\)"):
        trajectory_distance(torch.zeros(4, 2, 6, 3), torch.zeros(4, 5, 3), mask)
    with pytest.raises(ValueError, match=r"mask must be \(B, T\)"):
        closest_mode(torch.zeros(4, 2, 6, 3), gt, mask[:, :3])
    with pytest.raises(ValueError, match=r"winner must be \(B,\)"):
        winner_l1(torch.zeros(4, 2, 6, 3), gt, mask, torch.zeros(3, dtype=torch.long))

