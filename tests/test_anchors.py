"""K-means anchors: centres of well-separated groups are the group means, files round-trip."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from dynflowdrive.config import ModelConfig
from dynflowdrive.model.anchors import (
    anchor_tensor,
    anchors_from_samples,
    compute_anchors,
    load_anchors,
    save_anchors,
)
from dynflowdrive.model.planner import build_planner
from tests.fakes import CueDataset

T = 4


def group(y_end: float, count: int, rng: np.random.Generator, yaw: float = 0.0) -> np.ndarray:
    """``count`` trajectories (count, T, 3) fanning to lateral offset ``y_end`` with +-0.1 m jitter."""
    t = np.arange(1, T + 1) / T
    base = np.stack([10 * t, y_end * t, np.full(T, yaw)], axis=1)  # (T, 3)
    jitter = rng.uniform(-0.1, 0.1, (count, T, 3))
    jitter -= jitter.mean(axis=0)  # the group mean is exactly ``base``
    jitter[..., 2] = 0.0  # and so is the circular mean of the yaw
    return base + jitter


def grouped_data(seed: int = 0) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Per command, three groups of 10 trajectories; returns trajectories, commands, group means."""
    rng = np.random.default_rng(seed)
    ends = {0: (-9.0, -6.0, -3.0), 1: (3.0, 6.0, 9.0), 2: (-1.0, 0.0, 1.0)}  # right, left, straight
    trajectories, commands, means = [], [], []
    for command, y_ends in ends.items():
        groups = [group(y, 10, rng) for y in y_ends]
        means.append(np.stack([g.mean(axis=0) for g in groups]))  # (3, T, 3), ordered by final y
        trajectories += groups
        commands += [np.full(10, command)] * 3
    return np.concatenate(trajectories), np.concatenate(commands), means


def test_per_command_centres_are_the_group_means_in_lateral_order():
    trajectories, commands, means = grouped_data()
    anchors = compute_anchors(trajectories, commands, modes=3, per_command=True, seed=0)
    assert anchors.shape == (3, 3, T, 3) and anchors.dtype == np.float32
    for command in range(3):
        np.testing.assert_allclose(anchors[command], means[command], atol=1e-5)


def test_global_centres_are_shared_by_all_commands_and_seeded():
    trajectories, commands, _ = grouped_data()
    anchors = compute_anchors(trajectories, commands, modes=9, per_command=False, seed=3)
    assert anchors.shape == (3, 9, T, 3)
    np.testing.assert_array_equal(anchors[0], anchors[1])
    np.testing.assert_array_equal(anchors[0], anchors[2])
    np.testing.assert_allclose(anchors[0, :, -1, 1], [-9, -6, -3, -1, 0, 1, 3, 6, 9], atol=1e-5)
    again = compute_anchors(trajectories, commands, modes=9, per_command=False, seed=3)
    np.testing.assert_array_equal(anchors, again)


def test_incomplete_trajectories_are_left_out():
    trajectories, commands, means = grouped_data()
    outlier = np.full((1, T, 3), 100.0)
    mask = np.ones((len(trajectories) + 1, T), bool)
    mask[-1, 2] = False  # the outlier's log ends early
    anchors = compute_anchors(np.concatenate([trajectories, outlier]), np.append(commands, 2), 3,
                              per_command=True, seed=0, mask=mask)
    np.testing.assert_allclose(anchors[2], means[2], atol=1e-5)


def test_yaw_is_averaged_on_the_circle():
    rng = np.random.default_rng(0)
    near_pi = np.concatenate([group(0.0, 5, rng, yaw=math.pi - 0.05), group(0.0, 5, rng, yaw=-math.pi + 0.05)])
    anchors = compute_anchors(near_pi, np.full(10, 2), modes=1, per_command=False, seed=0)
    assert abs(abs(anchors[0, 0, 0, 2]) - math.pi) < 1e-3  # the arithmetic mean would be 0


def test_too_few_trajectories_name_the_command():
    trajectories, commands, _ = grouped_data()
    keep = commands != 1
    keep[np.flatnonzero(commands == 1)[:2]] = True  # only 2 left turns
    with pytest.raises(ValueError, match=r"command 1 \(left\) has 2 complete trajectories, need at least modes=3"):
        compute_anchors(trajectories[keep], commands[keep], 3, per_command=True)
    with pytest.raises(ValueError, match=r"trajectories must be \(S, T, 3\), got \(30, 4\)"):
        compute_anchors(np.zeros((30, 4)), np.zeros(30), 3)


@pytest.mark.parametrize("suffix", [".safetensors", ".npy"])
def test_files_round_trip_with_metadata(tmp_path, suffix):
    samples = CueDataset(40, seed=0, views=1)
    anchors, metadata = anchors_from_samples(samples, modes=2, per_command=False, seed=0)
    assert metadata["trajectories"] == 40 and sum(metadata["per_command_counts"].values()) == 40
    path = save_anchors(tmp_path / f"anchors{suffix}", anchors, metadata)
    loaded, loaded_metadata = load_anchors(path)
    np.testing.assert_array_equal(loaded, anchors)
    assert loaded_metadata == metadata
    with pytest.raises(ValueError, match=r"must be \(Nm, N, T, 3\) = \(3, 6, 6, 3\) for model.num_modes=6"):
        anchor_tensor(path, modes=6, num_future=6)


def test_planner_uses_the_kmeans_file(tmp_path):
    rng = np.random.default_rng(0)
    anchors = rng.normal(size=(3, 2, 6, 3)).astype(np.float32)
    path = save_anchors(tmp_path / "anchors.safetensors", anchors, {"modes": 2})
    config = dataclasses.replace(ModelConfig(), anchors="kmeans", anchors_path=str(path), num_modes=2)
    planner = build_planner(config, num_future=6)
    torch.testing.assert_close(planner.decoder.anchors, torch.from_numpy(anchors))
    assert not planner.decoder.anchor_units.requires_grad  # fixed centres, not trained
