"""A spinning LiDAR simulated by 2D ray casting, rasterised to a NavSim-style BEV histogram.

Each azimuth beam is cast in the ground plane against the walls of the 3D boxes and the kerbs (road
edges, 0.25 m high walls). A box is solid: a beam enters it through its nearest wall and leaves through
its farthest, so each elevation channel either hits the entry wall, comes down on the roof, or passes
over the box and goes on to the next obstacle along the azimuth. Points between ``min_height`` and the
obstacle top are counted per BEV cell.

Frames: ego x forward, y left, z up, origin at the rear axle, metres, radians. The BEV covers
[-extent, extent] in x and y: row 0 is the front (+x), column 0 the left (+y). A azimuths, C channels,
O obstacles, L obstacle layers kept per azimuth.
"""

from __future__ import annotations

import numpy as np

from dynflowdrive.render.renderer import box_corners, boxes_in_ego


def _world_to_ego(ego_pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(..., 2) world points -> ego frame."""
    cos, sin = np.cos(ego_pose[2]), np.sin(ego_pose[2])
    dx, dy = points[..., 0] - ego_pose[0], points[..., 1] - ego_pose[1]
    return np.stack([cos * dx + sin * dy, cos * dy - sin * dx], axis=-1)


def cast_segments(start: np.ndarray, end: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    """Range along each azimuth from the origin to each 2D segment.

    Args:
        start: (S, 2) segment starts in the sensor's ground-plane frame.
        end: (S, 2) segment ends.
        azimuth: (A,) beam directions, radians (0 = +x, counter-clockwise).
    Returns:
        (A, S) ranges in metres, inf where the beam misses the segment.
    """
    edge = end - start  # (S, 2)
    dir_x, dir_y = np.cos(azimuth)[:, None], np.sin(azimuth)[:, None]  # (A, 1)
    denom = dir_x * edge[:, 1] - dir_y * edge[:, 0]  # cross(d, e): (A, S)
    start_cross_edge = start[:, 0] * edge[:, 1] - start[:, 1] * edge[:, 0]  # (S,)
    with np.errstate(divide="ignore", invalid="ignore"):
        distance = start_cross_edge / denom  # start + u e = distance * d
        along = (start[:, 0] * dir_y - start[:, 1] * dir_x) / denom
        hit = (distance > 0) & (along >= 0) & (along <= 1)
    return np.where(hit, distance, np.inf)


def _obstacles(
    ego_pose: np.ndarray, boxes: np.ndarray, kerbs: np.ndarray, kerb_height: float, radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Walls near the ego, grouped into obstacles (4 walls per box, 1 per kerb segment).

    Returns:
        start, end: (S, 2) ego-frame walls; owner: (S,) obstacle of each wall;
        bottom, top: (O,) heights of each obstacle, metres.
    """
    centre, yaw, half = boxes_in_ego(ego_pose, boxes)
    corners = box_corners(centre, yaw, half)[:, [0, 2, 6, 4], :2]  # (N, 4, 2) footprint, in order round
    box_start, box_end = corners.reshape(-1, 2), np.roll(corners, -1, axis=1).reshape(-1, 2)
    kerb = _world_to_ego(ego_pose, kerbs.reshape(-1, 2, 2))  # (K, 2, 2)
    start = np.concatenate([box_start, kerb[:, 0]])
    end = np.concatenate([box_end, kerb[:, 1]])
    owner = np.concatenate([np.repeat(np.arange(len(boxes)), 4), len(boxes) + np.arange(len(kerb))])
    bottom = np.concatenate([boxes[:, 2], np.zeros(len(kerb))])
    top = np.concatenate([boxes[:, 2] + boxes[:, 5], np.full(len(kerb), kerb_height)])
    # walls entirely outside the raster's circumscribed circle can neither show nor hide a cell
    edge = end - start
    along = np.clip(-(start * edge).sum(1) / np.maximum((edge * edge).sum(1), 1e-12), 0, 1)
    near = np.linalg.norm(start + along[:, None] * edge, axis=1) <= radius
    return start[near], end[near], owner[near], bottom, top


def lidar_points(
    ego_pose: np.ndarray,
    boxes: np.ndarray,
    kerbs: np.ndarray,
    radius: float = 50.0,
    num_azimuths: int = 1024,
    num_channels: int = 32,
    elevation_range: tuple[float, float] = (-25.0, 15.0),
    sensor_height: float = 1.8,
    kerb_height: float = 0.25,
    layers: int = 4,
) -> np.ndarray:
    """Returns of a spinning LiDAR at (0, 0, sensor_height) in the ego frame (the ground is not returned).

    Args:
        ego_pose: (3,) world (x, y, yaw) of the ego.
        boxes: (N, 7) world (x, y, z_bottom, length, width, height, yaw); not the ego's own box.
        kerbs: (S, 2, 2) world line segments, walls of ``kerb_height``.
        radius: metres; walls farther from the sensor are ignored.
        num_azimuths: A beams over 360 degrees.
        num_channels: C elevation channels, evenly spaced over ``elevation_range``.
        elevation_range: (lowest, highest) channel elevation, degrees.
        sensor_height: metres above the ground.
        kerb_height: metres.
        layers: L nearest obstacles per azimuth that a beam may pass over before it is lost.
    Returns:
        (M, 3) ego-frame points (x, y, z) on walls and roofs.
    """
    ego_pose = np.asarray(ego_pose, np.float64)
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    kerbs = np.asarray(kerbs, np.float64).reshape(-1, 2, 2)
    if ego_pose.shape != (3,):
        raise ValueError(f"ego_pose must be (3,) as (x, y, yaw), got {ego_pose.shape}")
    start, end, owner, bottom, top = _obstacles(ego_pose, boxes, kerbs, kerb_height, radius)
    if len(start) == 0:
        return np.zeros((0, 3))
    azimuth = (np.arange(num_azimuths) + 0.5) * (2 * np.pi / num_azimuths)
    ranges = cast_segments(start, end, azimuth)  # (A, S)
    # a solid obstacle is entered at its nearest wall and left at its farthest
    used, owner = np.unique(owner, return_inverse=True)
    entry = np.full((num_azimuths, len(used)), np.inf)
    leave = np.full((num_azimuths, len(used)), -np.inf)
    np.minimum.at(entry.T, owner, ranges.T)
    np.maximum.at(leave.T, owner, np.where(np.isfinite(ranges), ranges, -np.inf).T)
    bottom, top = bottom[used], top[used]
    keep = min(layers, len(used))
    nearest = np.argsort(entry, axis=1)[:, :keep]  # (A, L) obstacles by entry range
    r_in = np.take_along_axis(entry, nearest, 1)[..., None]  # (A, L, 1)
    r_out = np.take_along_axis(leave, nearest, 1)[..., None]
    low, high = bottom[nearest][..., None], top[nearest][..., None]
    slope = np.tan(np.radians(np.linspace(*elevation_range, num_channels)))  # (C,)
    with np.errstate(invalid="ignore", divide="ignore"):
        z_in, z_out = sensor_height + r_in * slope, sensor_height + r_out * slope  # (A, L, C)
        wall = np.isfinite(r_in) & (z_in > low) & (z_in < high)
        roof = np.isfinite(r_in) & (z_in >= high) & (z_out < high)  # a falling beam lands on the roof
        hit_range = np.where(wall, r_in, (high - sensor_height) / slope)
    blocked = wall | roof
    first = np.argmax(blocked, axis=1)[:, None]  # (A, 1, C) nearest blocking layer
    found = np.take_along_axis(blocked, first, 1)[:, 0]  # (A, C)
    distance = np.take_along_axis(hit_range, first, 1)[:, 0]
    height = np.where(
        np.take_along_axis(wall, first, 1)[:, 0],
        np.take_along_axis(z_in, first, 1)[:, 0],
        np.take_along_axis(np.broadcast_to(high, z_in.shape), first, 1)[:, 0],
    )
    beam, _ = np.nonzero(found)
    distance, height = distance[found], height[found]
    return np.stack([distance * np.cos(azimuth[beam]), distance * np.sin(azimuth[beam]), height], axis=1)


def lidar_bev(
    ego_pose: np.ndarray,
    boxes: np.ndarray,
    kerbs: np.ndarray,
    size: int = 128,
    extent: float = 32.0,
    min_height: float = 0.2,
    max_count: int = 5,
    **sensor: float,
) -> np.ndarray:
    """NavSim-style LiDAR histogram around the ego.

    Args:
        ego_pose: (3,) world (x, y, yaw) of the ego.
        boxes: (N, 7) world (x, y, z_bottom, length, width, height, yaw); not the ego's own box.
        kerbs: (S, 2, 2) world line segments (road edges), treated as 0.25 m high walls.
        size: cells per side of the raster.
        extent: metres from the ego to each side of the raster.
        min_height: returns at or below this height (the ground) are dropped, metres.
        max_count: counts are clipped here and divided by it.
        **sensor: passed on to ``lidar_points`` (num_azimuths, num_channels, elevation_range, ...).
    Returns:
        (1, size, size) float32 in [0, 1]; row 0 is the front (+x), column 0 the left (+y).
    """
    points = lidar_points(ego_pose, boxes, kerbs, radius=extent * np.sqrt(2) + 1.0, **sensor)
    points = points[points[:, 2] > min_height]
    cell = 2 * extent / size
    row = np.floor((extent - points[:, 0]) / cell).astype(np.int64)
    col = np.floor((extent - points[:, 1]) / cell).astype(np.int64)
    inside = (row >= 0) & (row < size) & (col >= 0) & (col < size)
    counts = np.bincount(row[inside] * size + col[inside], minlength=size * size)
    return (np.minimum(counts, max_count) / max_count).astype(np.float32).reshape(1, size, size)
