"""Small pure functions on 2D polylines (metres, radians, world frame x/y)."""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length (n,) of a polyline (n, 2), starting at 0."""
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def headings(points: np.ndarray) -> np.ndarray:
    """Tangent direction (n,) at each vertex of a polyline (n, 2), central differences."""
    d = np.gradient(points, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def curvature(points: np.ndarray) -> np.ndarray:
    """Signed curvature (n,) in 1/m at each vertex (positive turns left)."""
    s = arc_length(points)
    yaw = np.unwrap(headings(points))
    if len(points) < 3:
        return np.zeros(len(points))
    return np.gradient(yaw, s, edge_order=1)


def resample(points: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a polyline at (nearly) equal spacing, keeping both end points."""
    s = arc_length(points)
    count = max(int(np.ceil(s[-1] / spacing)), 1) + 1
    target = np.linspace(0.0, s[-1], count)
    return np.stack([np.interp(target, s, points[:, 0]), np.interp(target, s, points[:, 1])], axis=1)


def offset(points: np.ndarray, distance: float) -> np.ndarray:
    """Offset a smooth polyline sideways by ``distance`` (positive = to the left of travel)."""
    yaw = headings(points)
    normal = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    return points + distance * normal


def straight(start: np.ndarray, heading: float, length: float, spacing: float = 1.0) -> np.ndarray:
    """Points of a straight segment from ``start`` along ``heading``."""
    count = max(int(np.ceil(length / spacing)), 1) + 1
    t = np.linspace(0.0, length, count)
    return start + t[:, None] * np.array([np.cos(heading), np.sin(heading)])


def arc(start: np.ndarray, heading: float, radius: float, angle: float, spacing: float = 1.0) -> np.ndarray:
    """Points of a circular arc from ``start``; ``angle`` > 0 turns left."""
    sign = 1.0 if angle > 0 else -1.0
    centre = start + sign * radius * np.array([-np.sin(heading), np.cos(heading)])
    count = max(int(np.ceil(abs(angle) * radius / spacing)), 2) + 1
    phi = heading - sign * np.pi / 2 + np.linspace(0.0, angle, count)
    return centre + radius * np.stack([np.cos(phi), np.sin(phi)], axis=1)


def bezier(p0: np.ndarray, h0: float, p3: np.ndarray, h3: float, spacing: float = 0.5) -> np.ndarray:
    """A cubic Bezier from p0 (heading h0) to p3 (heading h3) that approximates a circular turn.

    The control points sit on the tangents at 0.5523 of the distance to the tangents' crossing
    (the classic quarter-circle constant), or at a third of the chord when the tangents are parallel.
    """
    t0 = np.array([np.cos(h0), np.sin(h0)])
    t3 = np.array([np.cos(h3), np.sin(h3)])
    chord = float(np.linalg.norm(p3 - p0))
    cross = t0[0] * t3[1] - t0[1] * t3[0]
    if abs(cross) < 1e-3:
        d0 = d3 = chord / 3.0
    else:
        # p0 + a t0 = p3 - b t3
        rhs = p3 - p0
        a = (rhs[0] * t3[1] - rhs[1] * t3[0]) / cross
        b = (t0[0] * rhs[1] - t0[1] * rhs[0]) / cross
        d0, d3 = 0.5523 * abs(a), 0.5523 * abs(b)
    p1, p2 = p0 + d0 * t0, p3 - d3 * t3
    count = max(int(np.ceil(chord * 1.3 / spacing)), 4)
    t = np.linspace(0.0, 1.0, count)[:, None]
    return ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def strip_polygon(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Closed polygon (n, 2) between two boundary polylines of the same direction."""
    return np.concatenate([right, left[::-1]], axis=0)


def rotation(yaw: float) -> np.ndarray:
    """2x2 rotation matrix."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def to_frame(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Express world points (..., 2) in the frame of ``pose`` (x, y, yaw)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = points - pose[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def oriented_box_corners(centre: np.ndarray, yaw: np.ndarray, length: np.ndarray | float,
                         width: np.ndarray | float) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes, ordered front-left, rear-left, rear-right, front-right.

    Args:
        centre: (..., 2) box centres.
        yaw: (...,) headings.
        length: (...,) or scalar, along the heading.
        width: (...,) or scalar, across it.
    Returns:
        (..., 4, 2) corners.
    """
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    along = np.array([1.0, -1.0, -1.0, 1.0]) * (np.asarray(length)[..., None] / 2)
    across = np.array([1.0, 1.0, -1.0, -1.0]) * (np.asarray(width)[..., None] / 2)
    x = centre[..., :1] + c * along - s * across
    y = centre[..., 1:] + s * along + c * across
    return np.stack([x, y], axis=-1)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners (..., 4, 2) of boxes (..., 5) given as (x, y, length, width, yaw), ordered front-left,
    front-right, rear-right, rear-left (:func:`oriented_box_corners` in the other direction)."""
    corners = oriented_box_corners(boxes[..., :2], boxes[..., 4], boxes[..., 2], boxes[..., 3])
    return corners[..., [0, 3, 2, 1], :]


def local_to_world(local: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Compose ego-frame poses with the ego pose (SE(2)).

    Args:
        local: (..., 3) poses (x forward, y left, yaw) in the frame of ``origin``.
        origin: (3,) world pose of that frame.
    Returns:
        (..., 3) world poses; the yaw is origin yaw + local yaw, not wrapped.
    """
    c, s = np.cos(origin[2]), np.sin(origin[2])
    x = origin[0] + c * local[..., 0] - s * local[..., 1]
    y = origin[1] + s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, origin[2] + local[..., 2]], axis=-1)
