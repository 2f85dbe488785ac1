"""Open-loop planning metrics, nuScenes style (docs/metrics.md, "Open loop").

L2 error and collision rate of a planned trajectory over the horizons 1, 2 and 3 s, in three labelled
protocols:

- ``"vad"``: the VAD / LAW / SSR table numbers. L2_T is the mean over the steps k <= 2T; the collision
  rate uses VAD's 200x200 BEV grid and its fixed, never-rotated 32-cell ego footprint, and is also the
  mean over the steps k <= 2T.
- ``"stp3"``: the ST-P3 / UniAD "last step" numbers. L2 and the same grid collision, at step k = 2T only.
- ``"polygon"``: ours, recommended for new work. L2 as in ``"vad"``; the collision tests the ego box,
  rotated with the trajectory heading, against the agents' oriented boxes, mean over the steps k <= 2T.

Every protocol excludes a step where the GT trajectory itself collides (it counts 0 but stays in the
denominator), averages over valid samples only, and prints collision rates in percent.

Dimensions: B samples, T = 6 future steps at 0.5 s (k = 1..6), A agents. Inputs are in the ego frame at t
(x forward, y left; metres, radians). The VAD grid works in VAD's LiDAR frame (x right, y forward):
x_right = -y_left, y_fwd = x_fwd.

Where docs/metrics.md and VAD's code differ, docs/metrics.md wins:
- the ego footprint is the 32 cells docs/metrics.md lists, whatever a scikit-image version would rasterise;
- the frame change is the axis swap above, with no origin shift (VAD's origin is the LiDAR, ours the
  ego frame's origin);
- VAD picks agents by its category indices (planners.md section 3.6 doubts them); here ``agent_mask``
  selects the counted agents, and the data source decides which those are;
- the "stp3" L2 is the plain last-step distance over valid samples (UniAD also masks inside the sqrt,
  which changes nothing when all 6 GT steps exist, the only samples counted).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor

from dynflowdrive.data.sample import COMMAND_NAMES

PROTOCOLS = ("vad", "stp3", "polygon")
PROTOCOL_LABELS = {
    "vad": "VAD: L2 and grid collision averaged over the steps k <= 2T",
    "stp3": "ST-P3/UniAD: L2 and grid collision at step k = 2T only",
    "polygon": "polygon: L2 averaged over k <= 2T; rotated-box collision averaged over k <= 2T",
}
NUM_STEPS = 6  # T, 0.5 s apart
HORIZON_STEPS = (2, 4, 6)  # 1 s, 2 s, 3 s
EGO_LENGTH, EGO_WIDTH = 4.084, 1.85  # metres, the VAD converter's constants
EGO_FORWARD_SHIFT = 0.5  # metres: the box centre lies 0.5 m ahead of the trajectory point
GRID_SIZE = 200  # cells per side, 0.5 m each, covering +-50 m
GRID_FIRST_CENTRE = -49.75  # metres, VAD's bx: the centre of cell 0
GRID_RESOLUTION = 0.5  # metres, VAD's dx
HEADING_MIN_DISPLACEMENT = 1e-2  # metres per step; below this the previous heading is kept

_METRIC_KEYS = ("l2_1s", "l2_2s", "l2_3s", "collision_1s", "collision_2s", "collision_3s")


def to_vad_frame(xy: np.ndarray) -> np.ndarray:
    """Map ego-frame points (x forward, y left) to VAD's LiDAR frame (x right, y forward).

    Args:
        xy: (..., 2) points in metres.
    Returns:
        (..., 2) as (x_right, y_fwd) = (-y_left, x_fwd).
    """
    return np.stack([-xy[..., 1], xy[..., 0]], axis=-1)


def vad_ego_footprint() -> np.ndarray:
    """VAD's ego footprint as cell offsets, rasterised once around the grid centre.

    The rectangle is x_right in [-W/2, W/2], y_fwd in [-H/2 + 0.5, H/2 + 0.5], mapped with
    (p - bx) / dx; a cell belongs to it when its integer coordinate lies inside (skimage's polygon rule,
    none of the edges falls on an integer). docs/metrics.md fixes the result, which this reproduces: 32 cells,
    row offsets 97..104, column offsets 98..101 (planners.md derived them with one scikit-image version;
    the spec, not the library version, is authoritative here).

    Returns:
        (32, 2) int64 offsets (r0, c0); a point (x_right, y_fwd) covers the rows
        200 - (2 y_fwd + r0) and the columns 2 x_right + c0.
    """
    fwd = np.array([-EGO_LENGTH / 2, EGO_LENGTH / 2]) + EGO_FORWARD_SHIFT
    right = np.array([-EGO_WIDTH / 2, EGO_WIDTH / 2])
    fwd, right = (fwd - GRID_FIRST_CENTRE) / GRID_RESOLUTION, (right - GRID_FIRST_CENTRE) / GRID_RESOLUTION
    r0 = np.arange(np.ceil(fwd[0]), np.floor(fwd[1]) + 1, dtype=np.int64)
    c0 = np.arange(np.ceil(right[0]), np.floor(right[1]) + 1, dtype=np.int64)
    return np.stack(np.meshgrid(r0, c0, indexing="ij"), axis=-1).reshape(-1, 2)


def vad_footprint_cells(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grid cells covered by the ego footprint at each trajectory point (VAD ``evaluate_single_coll``).

    Args:
        xy: (B, T, 2) ego-frame positions, metres.
    Returns:
        rows, cols: (B, T, 32) int cell indices, truncated toward zero and clipped to 0..199 (cells past the
        border are clipped onto it, never dropped).
    """
    vad = to_vad_frame(xy.astype(np.float64))
    offsets = vad_ego_footprint()
    rows = GRID_SIZE - (2.0 * vad[..., 1, None] + offsets[:, 0])  # (B, T, 32)
    cols = 2.0 * vad[..., 0, None] + offsets[:, 1]
    rows = np.clip(np.trunc(rows), 0, GRID_SIZE - 1).astype(np.intp)
    cols = np.clip(np.trunc(cols), 0, GRID_SIZE - 1).astype(np.intp)
    return rows, cols


def vad_box_vertices(boxes: np.ndarray) -> np.ndarray:
    """Agent box corners as integer grid vertices, in VAD's order, ready for ``cv2.fillPoly``.

    The box is built in the VAD frame as VAD does: corners R(yaw) [[l/2, -l/2, -l/2, l/2],
    [w/2, w/2, -w/2, -w/2]] + centre, with yaw measured from x_right (ego yaw + pi/2); then
    col = round(2 x_right + 100), row = round(100 - 2 y_fwd), rounding half to even like ``np.round``.

    Args:
        boxes: (..., 5) as (x, y, length, width, yaw) in the ego frame, metres and radians.
    Returns:
        (..., 4, 2) int32 vertices as (col, row).
    """
    centre = to_vad_frame(boxes[..., :2])
    yaw = boxes[..., 4] + np.pi / 2
    half_l, half_w = boxes[..., 2] / 2, boxes[..., 3] / 2
    local_x = np.stack([half_l, -half_l, -half_l, half_l], axis=-1)  # (..., 4)
    local_y = np.stack([half_w, half_w, -half_w, -half_w], axis=-1)
    cos, sin = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    x_right = centre[..., 0, None] + cos * local_x - sin * local_y
    y_fwd = centre[..., 1, None] + sin * local_x + cos * local_y
    cols = np.rint(2.0 * x_right + GRID_SIZE / 2)
    rows = np.rint(GRID_SIZE / 2 - 2.0 * y_fwd)
    return np.stack([cols, rows], axis=-1).astype(np.int32)


def vad_occupancy_grid(agent_boxes: np.ndarray, agent_mask: np.ndarray) -> np.ndarray:
    """VAD's per-step BEV occupancy of one sample, every masked-in agent drawn (the reference path).

    Args:
        agent_boxes: (T, A, 5) ego-frame boxes at each future step.
        agent_mask: (T, A) bool, which boxes exist.
    Returns:
        (T, 200, 200) bool, indexed [k, row, col]; row 0 is 50 m ahead, column 0 is 50 m to the left.
    """
    vertices = vad_box_vertices(np.where(agent_mask[..., None], agent_boxes, 0.0))
    grid = np.zeros((agent_boxes.shape[0], GRID_SIZE, GRID_SIZE), np.uint8)
    for k, a in zip(*np.nonzero(agent_mask), strict=True):
        # one call per box: fillPoly fills several contours with the even-odd rule, so overlaps would cancel
        cv2.fillPoly(grid[k], [vertices[k, a]], 1)
    return grid.astype(bool)


def _near(centre: np.ndarray, reach: np.ndarray, lows: np.ndarray, highs: np.ndarray) -> np.ndarray:
    """Whether the square centre +- reach meets the box [lows, highs]; shapes broadcast, (..., 2) each."""
    return ((centre + reach[..., None] >= lows) & (centre - reach[..., None] <= highs)).all(-1)


def _vad_hits(
    trajectories: list[np.ndarray], agent_boxes: np.ndarray, agent_mask: np.ndarray
) -> list[np.ndarray]:
    """Whether each trajectory's footprint meets occupied cells of the VAD grid at each step.

    Only boxes whose vertex bounding box meets a footprint's bounding box are drawn: fillPoly never fills
    outside the bounding box of its integer vertices, so the result equals drawing every box. A cheap
    test on the box centre and its circumradius (plus a cell for the rounding) picks the boxes whose
    vertices are worth computing. Each (sample, step) is drawn on a full 200x200 canvas so that OpenCV
    clips edges exactly as in VAD.

    Args:
        trajectories: each (B, T, 2) ego-frame positions.
        agent_boxes: (B, T, A, 5) boxes at each future step.
        agent_mask: (B, T, A) bool.
    Returns:
        One (B, T) bool per trajectory.
    """
    cells = [vad_footprint_cells(xy) for xy in trajectories]  # each (rows, cols), (B, T, 32)
    # footprint bounding boxes in (col, row), (B, T, 1, 2) to broadcast over agents
    lows = [np.stack([c.min(-1), r.min(-1)], -1)[:, :, None] for r, c in cells]
    highs = [np.stack([c.max(-1), r.max(-1)], -1)[:, :, None] for r, c in cells]
    centre = to_vad_frame(agent_boxes[..., :2]) * np.array([2.0, -2.0]) + GRID_SIZE / 2  # (B, T, A, 2)
    reach = np.hypot(agent_boxes[..., 2], agent_boxes[..., 3]) + 1.0  # cells: 2 x circumradius + rounding
    near = np.zeros(agent_mask.shape, bool)
    for low, high in zip(lows, highs, strict=True):
        near |= _near(centre, reach, low, high)
    b_idx, k_idx, a_idx = np.nonzero(near & agent_mask)  # row-major, so grouped by (b, k)
    vertices = vad_box_vertices(agent_boxes[b_idx, k_idx, a_idx])  # (N, 4, 2)
    vertex_low, vertex_high = vertices.min(1), vertices.max(1)  # (N, 2) as (col, row)
    exact = np.zeros(b_idx.shape, bool)
    for low, high in zip(lows, highs, strict=True):
        exact |= ((vertex_high >= low[b_idx, k_idx, 0]) & (vertex_low <= high[b_idx, k_idx, 0])).all(-1)
    b_idx, k_idx, a_idx, vertices = b_idx[exact], k_idx[exact], a_idx[exact], vertices[exact]
    hits = [np.zeros(agent_mask.shape[:2], bool) for _ in trajectories]
    if b_idx.size == 0:
        return hits
    key = b_idx * agent_mask.shape[1] + k_idx
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    canvas = np.zeros((GRID_SIZE, GRID_SIZE), np.uint8)
    for start, end in zip(starts, np.r_[starts[1:], key.size], strict=True):
        b, k = b_idx[start], k_idx[start]
        canvas[:] = 0
        for polygon in vertices[start:end]:
            cv2.fillPoly(canvas, [polygon], 1)
        for hit, (rows, cols) in zip(hits, cells, strict=True):
            hit[b, k] = canvas[rows[b, k], cols[b, k]].any()
    return hits


def vad_collisions(
    pred: np.ndarray, gt: np.ndarray, agent_boxes: np.ndarray, agent_mask: np.ndarray
) -> np.ndarray:
    """VAD's per-step collision c_k = collides(pred_k) and not collides(gt_k), on the BEV grid.

    Args:
        pred: (B, T, 2) planned ego-frame positions, metres.
        gt: (B, T, 2) GT positions.
        agent_boxes: (B, T, A, 5) boxes at each future step.
        agent_mask: (B, T, A) bool.
    Returns:
        (B, T) bool c_k.
    """
    pred_hit, gt_hit = _vad_hits([pred, gt], agent_boxes, agent_mask)
    return pred_hit & ~gt_hit


def trajectory_heading(xy: np.ndarray) -> np.ndarray:
    """Heading of each trajectory point from the displacement that reaches it.

    The first step is measured from the origin (the ego at t, heading 0). A displacement shorter than
    HEADING_MIN_DISPLACEMENT keeps the previous heading, so a standing ego keeps its orientation.

    Args:
        xy: (B, T, 2) ego-frame positions, metres.
    Returns:
        (B, T) heading in radians, counter-clockwise from x forward.
    """
    steps = np.diff(xy, axis=1, prepend=np.zeros_like(xy[:, :1]))  # (B, T, 2)
    moving = np.hypot(steps[..., 0], steps[..., 1]) > HEADING_MIN_DISPLACEMENT
    angle = np.arctan2(steps[..., 1], steps[..., 0])
    heading = np.empty(xy.shape[:2])
    previous = np.zeros(xy.shape[0])
    for k in range(xy.shape[1]):
        previous = np.where(moving[:, k], angle[:, k], previous)
        heading[:, k] = previous
    return heading


def boxes_overlap(
    centre_a: np.ndarray,
    half_a: np.ndarray,
    yaw_a: np.ndarray,
    centre_b: np.ndarray,
    half_b: np.ndarray,
    yaw_b: np.ndarray,
) -> np.ndarray:
    """Whether oriented rectangles overlap, by the separating-axis test; shapes broadcast.

    Two rectangles are disjoint iff their projections are disjoint on one of the four edge normals.
    With phi = yaw_b - yaw_a, box b projects onto a's length axis with half-extent
    L_b |cos phi| + W_b |sin phi| (and so on). Touching boxes count as overlapping, like shapely's
    ``intersects``.

    Args:
        centre_a: (..., 2) centre of the first box, metres.
        half_a: (..., 2) its half length and half width, metres.
        yaw_a: (...) heading of its length axis, radians.
        centre_b: (..., 2) centre of the second box.
        half_b: (..., 2) its half length and half width.
        yaw_b: (...) its heading.
    Returns:
        (...) bool.
    """
    dx, dy = centre_b[..., 0] - centre_a[..., 0], centre_b[..., 1] - centre_a[..., 1]
    la, wa, lb, wb = half_a[..., 0], half_a[..., 1], half_b[..., 0], half_b[..., 1]
    cos_a, sin_a, cos_b, sin_b = np.cos(yaw_a), np.sin(yaw_a), np.cos(yaw_b), np.sin(yaw_b)
    cos_ab, sin_ab = np.abs(np.cos(yaw_b - yaw_a)), np.abs(np.sin(yaw_b - yaw_a))
    return (
        (np.abs(dx * cos_a + dy * sin_a) <= la + lb * cos_ab + wb * sin_ab)
        & (np.abs(dy * cos_a - dx * sin_a) <= wa + lb * sin_ab + wb * cos_ab)
        & (np.abs(dx * cos_b + dy * sin_b) <= lb + la * cos_ab + wa * sin_ab)
        & (np.abs(dy * cos_b - dx * sin_b) <= wb + la * sin_ab + wa * cos_ab)
    )


def ego_box_poses(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The polygon protocol's ego box at each trajectory point.

    The 4.084 m x 1.85 m box is rotated with the trajectory heading and its centre is shifted 0.5 m
    forward along that heading, the same shift as the VAD footprint (and SparseDrive's polygon check).

    Args:
        xy: (B, T, 2) ego-frame positions, metres.
    Returns:
        centre: (B, T, 2) box centres; heading: (B, T) radians.
    """
    heading = trajectory_heading(xy)
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return xy + EGO_FORWARD_SHIFT * direction, heading


def polygon_collisions(
    pred: np.ndarray, gt: np.ndarray, agent_boxes: np.ndarray, agent_mask: np.ndarray
) -> np.ndarray:
    """Exact-geometry per-step collision c_k = collides(pred_k) and not collides(gt_k).

    Args:
        pred: (B, T, 2) planned ego-frame positions, metres.
        gt: (B, T, 2) GT positions.
        agent_boxes: (B, T, A, 5) boxes at each future step.
        agent_mask: (B, T, A) bool.
    Returns:
        (B, T) bool c_k.
    """
    half_ego = np.array([EGO_LENGTH / 2, EGO_WIDTH / 2])
    # boxes farther apart than the sum of their circumradii cannot meet; test only the others
    reach = np.hypot(*half_ego) + np.hypot(agent_boxes[..., 2], agent_boxes[..., 3]) / 2 + 1e-6  # (B, T, A)
    hits = []
    for xy in (pred, gt):
        centre, heading = ego_box_poses(xy)  # (B, T, 2), (B, T)
        offset = agent_boxes[..., :2] - centre[:, :, None]  # (B, T, A, 2)
        b, k, a = np.nonzero(agent_mask & ((offset**2).sum(-1) <= reach**2))
        box = agent_boxes[b, k, a]  # (N, 5)
        overlap = boxes_overlap(centre[b, k], half_ego, heading[b, k], box[:, :2], box[:, 2:4] / 2, box[:, 4])
        hit = np.zeros(agent_mask.shape[:2], bool)
        hit[b[overlap], k[overlap]] = True
        hits.append(hit)
    return hits[0] & ~hits[1]


def _by_horizon(per_step: np.ndarray, protocol: str) -> np.ndarray:
    """(B, T) per-step values -> (B, 3): the mean over k <= 2T, or the value at k = 2T for "stp3"."""
    if protocol == "stp3":
        return per_step[:, [k - 1 for k in HORIZON_STEPS]]
    return np.stack([per_step[:, :k].mean(axis=1) for k in HORIZON_STEPS], axis=1)


def _per_sample(inputs: dict[str, np.ndarray], protocols: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Per-sample metrics of the valid samples: protocol -> (V, 6) as _METRIC_KEYS, collisions in [0, 1]."""
    valid = inputs["gt_valid"]
    pred, gt = inputs["pred"][valid], inputs["gt"][valid]
    boxes, mask = inputs["agent_boxes"][valid], inputs["agent_mask"][valid]
    l2 = np.linalg.norm(pred - gt, axis=-1)  # (V, T)
    collisions = {}
    if "vad" in protocols or "stp3" in protocols:
        collisions["grid"] = vad_collisions(pred, gt, boxes, mask).astype(np.float64)
    if "polygon" in protocols:
        collisions["polygon"] = polygon_collisions(pred, gt, boxes, mask).astype(np.float64)
    return {
        p: np.concatenate(
            [_by_horizon(l2, p), _by_horizon(collisions["polygon" if p == "polygon" else "grid"], p)], axis=1
        )
        for p in protocols
    }


def _finalise(sums: np.ndarray, count: int) -> dict[str, Any]:
    """Sums over valid samples (6,) -> the metrics dict; NaN values when no sample is valid."""
    means = sums / count if count else np.full(6, np.nan)
    out: dict[str, Any] = {key: float(value) for key, value in zip(_METRIC_KEYS, means, strict=True)}
    for key in ("collision_1s", "collision_2s", "collision_3s"):
        out[key] *= 100.0
    out["l2_avg"] = (out["l2_1s"] + out["l2_2s"] + out["l2_3s"]) / 3
    out["collision_avg"] = (out["collision_1s"] + out["collision_2s"] + out["collision_3s"]) / 3
    out["samples"] = int(count)
    return out


def _as_numpy(name: str, value: Any) -> np.ndarray:
    if isinstance(value, Tensor):
        value = value.detach().cpu()
        # float64 keeps float32 inputs exact and makes bfloat16 convertible
        return value.numpy() if value.dtype == torch.bool else value.double().numpy()
    if isinstance(value, np.ndarray):
        return value
    raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(value).__name__}")


def _validate(pred, gt, gt_valid, agent_boxes, agent_mask) -> dict[str, np.ndarray]:
    """Convert to numpy and check shapes; returns float64 positions and boxes and bool masks."""
    arrays = {
        "pred": _as_numpy("pred", pred),
        "gt": _as_numpy("gt", gt),
        "gt_valid": _as_numpy("gt_valid", gt_valid),
        "agent_boxes": _as_numpy("agent_boxes", agent_boxes),
        "agent_mask": _as_numpy("agent_mask", agent_mask),
    }
    batch = arrays["pred"].shape[0] if arrays["pred"].ndim == 3 else None
    num_agents = arrays["agent_boxes"].shape[2] if arrays["agent_boxes"].ndim == 4 else None
    # name: (shape with None where unknown, as written, the dimensions another field fixed)
    expected = {
        "pred": ((batch, NUM_STEPS, 2), "(B, 6, 2)", ()),
        "gt": ((batch, NUM_STEPS, 2), "(B, 6, 2)", ("B",)),
        "gt_valid": ((batch,), "(B,)", ("B",)),
        "agent_boxes": ((batch, NUM_STEPS, num_agents, 5), "(B, 6, A, 5)", ("B",)),
        "agent_mask": ((batch, NUM_STEPS, num_agents), "(B, 6, A)", ("B", "A")),
    }
    known = {"B": batch, "A": num_agents}
    for name, (shape, text, bound) in expected.items():
        got = arrays[name].shape
        if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got, strict=True)):
            dims = ", ".join(f"{d}={known[d]}" for d in bound if known[d] is not None)
            raise ValueError(f"{name} must be {text}{f' with {dims}' if dims else ''}, got {tuple(got)}")
    for name in ("pred", "gt", "agent_boxes"):
        arrays[name] = arrays[name].astype(np.float64, copy=False)
    for name in ("gt_valid", "agent_mask"):
        arrays[name] = arrays[name].astype(bool, copy=False)
    valid = arrays["gt_valid"]
    for name in ("pred", "gt"):
        if not np.isfinite(arrays[name][valid]).all():
            raise ValueError(f"{name} has non-finite values in valid samples")
    bad_box = ~np.isfinite(arrays["agent_boxes"]).all(-1) & arrays["agent_mask"]  # (B, T, A)
    if bad_box[valid].any():
        raise ValueError("agent_boxes has non-finite values where agent_mask is set")
    return arrays


def planning_metrics(
    pred: np.ndarray | Tensor,
    gt: np.ndarray | Tensor,
    gt_valid: np.ndarray | Tensor,
    agent_boxes: np.ndarray | Tensor,
    agent_mask: np.ndarray | Tensor,
    protocol: str,
) -> dict[str, Any]:
    """Open-loop L2 and collision rate over 1, 2 and 3 s (docs/metrics.md, "Open loop").

    - ``"vad"``: L2_T = (1/2T) sum_{k<=2T} ||pred_k - gt_k||; collision on the VAD BEV grid, averaged over
      k <= 2T (the "CR %" of the VAD/LAW/SSR tables).
    - ``"stp3"``: L2 = ||pred_2T - gt_2T|| and the grid collision c_2T, the last step only (ST-P3/UniAD).
    - ``"polygon"``: L2 as in ``"vad"``; collision of the heading-rotated ego box with the agents'
      oriented boxes, averaged over k <= 2T.

    In every protocol c_k = collides(pred_k) and not collides(gt_k), and samples with ``gt_valid`` False are
    skipped (neither added nor counted). ``agent_mask`` must already select the agents the protocol counts
    (VAD: current centre within |x_right| < 15 m and |y_fwd| < 30 m, vehicles and pedestrians); each box
    is used as given, so a source following VAD passes its current length and width at every step.

    Args:
        pred: (B, 6, 2) predicted positions, ego frame at t (x forward, y left), metres, at 0.5 s steps.
        gt: (B, 6, 2) GT positions, same frame.
        gt_valid: (B,) bool, True where all 6 future GT steps exist.
        agent_boxes: (B, 6, A, 5) other agents at each future step as (x, y, length, width, yaw), ego
            frame, metres and radians.
        agent_mask: (B, 6, A) bool, which boxes exist at each step.
        protocol: "vad", "stp3" or "polygon".
    Returns:
        l2_1s, l2_2s, l2_3s, l2_avg in metres; collision_1s, collision_2s, collision_3s, collision_avg in
        percent ("avg" is the mean of the three horizons; NaN when no sample is valid); samples, the
        number of valid samples.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {', '.join(map(repr, PROTOCOLS))}, got {protocol!r}")
    per_sample = _per_sample(_validate(pred, gt, gt_valid, agent_boxes, agent_mask), (protocol,))[protocol]
    return _finalise(per_sample.sum(axis=0), per_sample.shape[0])


class OpenLoopAccumulator:
    """Dataset-level open-loop metrics from batches, overall and per driving command.

    It keeps, per protocol and per command, the sums of the per-sample metrics over valid samples and
    their count, so the result over any split into batches equals one ``planning_metrics`` call on all
    samples. The grid collisions are computed once per batch and shared by "vad" and "stp3".
    """

    def __init__(self, protocols: tuple[str, ...] = PROTOCOLS) -> None:
        """Start empty.

        Args:
            protocols: the protocols to compute, a subset of PROTOCOLS.
        """
        unknown = [p for p in protocols if p not in PROTOCOLS]
        if unknown or not protocols:
            raise ValueError(f"protocols must be a non-empty subset of {PROTOCOLS}, got {tuple(protocols)}")
        self.protocols = tuple(protocols)
        groups = ("all", *COMMAND_NAMES)
        self._sums = {g: {p: np.zeros(len(_METRIC_KEYS)) for p in self.protocols} for g in groups}
        self._counts = dict.fromkeys(groups, 0)

    @property
    def samples(self) -> int:
        """The number of valid samples seen so far."""
        return self._counts["all"]

    def update(
        self,
        pred: np.ndarray | Tensor,
        gt: np.ndarray | Tensor,
        gt_valid: np.ndarray | Tensor,
        agent_boxes: np.ndarray | Tensor,
        agent_mask: np.ndarray | Tensor,
        command: np.ndarray | Tensor | None = None,
    ) -> None:
        """Add one batch; the arguments are those of ``planning_metrics``.

        Args:
            pred: (B, 6, 2) planned ego-frame positions, metres.
            gt: (B, 6, 2) GT positions.
            gt_valid: (B,) bool.
            agent_boxes: (B, 6, A, 5) boxes at each future step.
            agent_mask: (B, 6, A) bool.
            command: optional (B,) int, 0 = right, 1 = left, 2 = straight. Without it the batch counts
                only in the overall metrics.
        """
        inputs = _validate(pred, gt, gt_valid, agent_boxes, agent_mask)
        valid = inputs["gt_valid"]
        per_sample = _per_sample(inputs, self.protocols)  # protocol -> (V, 6)
        self._add("all", per_sample, np.ones(int(valid.sum()), bool))
        if command is None:
            return
        command = _as_numpy("command", command)
        if command.shape != valid.shape:
            raise ValueError(f"command must be (B,) with B={valid.shape[0]}, got {tuple(command.shape)}")
        command = command[valid].astype(np.int64)
        if not np.isin(command, range(len(COMMAND_NAMES))).all():
            raise ValueError(f"command must be 0 (right), 1 (left) or 2 (straight), got {np.unique(command)}")
        for index, name in enumerate(COMMAND_NAMES):
            self._add(name, per_sample, command == index)

    def _add(self, group: str, per_sample: dict[str, np.ndarray], select: np.ndarray) -> None:
        for protocol, values in per_sample.items():
            self._sums[group][protocol] += values[select].sum(axis=0)
        self._counts[group] += int(select.sum())

    def compute(self) -> dict[str, dict[str, Any]]:
        """Metrics over every valid sample seen.

        Returns:
            protocol -> the ``planning_metrics`` dict.
        """
        return {p: _finalise(self._sums["all"][p], self._counts["all"]) for p in self.protocols}

    def compute_per_command(self) -> dict[str, dict[str, dict[str, Any]]]:
        """Metrics per driving command, over the valid samples that came with a command.

        Returns:
            command name ("right", "left", "straight") -> protocol -> the ``planning_metrics`` dict.
        """
        return {
            name: {p: _finalise(self._sums[name][p], self._counts[name]) for p in self.protocols}
            for name in COMMAND_NAMES
        }


def _metric_rows(metrics: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Mapping[str, Any]]]:
    if "l2_1s" in metrics:
        return [(prefix.rstrip("/") or "metrics", metrics)]
    rows = []
    for name, value in metrics.items():
        if isinstance(value, Mapping):
            rows += _metric_rows(value, f"{prefix}{name}/")
    return rows


def format_metrics_table(metrics: Mapping[str, Any]) -> str:
    """A readable text table of open-loop metrics, with a legend naming each protocol's conventions.

    Args:
        metrics: one ``planning_metrics`` dict, or a (nested) mapping of names to them, such as the output
            of ``OpenLoopAccumulator.compute`` or ``compute_per_command``; nested names join with "/".
    Returns:
        The table, one row per metrics dict, L2 in metres and collision rates in percent.
    """
    rows = _metric_rows(metrics)
    width = max([len(name) for name, _ in rows] + [8])
    horizons = ("1s", "2s", "3s", "avg")
    header = f"{'':<{width}}  {'L2 (m)':<31}  {'collision (%)':<31}"
    columns = f"{'protocol':<{width}}  " + "  ".join(f"{h:>6}" for h in horizons * 2) + "  samples"
    lines = [header, columns]
    for name, values in rows:
        cells = [values[f"l2_{h}"] for h in horizons] + [values[f"collision_{h}"] for h in horizons]
        numbers = "  ".join(f"{v:6.3f}" for v in cells)
        lines.append(f"{name:<{width}}  {numbers}  {values['samples']:>7}")
    used = [p for p in PROTOCOLS if any(name.split("/")[-1] == p for name, _ in rows)]
    lines += [f"  {PROTOCOL_LABELS[p]}" for p in used]
    return "\n".join(lines)
