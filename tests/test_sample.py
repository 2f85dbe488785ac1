"""The canonical Sample and Batch check shapes and dtypes, naming the field and what they got."""

from __future__ import annotations

import numpy as np
import pytest

from dynflowdrive.data.sample import Sample, collate, command_from_trajectory


def _fields(V=2, T=6, A=4, H=16, W=24):
    return dict(
        images=np.zeros((V, 3, H, W), np.uint8), next_images=np.zeros((V, 3, H, W), np.uint8), next_valid=True,
        intrinsics=np.zeros((V, 3, 3), np.float32), extrinsics=np.zeros((V, 4, 4), np.float32), command=2,
        ego_status=np.zeros(5, np.float32), gt_trajectory=np.zeros((T, 3), np.float32),
        gt_trajectory_mask=np.ones(T, bool), agent_boxes=np.zeros((A, 5), np.float32),
        agent_types=np.zeros(A, np.int64), agent_mask=np.zeros(A, bool),
        agent_boxes_future=np.zeros((T, A, 5), np.float32), agent_future_mask=np.zeros((T, A), bool),
        drivable_area=np.zeros((8, 8), bool), route=np.zeros((5, 2), np.float32))


def test_command_rule():
    xy = np.zeros((6, 2))
    for y, command in ((-2.0, 0), (-1.99, 2), (1.99, 2), (2.0, 1)):
        xy[-1, 1] = y
        assert command_from_trajectory(xy) == command


def test_bad_shapes_and_dtypes_name_the_field():
    with pytest.raises(ValueError, match=r"gt_trajectory must be \(T, 3\) as \(x, y, yaw\), got \(6, 2\)"):
        Sample(**{**_fields(), "gt_trajectory": np.zeros((6, 2), np.float32)})
    with pytest.raises(ValueError, match=r"next_images must be .* with V=2, got \(3, 3, 16, 24\)"):
        Sample(**{**_fields(), "next_images": np.zeros((3, 3, 16, 24), np.uint8)})
    with pytest.raises(TypeError, match=r"images must have dtype uint8, got float32"):
        Sample(**{**_fields(), "images": np.zeros((2, 3, 16, 24), np.float32)})
    with pytest.raises(ValueError, match=r"agent_boxes_future must be \(T, A, 5\) with T=6"):
        Sample(**{**_fields(), "agent_boxes_future": np.zeros((5, 4, 5), np.float32)})
    with pytest.raises(ValueError, match=r"command must be 0 \(right\), 1 \(left\) or 2 \(straight\), got 3"):
        Sample(**{**_fields(), "command": 3})


def test_collate_stacks_and_rejects_mixed_sizes():
    batch = collate([Sample(**_fields()), Sample(**_fields())])
    assert tuple(batch.images.shape) == (2, 2, 3, 16, 24) and batch.command.tolist() == [2, 2]
    assert len(batch) == 2 and batch.lidar_bev is None
    with pytest.raises(ValueError, match=r"agent_boxes has different shapes across the batch"):
        collate([Sample(**_fields(A=4)), Sample(**_fields(A=5))])


def test_prev_images_are_optional_and_must_match_images():
    sample = Sample(**_fields(), prev_images=np.ones((2, 3, 16, 24), np.uint8))
    batch = collate([sample, sample])
    assert tuple(batch.prev_images.shape) == (2, 2, 3, 16, 24) and int(batch.prev_images.max()) == 1
    with pytest.raises(ValueError, match=r"prev_images must be \(V, 3, H, W\) uint8 like images, got \(2, 3, 8, 24\)"):
        Sample(**_fields(), prev_images=np.ones((2, 3, 8, 24), np.uint8))
    with pytest.raises(ValueError, match="prev_images is present in some samples of the batch but not in others"):
        collate([sample, Sample(**_fields())])
