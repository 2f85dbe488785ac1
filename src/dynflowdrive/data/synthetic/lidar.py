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

from dataclasses import dataclass

import numpy as np

from dynflowdrive.data.synthetic.renderer import boxes_in_ego, cuboid_corners


@dataclass(frozen=True)
class LidarSensor:
    """A spinning LiDAR on the ego roof and the obstacles it sees.

    Attributes:
        num_azimuths: A beams over 360 degrees.
        num_channels: C elevation channels, evenly spaced over ``elevation_range``.
        elevation_range: (lowest, highest) channel elevation, degrees.
        height: metres above the ground, at ego (x, y) = (0, 0).
        kerb_height: height of the kerb walls, metres.
        layers: L nearest obstacles per azimuth that a beam may pass over or under before it is lost.
    """

    num_azimuths: int = 1024
    num_channels: int = 32
    elevation_range: tuple[float, float] = (-25.0, 15.0)
    height: float = 1.8
    kerb_height: float = 0.25
    layers: int = 4


def _world_to_ego(ego_pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(..., 2) world points -> the ego frame."""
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
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Obstacles near the ego as 4 walls each: a box's sides, or a kerb segment repeated.

    Args:
        ego_pose: (3,) world (x, y, yaw) of the ego.
        boxes: (N, 7) world boxes.
        kerbs: (K, 2, 2) world segments.
        kerb_height: metres.
        radius: metres; obstacles with no wall this close to the ego are dropped.
    Returns:
        walls: (O, 4, 2, 2) ego-frame wall segments (start, end) per obstacle.
        bottom: (O,) obstacle bottom heights, metres.
        top: (O,) obstacle top heights, metres.
    """
    centre, yaw, half = boxes_in_ego(ego_pose, boxes)
    footprint = cuboid_corners(centre, yaw, half)[:, [0, 2, 6, 4], :2]  # (N, 4, 2) in order round the box
    box_walls = np.stack([footprint, np.roll(footprint, -1, axis=1)], axis=2)  # (N, 4, 2, 2)
    kerb_walls = np.repeat(_world_to_ego(ego_pose, kerbs)[:, None], 4, axis=1)  # (K, 4, 2, 2)
    walls = np.concatenate([box_walls, kerb_walls])
    bottom = np.concatenate([boxes[:, 2], np.zeros(len(kerbs))])
    top = np.concatenate([boxes[:, 2] + boxes[:, 5], np.full(len(kerbs), kerb_height)])
    # obstacles wholly outside the circle around the raster can neither show nor hide a cell
    start, edge = walls[..., 0, :], walls[..., 1, :] - walls[..., 0, :]
    along = np.clip(-(start * edge).sum(-1) / np.maximum((edge * edge).sum(-1), 1e-12), 0, 1)
    near = (np.linalg.norm(start + along[..., None] * edge, axis=-1) <= radius).any(axis=1)
    return walls[near], bottom[near], top[near]


def lidar_points(
    ego_pose: np.ndarray,
    boxes: np.ndarray,
    kerbs: np.ndarray,
    sensor: LidarSensor = LidarSensor(),
    radius: float = 50.0,
) -> np.ndarray:
    """Returns of a spinning LiDAR at (0, 0, sensor.height) in the ego frame (the ground is not returned).

    Args:
        ego_pose: (3,) world (x, y, yaw) of the ego.
        boxes: (N, 7) world (x, y, z_bottom, length, width, height, yaw); not the ego's own box.
        kerbs: (S, 2, 2) world line segments, walls of ``sensor.kerb_height``.
        sensor: beam pattern and obstacle heights.
        radius: metres; obstacles farther from the sensor are ignored.
    Returns:
        (M, 3) ego-frame points (x, y, z) on walls and roofs.
    """
    ego_pose = np.asarray(ego_pose, np.float64)
    if ego_pose.shape != (3,):
        raise ValueError(f"ego_pose must be (3,) as (x, y, yaw), got {ego_pose.shape}")
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    kerbs = np.asarray(kerbs, np.float64).reshape(-1, 2, 2)
    walls, bottom, top = _obstacles(ego_pose, boxes, kerbs, sensor.kerb_height, radius)
    if len(walls) == 0:
        return np.zeros((0, 3))
    num_azimuths, sensor_height = sensor.num_azimuths, sensor.height
    azimuth = (np.arange(num_azimuths) + 0.5) * (2 * np.pi / num_azimuths)
    ranges = cast_segments(walls[..., 0, :].reshape(-1, 2), walls[..., 1, :].reshape(-1, 2), azimuth)
    ranges = ranges.reshape(num_azimuths, len(walls), 4)  # (A, O, 4)
    # a solid obstacle is entered at its nearest wall and left at its farthest
    entry = ranges.min(axis=-1)  # (A, O)
    leave = np.where(np.isfinite(ranges), ranges, -np.inf).max(axis=-1)
    nearest = np.argsort(entry, axis=1)[:, : sensor.layers]  # (A, L) by entry range
    flat = nearest + len(walls) * np.arange(num_azimuths)[:, None]
    r_in, r_out = entry.ravel()[flat][..., None], leave.ravel()[flat][..., None]  # (A, L, 1)
    low, high = bottom[nearest][..., None], top[nearest][..., None]
    slope = np.tan(np.radians(np.linspace(*sensor.elevation_range, sensor.num_channels)))  # (C,)
    z_in, z_out = sensor_height + r_in * slope, sensor_height + r_out * slope  # (A, L, C)
    seen = np.isfinite(r_in)
    wall = seen & (z_in > low) & (z_in < high)
    roof = seen & (z_in >= high) & (z_out < high)  # a falling beam over the entry wall lands on the roof
    with np.errstate(divide="ignore", invalid="ignore"):
        hit_range = np.where(wall, r_in, (high - sensor_height) / slope)
    hit_height = np.where(wall, z_in, high)
    # the nearest blocking layer wins: fold from the farthest layer to the nearest
    found, distance, height = wall[:, -1] | roof[:, -1], hit_range[:, -1], hit_height[:, -1]  # (A, C)
    for layer in range(nearest.shape[1] - 2, -1, -1):
        blocked = wall[:, layer] | roof[:, layer]
        distance = np.where(blocked, hit_range[:, layer], distance)
        height = np.where(blocked, hit_height[:, layer], height)
        found |= blocked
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
    sensor: LidarSensor = LidarSensor(),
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
        sensor: beam pattern and obstacle heights.
    Returns:
        (1, size, size) float32 in [0, 1]; row 0 is the front (+x), column 0 the left (+y).
    """
    points = lidar_points(ego_pose, boxes, kerbs, sensor, radius=extent * np.sqrt(2) + 1.0)
    return bev_histogram(points, size, extent, min_height, max_count)


def bev_histogram(points: np.ndarray, size: int = 128, extent: float = 32.0, min_height: float = 0.2,
                  max_count: int = 5) -> np.ndarray:
    """The LiDAR BEV raster of a point cloud (also what the NavSim agent makes of NavSim's merged LiDAR).

    Args:
        points: (P, 3) ego-frame x, y, z (z up from the ground), metres.
        size: cells per side of the raster.
        extent: metres from the ego to each side of the raster.
        min_height: points at or below this height (the ground) are dropped, metres.
        max_count: counts are clipped here and divided by it.
    Returns:
        (1, size, size) float32 in [0, 1]; row 0 is the front (+x), column 0 the left (+y).
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (P, 3), got {points.shape}")
    points = points[points[:, 2] > min_height]
    cell = 2 * extent / size
    row = np.floor((extent - points[:, 0]) / cell).astype(np.int64)
    col = np.floor((extent - points[:, 1]) / cell).astype(np.int64)
    inside = (row >= 0) & (row < size) & (col >= 0) & (col < size)
    counts = np.bincount(row[inside] * size + col[inside], minlength=size * size)
    return (np.minimum(counts, max_count) / max_count).astype(np.float32).reshape(1, size, size)
