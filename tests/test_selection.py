"""Stability-aware selection: hand-computed criteria, their argmin, and no gradient through n*."""

from __future__ import annotations

import math

import pytest
import torch

from dynflowdrive.config import ConfigError, load_config
from dynflowdrive.losses import closest_mode, score_loss
from dynflowdrive.model.world_models import check_world_model
from dynflowdrive.selection import reconstruction_error, selection_criterion, trajectory_error, winner_mode

# B = 2 samples, M = 3 modes
TRAJECTORY = torch.tensor([[1.0, 1.2, 3.0], [0.5, 0.6, 0.7]])
RECONSTRUCTION = torch.tensor([[0.9, 0.1, 0.0], [0.0, 0.0, 0.5]])
STABILITY = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.5, 0.0]])
WEIGHTS = {"traj_weight": 1.0, "rec_weight": 1.0, "stability_weight": 0.5}


def criterion(name: str, world_valid: torch.Tensor | None = None) -> torch.Tensor:
    return selection_criterion(name, TRAJECTORY, RECONSTRUCTION, STABILITY, world_valid, **WEIGHTS)


@pytest.mark.parametrize(("name", "values", "winner"), [
    ("none", [[1.0, 1.2, 3.0], [0.5, 0.6, 0.7]], [0, 0]),
    ("l2", [[1.0, 1.2, 3.0], [0.5, 0.6, 0.7]], [0, 0]),
    ("l2_rec", [[1.9, 1.3, 3.0], [0.5, 0.6, 1.2]], [1, 0]),
    ("l2_rec_stability", [[1.9, 1.3, 3.0], [1.5, 0.85, 1.2]], [1, 1]),
])
def test_hand_computed_criteria_and_argmin(name, values, winner):
    values_got = criterion(name)
    assert values_got.tolist() == [pytest.approx(row) for row in values]
    assert winner_mode(values_got).tolist() == winner


def test_weights_scale_the_terms():
    values = selection_criterion("l2_rec_stability", TRAJECTORY, RECONSTRUCTION, STABILITY,
                                 traj_weight=2.0, rec_weight=0.0, stability_weight=1.0)
    assert values.tolist() == [pytest.approx([2.0, 2.4, 6.0]), pytest.approx([3.0, 1.7, 1.4])]
    assert winner_mode(values).tolist() == [0, 2]


def test_samples_without_world_target_select_by_trajectory_only():
    values = criterion("l2_rec_stability", world_valid=torch.tensor([True, False]))
    assert values.tolist() == [pytest.approx([1.9, 1.3, 3.0]), pytest.approx([0.5, 0.6, 0.7])]
    assert winner_mode(values).tolist() == [1, 0]


def test_missing_terms_are_errors():
    with pytest.raises(ValueError, match="criterion 'l2_rec' needs reconstruction, got None"):
        selection_criterion("l2_rec", TRAJECTORY)
    with pytest.raises(ValueError, match="criterion 'l2_rec_stability' needs stability, got None"):
        selection_criterion("l2_rec_stability", TRAJECTORY, RECONSTRUCTION)
    with pytest.raises(ValueError, match=r"stability must be \(B, M\) = \(2, 3\), got \(3,\)"):
        selection_criterion("l2_rec_stability", TRAJECTORY, RECONSTRUCTION, STABILITY[0])
    with pytest.raises(ValueError, match="criterion must be one of none, l2, l2_rec, l2_rec_stability"):
        selection_criterion("l1", TRAJECTORY)


def hand_trajectories() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """B=2 copies of two modes over T=2 steps; sample 1 masks the first step."""
    gt = torch.tensor([[[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]]).repeat(2, 1, 1)  # (B=2, T=2, 3)
    mode_a = torch.tensor([[1.0, 1.0, 0.0], [2.0, 0.0, 2 * math.pi - 0.3]])  # y off by 1 at step 1, yaw -0.3 wrapped
    mode_b = torch.tensor([[4.0, 4.0, 0.0], [2.0, 0.0, 0.0]])  # (3, 4) off at step 1: 5 m
    trajectories = torch.stack([mode_a, mode_b])[None].repeat(2, 1, 1, 1)  # (B=2, M=2, T=2, 3)
    mask = torch.tensor([[True, True], [False, True]])
    return trajectories, gt, mask


def test_trajectory_error_l2_and_l1_by_hand():
    trajectories, gt, mask = hand_trajectories()
    l2 = trajectory_error(trajectories, gt, mask, "l2")
    assert l2.tolist() == [pytest.approx([0.5, 2.5]), pytest.approx([0.0, 0.0])]
    l1 = trajectory_error(trajectories, gt, mask, "l1")
    # mode a: step 1 (0 + 1 + 0)/3, step 2 (0 + 0 + 0.3)/3 -> mean 1.3/6; mode b: (3 + 4 + 0)/3 and 0 -> 7/6
    assert l1.tolist() == [pytest.approx([1.3 / 6, 7 / 6], abs=1e-6), pytest.approx([0.3 / 3, 0.0], abs=1e-6)]
    assert torch.equal(winner_mode(selection_criterion("none", l2)), closest_mode(trajectories, gt, mask))


def test_reconstruction_error_by_hand():
    target = torch.zeros(1, 2, 2)  # (B=1, N=2, D=2)
    predicted = torch.tensor([[[[1.0, 1.0], [1.0, 1.0]], [[2.0, 0.0], [0.0, 0.0]]]])  # (B=1, M=2, N, D)
    assert reconstruction_error(predicted, target).tolist() == [[1.0, 1.0]]
    with pytest.raises(ValueError, match=r"predicted must be \(B, M, N, D\)"):
        reconstruction_error(predicted[0], target)


def test_no_gradient_through_the_winner():
    reconstruction = RECONSTRUCTION.clone().requires_grad_(True)
    stability = STABILITY.clone().requires_grad_(True)
    values = selection_criterion("l2_rec_stability", TRAJECTORY, reconstruction, stability, **WEIGHTS)
    assert values.requires_grad
    winner = winner_mode(values)
    assert not winner.requires_grad and winner.grad_fn is None and winner.dtype == torch.int64
    scores = torch.zeros(2, 3, requires_grad=True)
    score_loss(scores, winner).backward()
    assert scores.grad is not None and scores.grad.abs().sum() > 0
    assert reconstruction.grad is None and stability.grad is None


def test_config_checks_the_criterion_against_the_world_model():
    assert load_config(None, ["world_model.kind=flow", "selection.criterion=l2_rec_stability"]).selection.criterion \
        == "l2_rec_stability"
    with pytest.raises(ConfigError,
                       match="override selection.criterion=l2_rec: selection.criterion 'l2_rec' needs a world model"):
        load_config(None, ["selection.criterion=l2_rec"])
    with pytest.raises(ConfigError, match="'l2_rec_stability' needs world_model.kind 'flow'"):  # what static declares
        check_world_model(load_config(None, ["world_model.kind=static", "selection.criterion=l2_rec_stability"]))
    with pytest.raises(ConfigError, match="unknown key world_model.num_step "):
        load_config(None, ["world_model.num_step=3"])
    with pytest.raises(ConfigError, match="world_model.target must be one of 'displacement', 'velocity', got 'noise'"):
        load_config(None, ["world_model.target=noise"])
    with pytest.raises(ConfigError, match="world_model.num_steps must be >= 1, got 0"):
        load_config(None, ["world_model.num_steps=0"])
