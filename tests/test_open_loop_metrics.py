"""Open-loop planning metrics (metrics.md, "Open loop") on cases worked out by hand.

Frames: inputs are ego frame (x forward, y left). The VAD grid maps a point to
col = round(2 x_right + 100), row = round(100 - 2 y_fwd) with x_right = -y_left, y_fwd = x_fwd; the ego
footprint at a trajectory point (x, y) covers rows trunc(200 - 2x - r0), r0 = 97..104, and columns
trunc(-2y + c0), c0 = 98..101.
"""

import re

import numpy as np
import pytest
import shapely
import torch

from dynflowdrive.metrics import OpenLoopAccumulator, format_metrics_table, planning_metrics
from dynflowdrive.metrics.open_loop import (
    PROTOCOLS,
    boxes_overlap,
    ego_box_poses,
    trajectory_heading,
    vad_collisions,
    vad_ego_footprint,
    vad_footprint_cells,
    vad_occupancy_grid,
)

STEPS = np.arange(1, 7, dtype=np.float64)  # k = 1..6


def straight(speed_per_step: float, y: float = 0.0) -> np.ndarray:
    """(6, 2) positions x = speed * k, constant lateral offset y."""
    return np.stack([speed_per_step * STEPS, np.full(6, y)], axis=-1)


def parked(x: float, y: float, length: float = 4.0, width: float = 1.8, yaw: float = 0.0) -> np.ndarray:
    """(6, 1, 5) one agent standing still at every future step."""
    return np.tile(np.array([x, y, length, width, yaw]), (6, 1, 1))


def batch(preds, gts, boxes, masks=None, valid=None):
    """Stack per-sample arrays into the planning_metrics arguments."""
    boxes = np.stack(boxes)
    masks = np.ones(boxes.shape[:3], bool) if masks is None else np.stack(masks)
    valid = np.ones(len(preds), bool) if valid is None else np.asarray(valid)
    return np.stack(preds), np.stack(gts), valid, boxes, masks


def random_scenes(num: int, num_agents: int, seed: int):
    """Plausible random scenes with agents close enough to the ego that collisions happen."""
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0.0, 6.0, num)  # metres per 0.5 s step
    heading = rng.normal(0.0, 0.1, num)[:, None] * STEPS
    steps = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[:, None, None]
    gt = np.cumsum(steps, axis=1)  # (B, 6, 2)
    pred = gt + rng.normal(0.0, 0.4, gt.shape) * STEPS[:, None]
    start = np.stack([rng.uniform(-5, 30, (num, num_agents)), rng.uniform(-8, 8, (num, num_agents))], -1)
    velocity = rng.normal(0.0, 1.5, (num, num_agents, 2))
    xy = start[:, None] + velocity[:, None] * STEPS[None, :, None, None]  # (B, 6, A, 2)
    size = np.stack([rng.uniform(0.5, 5.0, (num, num_agents)), rng.uniform(0.5, 2.2, (num, num_agents))], -1)
    yaw = rng.uniform(-np.pi, np.pi, (num, 6, num_agents, 1))
    boxes = np.concatenate([xy, np.broadcast_to(size[:, None], xy.shape), yaw], axis=-1)
    mask = rng.random((num, 6, num_agents)) < 0.8
    valid = rng.random(num) < 0.8
    command = rng.integers(0, 3, num)
    return pred, gt, valid, boxes, mask, command


def test_ego_footprint_is_the_32_cells_of_metrics_md():
    offsets = vad_ego_footprint()
    assert offsets.shape == (32, 2)
    expected = {(r, c) for r in range(97, 105) for c in range(98, 102)}
    assert set(map(tuple, offsets.tolist())) == expected


@pytest.mark.parametrize(
    ("ego", "rows", "cols"),
    [
        ((0.0, 0.0), range(96, 104), range(98, 102)),  # 200 - r0, c0
        # rows trunc(199.6 - r0) = 199 - r0, cols trunc(0.8 + c0) = c0: truncation, not rounding
        ((0.2, -0.4), range(95, 103), range(98, 102)),
        ((60.0, 0.0), range(0, 1), range(98, 102)),  # rows 80 - r0 < 0 are clipped onto row 0, not dropped
    ],
)
def test_ego_footprint_cells_truncate_and_clip(ego, rows, cols):
    # One tiny agent (0.1 m square) centred on each cell of a window around the expected cells; the ego
    # stands at `ego`, the GT far to the left. The cell (row, col) has its centre at
    # x_right = (col - 100) / 2, y_fwd = (100 - row) / 2, i.e. ego-frame x = y_fwd, y = -x_right.
    window_rows, window_cols = range(max(rows[0] - 5, 0), rows[-1] + 6), range(cols[0] - 5, cols[-1] + 6)
    cells = [(r, c) for r in window_rows for c in window_cols]
    boxes = np.stack([parked((100 - r) / 2, -(c - 100) / 2, 0.1, 0.1) for r, c in cells])
    pred = np.tile(ego, (len(cells), 6, 1))
    gt = np.tile([0.0, 40.0], (len(cells), 6, 1))
    hit = vad_collisions(pred, gt, boxes, np.ones((len(cells), 6, 1), bool))
    assert (hit == hit[:, :1]).all()  # the ego never moves
    covered = {cell for cell, h in zip(cells, hit[:, 0], strict=True) if h}
    assert covered == {(r, c) for r in rows for c in cols}


def test_frame_conversion_puts_left_agents_at_negative_x_right_columns():
    # Agent 5 m to the LEFT, 2 m long along x forward, 1 m wide: x_right in [-5.5, -4.5] -> cols 89..91,
    # y_fwd in [-1, 1] -> rows 98..102. Agent 10 m AHEAD, same size: cols 99..101, rows 78..82.
    boxes = np.zeros((6, 2, 5))
    boxes[:, 0] = [0.0, 5.0, 2.0, 1.0, 0.0]
    boxes[:, 1] = [10.0, 0.0, 2.0, 1.0, 0.0]
    mask = np.zeros((6, 2), bool)
    mask[0, 0] = mask[1, 1] = True
    grid = vad_occupancy_grid(boxes, mask)
    rows, cols = np.nonzero(grid[0])
    assert set(zip(rows.tolist(), cols.tolist(), strict=True)) == {
        (r, c) for r in range(98, 103) for c in range(89, 92)
    }
    rows, cols = np.nonzero(grid[1])
    assert set(zip(rows.tolist(), cols.tolist(), strict=True)) == {
        (r, c) for r in range(78, 83) for c in range(99, 102)
    }
    assert not grid[2:].any()  # masked steps are not drawn


def clip_case(car_x: float):
    """The ego drives 5 m per step at y = 0; the GT 0.5 m to its left; a 4 m x 1.8 m car parks at
    (car_x, -1.6), on the right.

    Grid: car x_right in [0.7, 2.5] -> cols 101..105; ego cols 98..101 (touch at col 101), GT (x_right =
    -0.5) cols 97..100 (never). Car x in [car_x - 2, car_x + 2]; ego at step k covers rows
    200 - 10k - (97..104). car_x = 15: car rows 66..74, ego step 3 rows 66..73, step 2 76..83, step 4
    56..63, so only step 3 collides. car_x = 20: car rows 56..64, only step 4.
    Polygon: ego box centre 5k + 0.5, x in [5k - 1.542, 5k + 2.542], y in [-0.925, 0.925]; car y in
    [-2.5, -0.7] overlaps, x overlaps only at step 3 (car_x = 15) or 4 (car_x = 20); the GT box,
    y in [-0.425, 1.425], never meets the car.
    """
    return batch([straight(5.0)], [straight(5.0, 0.5)], [parked(car_x, -1.6)])


@pytest.mark.parametrize("protocol", ["vad", "polygon"])
def test_clipping_a_parked_car_at_step_3_only(protocol):
    m = planning_metrics(*clip_case(15.0), protocol)
    # c = [0, 0, 1, 0, 0, 0]: 1 s = mean(c1, c2) = 0, 2 s = 1/4, 3 s = 1/6
    assert m["collision_1s"] == 0.0
    assert m["collision_2s"] == pytest.approx(25.0)
    assert m["collision_3s"] == pytest.approx(100 / 6)
    assert m["collision_avg"] == pytest.approx((0 + 25 + 100 / 6) / 3)
    assert m["l2_1s"] == m["l2_2s"] == m["l2_3s"] == m["l2_avg"] == pytest.approx(0.5)
    assert m["samples"] == 1


def test_stp3_collision_is_the_last_step_only():
    # step 3 is never a horizon's last step, step 4 is the 2 s one
    assert planning_metrics(*clip_case(15.0), "stp3")["collision_avg"] == 0.0
    m = planning_metrics(*clip_case(20.0), "stp3")
    assert (m["collision_1s"], m["collision_2s"], m["collision_3s"]) == (0.0, 100.0, 0.0)
    assert m["collision_avg"] == pytest.approx(100 / 3)
    vad = planning_metrics(*clip_case(20.0), "vad")
    assert (vad["collision_1s"], vad["collision_2s"]) == (0.0, 25.0)
    assert vad["collision_3s"] == pytest.approx(100 / 6)


@pytest.mark.parametrize("protocol", ["vad", "polygon"])
def test_gt_collision_counts_zero_but_stays_in_the_denominator(protocol):
    # Sample 0: pred and GT both drive through the car at step 3 -> c = 0 everywhere.
    # Sample 1: the clip case, c3 = 1. Means over 2 samples: 2 s = (0 + 1/4) / 2, 3 s = (0 + 1/6) / 2.
    data = batch(
        [straight(5.0), straight(5.0)], [straight(5.0), straight(5.0, 0.5)], [parked(15.0, -1.6)] * 2
    )
    m = planning_metrics(*data, protocol)
    assert m["samples"] == 2
    assert m["collision_1s"] == 0.0
    assert m["collision_2s"] == pytest.approx(12.5)
    assert m["collision_3s"] == pytest.approx(100 / 12)


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_invalid_samples_and_masked_agents_are_skipped(protocol):
    # Sample 0: the clip case. Sample 1: invalid, NaN GT, pred inside the car at every step.
    # Sample 2: the clip case with the car masked (and NaN) at step 3 -> c = 0.
    # Valid: 0 and 2, so 2 s = (1/4 + 0) / 2, 3 s = (1/6 + 0) / 2 on the averaged protocols.
    masked_box = parked(15.0, -1.6)
    masked_box[2] = np.nan
    mask_2 = np.ones((6, 1), bool)
    mask_2[2] = False
    data = batch(
        [straight(5.0), np.tile([15.0, -1.6], (6, 1)), straight(5.0)],
        [straight(5.0, 0.5), np.full((6, 2), np.nan), straight(5.0, 0.5)],
        [parked(15.0, -1.6), parked(15.0, -1.6), masked_box],
        masks=[np.ones((6, 1), bool), np.ones((6, 1), bool), mask_2],
        valid=[True, False, True],
    )
    m = planning_metrics(*data, protocol)
    assert m["samples"] == 2
    assert m["l2_avg"] == pytest.approx(0.5)
    expected = (0.0, 0.0, 0.0) if protocol == "stp3" else (0.0, 12.5, 100 / 12)
    assert (m["collision_1s"], m["collision_2s"], m["collision_3s"]) == pytest.approx(expected)


def test_no_valid_sample_gives_nan_and_zero_count():
    data = batch([straight(5.0)], [straight(5.0)], [parked(15.0, -1.6)], valid=[False])
    m = planning_metrics(*data, "vad")
    assert m["samples"] == 0 and np.isnan(m["l2_avg"]) and np.isnan(m["collision_avg"])


def test_l2_protocols_differ_as_computed_by_hand():
    # Sample 0: errors only at steps 2, 4, 6, of length 0.5, 1.0, 1.5 (3-4-5 triangles); d = [0, .5, 0, 1,
    # 0, 1.5]. VAD: 1 s = 0.5/2 = 0.25, 2 s = 1.5/4 = 0.375, 3 s = 3/6 = 0.5. Last step: 0.5, 1.0, 1.5.
    # Sample 1: no error. Means over both samples halve everything.
    gt = straight(1.0)
    pred = gt.copy()
    pred[[1, 3, 5]] += [[0.3, 0.4], [0.6, 0.8], [-0.9, 1.2]]
    data = batch([pred, gt], [gt, gt], [np.zeros((6, 0, 5))] * 2)
    vad, stp3, polygon = (planning_metrics(*data, p) for p in PROTOCOLS)
    assert (vad["l2_1s"], vad["l2_2s"], vad["l2_3s"]) == pytest.approx((0.125, 0.1875, 0.25))
    assert vad["l2_avg"] == pytest.approx(0.1875)
    assert (stp3["l2_1s"], stp3["l2_2s"], stp3["l2_3s"]) == pytest.approx((0.25, 0.5, 0.75))
    assert stp3["l2_avg"] == pytest.approx(0.5)
    for key in ("l2_1s", "l2_2s", "l2_3s"):
        assert polygon[key] == vad[key]
    assert vad["collision_avg"] == stp3["collision_avg"] == polygon["collision_avg"] == 0.0  # no agents


def test_polygon_box_turns_with_the_heading_while_the_vad_footprint_does_not():
    # The ego slides left, P_k = (0, 2k): heading pi/2 at every step, so its polygon box spans
    # x in [-0.925, 0.925], y in [2k - 1.542, 2k + 2.542]; the VAD footprint stays long along x.
    # Agent A, 0.4 m square at (1.5, 2k): grid cell (row 97, col 100 - 4k) lies in the footprint
    # (rows 96..103, cols 98 - 4k..101 - 4k), but x in [1.3, 1.7] misses the turned box.
    # Agent B at (0, 2k + 2.3): y in [2k + 2.1, 2k + 2.5] meets the turned box; its grid cols 95 - 4k,
    # 96 - 4k miss the footprint. The GT stands at the origin (heading 0) and meets neither.
    pred = np.stack([np.zeros(6), 2.0 * STEPS], -1)
    agent_a = np.stack([np.full(6, 1.5), 2.0 * STEPS, *np.tile([[0.4], [0.4], [0.0]], (1, 6))], -1)[:, None]
    agent_b = np.stack([np.zeros(6), 2.0 * STEPS + 2.3, *np.tile([[0.4], [0.4], [0.0]], (1, 6))], -1)[:, None]
    data = batch([pred, pred], [np.zeros((6, 2))] * 2, [agent_a, agent_b])
    per_sample = {p: [planning_metrics(*(x[[i]] for x in data), p) for i in range(2)] for p in PROTOCOLS}
    for p, expected_a, expected_b in (("vad", 100.0, 0.0), ("stp3", 100.0, 0.0), ("polygon", 0.0, 100.0)):
        for key in ("collision_1s", "collision_2s", "collision_3s"):
            assert per_sample[p][0][key] == pytest.approx(expected_a), (p, key)
            assert per_sample[p][1][key] == pytest.approx(expected_b), (p, key)


def test_heading_from_consecutive_positions_keeps_the_previous_one_when_standing():
    xy = np.array([[[1, 0], [2, 1], [2, 1], [2, 1.005], [1, 1.005], [1, 3]]], dtype=np.float64)
    expected = [0, np.pi / 4, np.pi / 4, np.pi / 4, np.pi, np.pi / 2]  # steps 3 and 4 keep pi/4
    np.testing.assert_allclose(trajectory_heading(xy)[0], expected)
    np.testing.assert_array_equal(trajectory_heading(np.zeros((1, 6, 2))), 0.0)
    centre, _ = ego_box_poses(xy)
    np.testing.assert_allclose(centre[0, 5], [1.0, 3.5])  # 0.5 m ahead along the heading


def test_grid_collisions_equal_drawing_every_box():
    # The fast path skips boxes far from both footprints; it must agree with the full occupancy grids.
    pred, gt, _, boxes, mask, _ = random_scenes(150, 10, seed=1)
    fast = vad_collisions(pred, gt, boxes, mask)
    reference = np.zeros_like(fast)
    for b in range(len(pred)):
        grid = vad_occupancy_grid(boxes[b], mask[b])  # (6, 200, 200)
        hit = []
        for xy in (pred[b], gt[b]):
            rows, cols = vad_footprint_cells(xy[None])
            hit.append(np.array([grid[k, rows[0, k], cols[0, k]].any() for k in range(6)]))
        reference[b] = hit[0] & ~hit[1]
    assert reference.sum() > 20  # the scenes do collide
    np.testing.assert_array_equal(fast, reference)


def test_separating_axis_test_agrees_with_shapely():
    rng = np.random.default_rng(2)
    n = 4000
    centre_a, centre_b = rng.uniform(-4, 4, (n, 2)), rng.uniform(-4, 4, (n, 2))
    half_a, half_b = rng.uniform(0.1, 2.5, (n, 2)), rng.uniform(0.1, 2.5, (n, 2))
    yaw_a, yaw_b = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)

    def polygons(centre, half, yaw):
        corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * half[:, None]  # (n, 4, 2)
        cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        x = corners[..., 0] * cos - corners[..., 1] * sin + centre[:, :1]
        y = corners[..., 0] * sin + corners[..., 1] * cos + centre[:, 1:]
        return shapely.polygons(np.stack([x, y], -1))

    expected = shapely.intersects(polygons(centre_a, half_a, yaw_a), polygons(centre_b, half_b, yaw_b))
    assert 0.2 < expected.mean() < 0.8
    np.testing.assert_array_equal(boxes_overlap(centre_a, half_a, yaw_a, centre_b, half_b, yaw_b), expected)


def test_accumulated_batches_equal_one_call_overall_and_per_command():
    pred, gt, valid, boxes, mask, command = random_scenes(200, 8, seed=3)
    accumulator = OpenLoopAccumulator()
    for lo, hi in ((0, 37), (37, 137), (137, 200)):
        accumulator.update(pred[lo:hi], gt[lo:hi], valid[lo:hi], boxes[lo:hi], mask[lo:hi], command[lo:hi])
    overall = accumulator.compute()
    per_command = accumulator.compute_per_command()
    assert accumulator.samples == valid.sum()
    for protocol in PROTOCOLS:
        expected = planning_metrics(pred, gt, valid, boxes, mask, protocol)
        assert expected["collision_3s"] > 0
        assert overall[protocol] == pytest.approx(expected, rel=1e-12)
        for index, name in enumerate(("right", "left", "straight")):
            sub = command == index
            expected = planning_metrics(pred[sub], gt[sub], valid[sub], boxes[sub], mask[sub], protocol)
            assert per_command[name][protocol] == pytest.approx(expected, rel=1e-12)
    assert sum(per_command[name]["vad"]["samples"] for name in per_command) == valid.sum()


def test_torch_and_numpy_inputs_give_the_same_result():
    pred, gt, valid, boxes, mask, command = (
        x.astype(np.float32) if x.dtype == np.float64 else x for x in random_scenes(60, 6, seed=4)
    )
    tensors = [torch.from_numpy(x) for x in (pred, gt, valid, boxes, mask)]
    for protocol in PROTOCOLS:
        from_numpy = planning_metrics(pred, gt, valid, boxes, mask, protocol)
        assert from_numpy["collision_avg"] > 0
        assert planning_metrics(*tensors, protocol) == from_numpy
    accumulator = OpenLoopAccumulator()
    accumulator.update(*tensors, torch.from_numpy(command))
    assert accumulator.compute()["vad"] == planning_metrics(pred, gt, valid, boxes, mask, "vad")


@pytest.mark.parametrize(
    ("field", "shape", "message"),
    [
        ("pred", (4, 6, 3), "pred must be (B, 6, 2), got (4, 6, 3)"),
        ("gt", (4, 5, 2), "gt must be (B, 6, 2) with B=4, got (4, 5, 2)"),
        ("gt_valid", (3,), "gt_valid must be (B,) with B=4, got (3,)"),
        ("agent_boxes", (4, 6, 7, 4), "agent_boxes must be (B, 6, A, 5) with B=4, got (4, 6, 7, 4)"),
        ("agent_mask", (4, 6, 6), "agent_mask must be (B, 6, A) with B=4, A=7, got (4, 6, 6)"),
    ],
)
def test_bad_shapes_raise_naming_the_field(field, shape, message):
    args = {
        "pred": np.zeros((4, 6, 2)),
        "gt": np.zeros((4, 6, 2)),
        "gt_valid": np.ones(4, bool),
        "agent_boxes": np.zeros((4, 6, 7, 5)),
        "agent_mask": np.zeros((4, 6, 7), bool),
    }
    args[field] = np.zeros(shape, args[field].dtype)
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        planning_metrics(**args, protocol="vad")


def test_bad_protocol_and_command_raise():
    data = clip_case(15.0)
    with pytest.raises(ValueError, match="protocol must be one of 'vad', 'stp3', 'polygon', got 'uniad'"):
        planning_metrics(*data, "uniad")
    with pytest.raises(ValueError, match=re.escape("command must be (B,) with B=1, got (2,)")):
        OpenLoopAccumulator().update(*data, command=np.zeros(2, int))
    with pytest.raises(ValueError, match="command must be 0 \\(right\\), 1 \\(left\\) or 2 \\(straight\\)"):
        OpenLoopAccumulator().update(*data, command=np.array([3]))
    nan_pred = data[0].copy()
    nan_pred[0, 2] = np.nan
    with pytest.raises(ValueError, match="pred has non-finite values in valid samples"):
        planning_metrics(nan_pred, *data[1:], "vad")


def test_table_lists_every_protocol_with_its_numbers_and_labels():
    accumulator = OpenLoopAccumulator()
    accumulator.update(*clip_case(15.0), command=np.array([2]))
    table = format_metrics_table(accumulator.compute())
    lines = table.splitlines()
    vad_row = next(line for line in lines if line.startswith("vad "))
    assert vad_row.split()[1:] == "0.500 0.500 0.500 0.500 0.000 25.000 16.667 13.889 1".split()
    assert "ST-P3/UniAD" in table and "polygon:" in table
    per_command = format_metrics_table(accumulator.compute_per_command()).splitlines()
    straight_row = next(line for line in per_command if line.startswith("straight/stp3 "))
    assert straight_row.split()[5:] == ["0.000", "0.000", "0.000", "0.000", "1"]
    assert next(line for line in per_command if line.startswith("left/vad ")).split()[-1] == "0"
