"""Traffic of one synthetic scene at 10 Hz: IDM vehicles on lane paths, pedestrians, parked cars, the expert.

Every moving vehicle (the expert ego included) follows a fixed chain of lanes and controls only its
speed with the Intelligent Driver Model. What it yields to is found geometrically: any road user
inside the corridor of its path ahead is a leader. At a junction a vehicle waits at the stop line
until no vehicle that holds a conflicting movement (connectors that cross or merge) is inside; among
waiting conflicting movements, the one that has waited longest goes first. A pedestrian on a
crosswalk stops the vehicles whose lane it is on or walking into; pedestrians start to cross only
when every approaching vehicle can still stop comfortably. The expert drives with tighter bounds on
acceleration and jerk than traffic.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from dynflowdrive.data.synthetic.world.roads import RoadMap
from dynflowdrive.geometry import planar as geo

EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = 4.8, 1.9, 1.7
EGO_CENTRE_AHEAD = 1.4  # box centre ahead of the rear axle, metres
EGO_ACCEL = (-6.0, 2.0)  # m/s^2 (NavSim comfort allows up to 2.4)
EGO_JERK = 10.0  # m/s^3
LATERAL_ACCEL = 2.0  # m/s^2 in curves
PATH_SPACING = 1.0  # metres between path points: window indices are plain arithmetic


@dataclass
class Path:
    """A chain of lanes as one polyline with what lies along it."""

    points: np.ndarray  # (n, 2)
    s: np.ndarray  # (n,) arc length
    yaw: np.ndarray  # (n,)
    kappa: np.ndarray  # (n,) signed curvature, smoothed
    limit: np.ndarray  # (n,) speed limit
    junctions: list[tuple[int, int, float, float]]  # (junction, connector lane, s_enter, s_exit)
    crosswalks: list[tuple[int, float, float, np.ndarray]]  # (crosswalk, s_enter, s_exit, middle point)

    @property
    def length(self) -> float:
        """Total length in metres."""
        return float(self.s[-1])

    def pose(self, s: float) -> np.ndarray:
        """(x, y, yaw) at arc length s (clamped to the path), linear between points."""
        last = len(self.s) - 1
        u = min(max(s / PATH_SPACING, 0.0), float(last))
        i = min(int(u), last - 1) if last > 0 else 0
        f = u - i
        j = min(i + 1, last)
        x, y = self.points[i] * (1.0 - f) + self.points[j] * f
        return np.array([x, y, self.yaw[i] if f < 0.5 else self.yaw[j]])


def make_path(road_map: RoadMap, lane_ids: list[int], cw_polygons: list[Polygon]) -> Path:
    """Build a Path over the given lane chain, resampled at exactly PATH_SPACING metres."""
    parts, lane_of_part = [], []
    for k, lane_id in enumerate(lane_ids):
        pts = road_map.lanes[lane_id].centreline
        parts.append(pts if k == 0 else pts[1:])
        lane_of_part.append(np.full(len(parts[-1]), lane_id))
    raw = np.concatenate(parts, axis=0)
    lane_at = np.concatenate(lane_of_part)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(raw, axis=0), axis=1) > 1e-3])
    raw, lane_at = raw[keep], lane_at[keep]
    raw_s = geo.arc_length(raw)
    s = np.arange(0.0, raw_s[-1], PATH_SPACING)
    points = np.stack([np.interp(s, raw_s, raw[:, 0]), np.interp(s, raw_s, raw[:, 1])], axis=1)
    lane_of_point = lane_at[np.clip(np.searchsorted(raw_s, s, side="right") - 1, 0, len(raw_s) - 1)]
    kappa = np.convolve(geo.curvature(points), np.ones(5) / 5, mode="same")
    limit = np.array([road_map.lanes[i].speed_limit for i in lane_of_point])
    junctions = []
    for k, lane_id in enumerate(lane_ids):
        lane = road_map.lanes[lane_id]
        if lane.junction >= 0 and k > 0:
            inside = np.nonzero(lane_at == lane_id)[0]
            junctions.append((lane.junction, lane_id, float(raw_s[inside[0] - 1]), float(raw_s[inside[-1]])))
    crosswalks = []
    line = LineString(raw)
    middles = 0.5 * (raw[:-1] + raw[1:])
    for cw_id, polygon in enumerate(cw_polygons):
        if not line.intersects(polygon):
            continue
        inside = np.nonzero(shapely.contains_xy(polygon.buffer(0.3), middles[:, 0], middles[:, 1]))[0]
        if len(inside):
            s_in, s_out = float(raw_s[inside[0]]), float(raw_s[inside[-1] + 1])
            middle = np.array([np.interp(0.5 * (s_in + s_out), raw_s, raw[:, i]) for i in range(2)])
            crosswalks.append((cw_id, s_in, s_out, middle))
    return Path(points, s, geo.headings(points), kappa, limit, junctions, crosswalks)


@dataclass
class Vehicle:
    """A lane-following vehicle; for the ego, ``s`` is the rear axle, else the box centre."""

    track: int
    path: Path
    s: float
    v: float
    length: float
    width: float
    height: float
    colour: np.ndarray
    is_ego: bool = False
    accel: float = 0.0
    speed_factor: float = 1.0
    headway: float = 1.4
    hesitate_until: float = -1.0

    @property
    def centre_ahead(self) -> float:
        """Path distance from ``s`` to the box centre."""
        return EGO_CENTRE_AHEAD if self.is_ego else 0.0

    def box(self) -> np.ndarray:
        """(x, y, yaw) of the box centre."""
        pose = self.path.pose(self.s)
        if self.is_ego:
            pose[:2] += EGO_CENTRE_AHEAD * np.array([np.cos(pose[2]), np.sin(pose[2])])
        return pose


@dataclass
class Pedestrian:
    """Waits at a crosswalk end, crosses when it is safe, waits, crosses back; or walks a sidewalk."""

    track: int
    position: np.ndarray
    speed: float
    size: np.ndarray  # length, width, height
    colour: np.ndarray
    crosswalk: int = -1  # -1: a sidewalk walker
    target: int = 1  # index of the crosswalk end it walks to
    state: str = "wait"  # wait | cross | walk
    wait_until: float = 0.0
    sidewalk: np.ndarray | None = None  # walker's polyline
    sidewalk_s: float = 0.0
    direction: float = 1.0
    yaw: float = 0.0
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))


def _idm(v: float, v0: float, gap: float, dv: float, a_max: float, b: float, headway: float, s0: float) -> float:
    """Intelligent Driver Model acceleration; ``dv`` is own speed minus the leader's."""
    v0 = max(v0, 0.1)
    free = 1.0 - (v / v0) ** 4
    if not np.isfinite(gap):
        return a_max * free
    s_star = s0 + max(0.0, v * headway + v * dv / (2.0 * np.sqrt(a_max * b)))
    return a_max * (free - (s_star / max(gap, 0.1)) ** 2)
