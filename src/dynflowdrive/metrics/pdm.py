"""The NavSim v1.1 PDM score, closed loop and non-reactive (docs/metrics.md "Closed loop").

A planner's 8 ego-frame poses over 4 s are interpolated to 10 Hz, tracked by the LQR and the kinematic
bicycle model (``pdm_sim``) and the simulated states are scored against the logged road users and the
map: NC (no at-fault collision, {0, 0.5, 1}), DAC (drivable area, {0, 1}), DDC (driving direction,
reported at weight 0 as in v1.1), TTC (time to collision within bound, {0, 1}), EP (ego progress along
the route relative to a PDM-Closed-style reference, ``pdm_reference``) and C (comfort, {0, 1});
PDMS = NC * DAC * (5 EP + 5 TTC + 2 C) / 12 per scene, then the mean over scenes.

Choices where the notes leave room or our world differs from NavSim's:
- Our logs are 10 Hz, so the road users' boxes are taken as logged (no 2 Hz to 10 Hz interpolation and
  none of its single-frame quirk); past the end of a log they move on at their last velocity.
- Parked cars are vehicles (nuPlan labels them so): hitting one costs NC = 0. Our world has no static
  objects (cones, barriers); ``PDMScene.agent_static`` carries them for scenes that do (NC = 0.5).
- On-route lanes are the lanes of the route's roadblocks: every same-direction lane of a route road and
  every connector between two of them.
- Map polygons are those within 100 m of the ego (NavSim's radius); DAC tests every corner against
  every drivable polygon (roads with their shoulders, junctions), strictly inside, as NavSim does.
- EP of each trajectory is normalised against the reference only (NavSim's batch {reference, agent}),
  never against the other candidates, so scoring N trajectories at once equals scoring them one by one.

Dimensions: N trajectories, T = 41 simulated states (0..4 s), F >= 50 agent frames at 10 Hz from t = 0,
M road users, L lanes, E events. World frame metres and radians; ego-frame poses are x forward, y left.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from scipy.signal import savgol_filter

from dynflowdrive.geometry.planar import local_to_world
from dynflowdrive.metrics import pdm_sim as sim
from dynflowdrive.metrics.pdm_sim import AX, AY, DT, NAVSIM_EGO, NUM_STATES, YAW, EgoShape, V

VERSION = "v1.1"
NUM_FRAMES = 51  # agent frames over 0..5 s
MAP_RADIUS = 100.0  # metres of map around the ego (NavSim's metric cache)
STOPPED_SPEED = 5e-2  # m/s: NC, ego and tracks
TTC_STOPPED_SPEED = 5e-3  # m/s: TTC skips an ego slower than this
TTC_OFFSETS = (0, 3, 6, 9)  # steps of 0.1 s: constant-velocity projections at 0, 0.3, 0.6, 0.9 s
AHEAD_ANGLE, BEHIND_ANGLE = np.radians(30.0), np.radians(150.0)
STATIC_PENALTY = 0.5  # NC of an at-fault hit on a static object (0 for vehicles and pedestrians)
DDC_HORIZON = 10  # steps (1 s)
DDC_THRESHOLDS = (2.0, 6.0)  # metres of oncoming progress: below the first 1, below the second 0.5, else 0
PROGRESS_THRESHOLD = 5.0  # metres: below it every compliant trajectory gets EP = 1
WEIGHTS = {"ep": 5.0, "ttc": 5.0, "c": 2.0, "ddc": 0.0}
SCORE_KEYS = ("pdms", "nc", "dac", "ddc", "ttc", "ep", "c")
AGENT_CLASSES = ("vehicle", "pedestrian", "bicycle")  # NavSim's dynamic object types (parked cars are vehicles)
LOG_PEDESTRIAN = 1  # the synthetic logs' type of a pedestrian (data.sample.AGENT_TYPES; kept torch-free here)
# Comfort (section 1.13): strict bounds on Savitzky-Golay filtered signals
LON_ACCEL_BOUNDS = (-4.05, 2.40)
LAT_ACCEL_MAX, JERK_MAX, LON_JERK_MAX = 4.89, 8.37, 4.13
YAW_ACCEL_MAX, YAW_RATE_MAX = 1.93, 0.95
SMOOTHING_WINDOW, YAW_WINDOW = 8, 5
ROUND_DECIMALS = 8


@dataclass(frozen=True, eq=False)
class PDMScene:
    """Everything the PDM score needs of one scene at t = 0, world frame.

    Attributes:
        ego_pose: (3,) rear-axle x, y, yaw.
        ego_velocity: (2,) ego-frame v_x, v_y (m/s).
        ego_acceleration: (2,) ego-frame a_x, a_y (m/s^2).
        agent_boxes: (F, M, 5) x, y, yaw, length, width of every road user at 10 Hz from t = 0, F >= 50.
        agent_velocity: (F, M, 2) world v_x, v_y.
        agent_present: (F, M) whether the road user exists in that frame.
        agent_static: (M,) static objects (NavSim's cones, barriers, signs): always "stopped", NC 0.5.
        drivable_area: drivable polygons (roads with shoulders, junctions).
        lanes: (L,) lane and lane-connector polygons.
        route_lanes: (L,) which lanes belong to the route's roadblocks.
        intersections: junction polygons.
        centreline: (P, 2) the route centreline in the travel direction.
        speed_limit: m/s of the route lane the ego starts on (the reference planner's IDM target).
        red_lights: polygons of the on-route lane connectors whose light is red at t = 0 (NavSim's
            "red_light" objects); only the EP reference stops at them, as PDM-Closed does.
        ego_shape: the ego's box (NavSim's vehicle unless the scene's log says otherwise).
        agent_class: (M,) index into AGENT_CLASSES of every road user (vehicles when not given); the EP
            reference forecasts at most MAX_FORECAST of each class.
    """

    ego_pose: np.ndarray
    ego_velocity: np.ndarray
    ego_acceleration: np.ndarray
    agent_boxes: np.ndarray
    agent_velocity: np.ndarray
    agent_present: np.ndarray
    agent_static: np.ndarray
    drivable_area: tuple[shapely.Geometry, ...]
    lanes: tuple[shapely.Geometry, ...]
    route_lanes: np.ndarray
    intersections: tuple[shapely.Geometry, ...]
    centreline: np.ndarray
    speed_limit: float
    red_lights: tuple[shapely.Geometry, ...] = ()
    ego_shape: EgoShape = NAVSIM_EGO
    agent_class: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("ego_pose", "ego_velocity", "ego_acceleration", "agent_boxes", "agent_velocity", "centreline"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))  # float64 throughout
        for name in ("agent_present", "agent_static", "route_lanes"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=bool))
        present = np.shape(self.agent_present)
        if len(present) != 2 or present[0] < NUM_STATES + TTC_OFFSETS[-1]:
            raise ValueError(f"PDMScene.agent_present must be (F >= {NUM_STATES + TTC_OFFSETS[-1]}, M), got {present}")
        frames, agents = present
        classes = np.zeros(agents, np.int64) if self.agent_class is None else np.asarray(self.agent_class, np.int64)
        object.__setattr__(self, "agent_class", classes)
        if classes.shape != (agents,) or not np.isin(classes, range(len(AGENT_CLASSES))).all():
            raise ValueError(f"PDMScene.agent_class must be ({agents},) indices into {AGENT_CLASSES}")
        expected = {"ego_pose": (3,), "ego_velocity": (2,), "ego_acceleration": (2,),
                    "agent_boxes": (frames, agents, 5), "agent_velocity": (frames, agents, 2),
                    "agent_static": (agents,), "route_lanes": (len(self.lanes),)}
        for name, shape in expected.items():
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"PDMScene.{name} must be {shape}, got {np.shape(getattr(self, name))}")
        object.__setattr__(self, "red_lights", tuple(self.red_lights))
        if not all(isinstance(light, shapely.Polygon | shapely.MultiPolygon) for light in self.red_lights):
            raise ValueError("PDMScene.red_lights must be polygons (the red lane connectors)")
        if np.ndim(self.centreline) != 2 or np.shape(self.centreline)[1] != 2 or len(self.centreline) < 2:
            raise ValueError(f"PDMScene.centreline must be (P >= 2, 2), got {np.shape(self.centreline)}")
        for group in (self.drivable_area, self.lanes, self.intersections, self.red_lights):
            if group:
                shapely.prepare(np.asarray(group, dtype=object))  # cached inside the geometries

    @property
    def agent_stopped(self) -> np.ndarray:
        """(M,) NavSim's "track is stopped": static, or speed <= 0.05 m/s when the track is first seen."""
        first = np.argmax(self.agent_present, axis=0)
        speed = np.hypot(*self.agent_velocity[first, np.arange(len(first))].T)
        return self.agent_static | (speed <= STOPPED_SPEED)


@dataclass(frozen=True, eq=False)
class PDMScores:
    """Sub-scores of N trajectories of one scene, float64 in [0, 1], each (N,).

    Attributes:
        pdms: the PDM score.
        nc: no at-fault collision.
        dac: drivable area compliance.
        ddc: driving direction compliance (weight 0 in v1.1).
        ttc: time to collision within bound.
        ep: ego progress relative to the reference.
        c: comfort.
        progress: raw progress of the ego centre along the centreline over 4 s, metres.
        reference_progress: NC * DAC masked progress of the reference, metres (a float).
    """

    pdms: np.ndarray
    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    ttc: np.ndarray
    ep: np.ndarray
    c: np.ndarray
    progress: np.ndarray
    reference_progress: float

    def row(self, i: int) -> dict[str, float]:
        """Trajectory ``i``'s sub-scores as one row of the per-scene table."""
        return {key: float(getattr(self, key)[i]) for key in SCORE_KEYS}


# ---------------------------------------------------------------------------------------- map areas
def inside_polygons(polygons: Sequence[shapely.Geometry], points: np.ndarray) -> np.ndarray:
    """(P, K) whether each point (P, 2) lies strictly inside each polygon (boundary points are outside)."""
    inside = np.zeros((len(points), len(polygons)), bool)
    if not len(polygons) or not len(points):
        return inside
    bounds = shapely.bounds(np.asarray(polygons, dtype=object))  # (K, 4)
    low, high = points.min(axis=0), points.max(axis=0)
    reachable = (bounds[:, 0] < high[0]) & (bounds[:, 2] > low[0]) & (bounds[:, 1] < high[1]) & (bounds[:, 3] > low[1])
    for k in np.nonzero(reachable)[0]:
        candidate = np.nonzero((points[:, 0] > bounds[k, 0]) & (points[:, 0] < bounds[k, 2])
                               & (points[:, 1] > bounds[k, 1]) & (points[:, 1] < bounds[k, 3]))[0]
        if len(candidate):
            inside[candidate, k] = shapely.contains_xy(polygons[k], points[candidate, 0], points[candidate, 1])
    return inside


def multiple_lanes(lanes: Sequence[shapely.Geometry], corners: np.ndarray) -> np.ndarray:
    """NavSim's MULTIPLE_LANES: corners (P, 4, 2) in more than one lane and no lane holding all four; (P,)."""
    inside = inside_polygons(lanes, corners.reshape(-1, 2)).reshape(len(corners), 4, len(lanes))
    return (inside.any(axis=1).sum(axis=1) > 1) & ~inside.all(axis=1).any(axis=1)


# ---------------------------------------------------------------------------------------- road users
def relevant_agents(scene: PDMScene, centres: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Indices of the road users that can touch any ego box or its TTC projections (a conservative cull)."""
    reach = scene.ego_shape.radius + np.abs(speed).max() * TTC_OFFSETS[-1] * DT
    low, high = centres.reshape(-1, 2).min(axis=0) - reach, centres.reshape(-1, 2).max(axis=0) + reach
    boxes = scene.agent_boxes
    radius = np.hypot(boxes[..., 3], boxes[..., 4]) / 2
    near = ((boxes[..., 0] + radius > low[0]) & (boxes[..., 0] - radius < high[0])
            & (boxes[..., 1] + radius > low[1]) & (boxes[..., 1] - radius < high[1]) & scene.agent_present)
    return np.nonzero(near.any(axis=0))[0]


def overlaps(scene: PDMScene, agents: np.ndarray, centres: np.ndarray, yaw: np.ndarray,
             frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (trajectory, step, road user) where an ego box touches a road user's box.

    Pairs are culled in two conservative stages before the exact test: the bounding boxes of a whole
    trajectory and of a road user's whole track, then the two boxes' circumcircles at each step.

    Args:
        scene: the scene.
        agents: (M',) road users to test.
        centres: (N, T, 2) ego box centres.
        yaw: (N, T) ego headings.
        frames: (T,) the agent frame each step is tested against.
    Returns:
        n, t, m: (E,) each; m indexes the scene's road users.
    """
    boxes = scene.agent_boxes[frames][:, agents]  # (T, M', 5)
    present = scene.agent_present[frames][:, agents]
    shape = scene.ego_shape
    ego_radius = shape.radius
    radius = np.hypot(boxes[..., 3], boxes[..., 4]) / 2  # (T, M')
    low = np.where(present[..., None], boxes[..., :2] - radius[..., None], np.inf).min(axis=0)  # (M', 2)
    high = np.where(present[..., None], boxes[..., :2] + radius[..., None], -np.inf).max(axis=0)
    ego_low, ego_high = centres.min(axis=1) - ego_radius, centres.max(axis=1) + ego_radius  # (N, 2)
    n, j = np.nonzero(((ego_low[:, None] <= high[None]) & (ego_high[:, None] >= low[None])).all(axis=-1))
    dx = centres[n, :, 0] - boxes[:, j, 0].T  # (pairs, T)
    dy = centres[n, :, 1] - boxes[:, j, 1].T
    pair, t = np.nonzero((dx * dx + dy * dy <= (ego_radius + radius[:, j].T) ** 2) & present[:, j].T)
    n, j = n[pair], j[pair]
    hit = sim.boxes_intersect(centres[n, t], yaw[n, t], np.array([shape.length, shape.width]) / 2, boxes[t, j, :2],
                              boxes[t, j, 2], boxes[t, j, 3:5] / 2)
    return n[hit], t[hit], agents[j[hit]]


def first_per_track(n: np.ndarray, m: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Index of the earliest event (by ``order``) of every (trajectory, road user) pair.

    NavSim ignores a track for the rest of a proposal after its first event that is not an
    infraction, so only each track's first event can decide NC and TTC.
    """
    sort = np.lexsort((order, m, n))
    new = np.ones(len(sort), bool)
    new[1:] = (n[sort][1:] != n[sort][:-1]) | (m[sort][1:] != m[sort][:-1])
    return sort[new]


def bearing(states: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(E,) absolute angle between the ego heading and the direction rear axle -> target (E, 2)."""
    d = target - states[:, :2]
    return np.abs(sim.wrap(np.arctan2(d[:, 1], d[:, 0]) - states[:, YAW]))


def ego_speed(states: np.ndarray, start_velocity: np.ndarray | None = None) -> np.ndarray:
    """The ego's speed at every simulated state (N, T): hypot(v_x, v_y), as NavSim reads it.

    A simulated state carries v_x alone (the bicycle model's v_y is 0), so its speed is |v_x|; the first state is
    the logged one, whose ego-frame ``start_velocity`` (v_x, v_y) may have a lateral part. NC's "ego is stopped"
    test and TTC read this speed; the bicycle model keeps v_x.
    """
    speed = np.abs(states[..., V])
    if start_velocity is not None:
        speed = speed.copy()
        speed[..., 0] = np.hypot(*np.asarray(start_velocity, dtype=np.float64)[:2])
    return speed


def collision_at_fault(states: np.ndarray, corners: np.ndarray, boxes: np.ndarray, stopped_track: np.ndarray,
                       off_road: np.ndarray, lanes: Sequence[shapely.Geometry],
                       speed: np.ndarray | None = None) -> np.ndarray:
    """Which ego-box overlaps are the ego's fault (section 1.8): never while the ego stands; always when the
    other road user stands; else when it is hit by the ego's front edge, or from the side while the ego is off
    the road or across lanes, but never from behind.

    Args:
        states: (E,) ego states at the overlaps, (E, 7).
        corners: (E, 4, 2) the ego's corners there, FL, RL, RR, FR.
        boxes: (E, 5) the road users' boxes (x, y, yaw, length, width).
        stopped_track: (E,) whether each road user counts as stopped.
        off_road: (E,) whether the ego is outside the drivable area.
        lanes: the lane polygons that "across lanes" is tested against.
        speed: (E,) the ego's speed there (:func:`ego_speed`); None: |v_x| of ``states``.
    Returns:
        (E,) bool.
    """
    stopped_ego = (np.abs(states[:, V]) if speed is None else speed) <= STOPPED_SPEED
    rear = bearing(states, boxes[:, :2]) > BEHIND_ANGLE
    front = sim.segment_hits_box(corners[:, 0], corners[:, 3], boxes[:, :2], boxes[:, 2], boxes[:, 3:5] / 2)
    lateral = ~(stopped_ego | stopped_track | rear | front)
    area = np.array(off_road, dtype=bool, copy=True)
    area[lateral] |= multiple_lanes(lanes, corners[lateral])
    return ~stopped_ego & (stopped_track | (~rear & (front | area)))


def no_at_fault_collisions(scene: PDMScene, states: np.ndarray, corners: np.ndarray, off_road: np.ndarray,
                           events: tuple[np.ndarray, np.ndarray, np.ndarray],
                           speed: np.ndarray | None = None) -> np.ndarray:
    """NC (section 1.8): the worst at-fault collision; a track is ignored after a not-at-fault one.

    Args:
        scene: the scene.
        states: (N, T, 7) simulated states.
        corners: (N, T, 4, 2) ego corners, FL, RL, RR, FR.
        off_road: (N, T) NON_DRIVABLE_AREA.
        events: (n, t, m) ego-box overlaps at frame t.
        speed: (N, T) the ego's speed (:func:`ego_speed`); None: |v_x| of ``states``.
    Returns:
        (N,) in {0, 0.5, 1}.
    """
    speed = ego_speed(states) if speed is None else speed
    n, t, m = (e[first_per_track(events[0], events[2], events[1])] for e in events)
    at_fault = collision_at_fault(states[n, t], corners[n, t], scene.agent_boxes[t, m], scene.agent_stopped[m],
                                  off_road[n, t], scene.lanes, speed[n, t])
    nc = np.ones(len(states))
    np.minimum.at(nc, n[at_fault], np.where(scene.agent_static[m[at_fault]], STATIC_PENALTY, 0.0))
    return nc


def time_to_collision(scene: PDMScene, agents: np.ndarray, states: np.ndarray, centres: np.ndarray,
                      corners: np.ndarray, off_road: np.ndarray, speed: np.ndarray | None = None) -> np.ndarray:
    """TTC (section 1.11): the ego box moved on at constant velocity for 0, 0.3, 0.6, 0.9 s, at frame t + k.

    Args:
        scene: the scene.
        agents: (M',) road users to test.
        states: (N, T, 7) simulated states.
        centres: (N, T, 2) ego box centres.
        corners: (N, T, 4, 2) ego corners.
        off_road: (N, T) NON_DRIVABLE_AREA.
        speed: (N, T) the ego's speed (:func:`ego_speed`), by which its box is projected; None: |v_x|.
    Returns:
        (N,) in {0, 1}.
    """
    speed = ego_speed(states) if speed is None else speed
    direction = np.stack([np.cos(states[..., YAW]), np.sin(states[..., YAW])], axis=-1)
    steps = np.arange(states.shape[1])
    found = []
    for index, k in enumerate(TTC_OFFSETS):
        shifted = centres + (speed * k * DT)[..., None] * direction
        n, t, m = overlaps(scene, agents, shifted, states[..., YAW], steps + k)
        found.append((n, t, m, np.full(len(n), index)))
    n, t, m, k = (np.concatenate(parts) for parts in zip(*found, strict=True))
    moving = speed[n, t] >= TTC_STOPPED_SPEED  # a slow ego skips the event: no infraction, not ignored
    n, t, m, k = n[moving], t[moving], m[moving], k[moving]
    first = first_per_track(n, m, t * len(TTC_OFFSETS) + k)
    n, t, m, k = n[first], t[first], m[first], k[first]
    angle = bearing(states[n, t], scene.agent_boxes[t + np.asarray(TTC_OFFSETS)[k], m, :2])
    area = off_road[n, t] | multiple_lanes(scene.lanes, corners[n, t])
    area |= inside_polygons(scene.intersections, states[n, t, :2]).any(axis=1)  # rear axle in a junction
    infraction = (angle < AHEAD_ANGLE) | (area & (angle <= BEHIND_ANGLE))
    ttc = np.ones(len(states))
    ttc[n[infraction]] = 0.0
    return ttc


# ---------------------------------------------------------------------------------------- the rest
def driving_direction(scene: PDMScene, centres: np.ndarray) -> np.ndarray:
    """DDC (section 1.10, weight 0 in v1.1): the most centre travel outside the route lanes within 1 s.

    Args:
        scene: the scene.
        centres: (N, T, 2) ego box centres.
    Returns:
        (N,) in {0, 0.5, 1}.
    """
    route = [lane for lane, on in zip(scene.lanes, scene.route_lanes, strict=True) if on]
    on_route = inside_polygons(route, centres.reshape(-1, 2)).any(axis=1).reshape(centres.shape[:2])
    step = np.linalg.norm(np.diff(centres, axis=1), axis=-1) * ~on_route[:, 1:]
    total = np.concatenate([np.zeros((len(centres), 1)), np.cumsum(step, axis=1)], axis=1)  # (N, T)
    before = np.concatenate([np.zeros((len(centres), DDC_HORIZON + 1)), total[:, : -DDC_HORIZON - 1]], axis=1)
    worst = (total - before).max(axis=1)  # sums over windows of 11 samples
    return np.where(worst < DDC_THRESHOLDS[0], 1.0, np.where(worst < DDC_THRESHOLDS[1], 0.5, 0.0))


@functools.cache
def _savgol_operator(size: int, length: int, order: int, deriv: int) -> np.ndarray:
    """(size, size) SciPy's ``savgol_filter`` (mode "interp", delta DT) as the linear map it is.

    One matrix product filters N signals at once, instead of N polynomial fits at the edges.
    """
    return savgol_filter(np.eye(size), length, order, deriv=deriv, delta=DT, axis=0)


def comfort(states: np.ndarray) -> np.ndarray:
    """C (section 1.13): all six strict bounds on Savitzky-Golay filtered signals of the simulated states.

    Args:
        states: (N, T, 7) at DT spacing.
    Returns:
        (N,) in {0, 1}.
    """
    window = states.shape[1]

    def savgol(x: np.ndarray, length: int, order: int, deriv: int = 0) -> np.ndarray:
        return np.round(sim.rows_times(x, _savgol_operator(window, length, order, deriv)), ROUND_DECIMALS)

    ax, ay = states[..., AX], states[..., AY]
    yaw = np.unwrap(states[..., YAW], axis=-1)
    lon_accel = savgol(ax, window, 2)
    checks = [
        (lon_accel > LON_ACCEL_BOUNDS[0]) & (lon_accel < LON_ACCEL_BOUNDS[1]),
        np.abs(savgol(ay, window, 2)) < LAT_ACCEL_MAX,
        np.abs(savgol(savgol(np.hypot(ax, ay), SMOOTHING_WINDOW, 2), window, 2, deriv=1)) < JERK_MAX,
        np.abs(savgol(savgol(ax, SMOOTHING_WINDOW, 2), window, 2, deriv=1)) < LON_JERK_MAX,
        np.abs(savgol(yaw, YAW_WINDOW, 3, deriv=2)) < YAW_ACCEL_MAX,
        np.abs(savgol(yaw, YAW_WINDOW, 2, deriv=1)) < YAW_RATE_MAX,
    ]
    return np.all(np.stack(checks), axis=(0, 2)).astype(np.float64)


def route_progress(centreline: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(N,) raw progress: arc length of the centre at 4 s minus at 0 s on the centreline (P, 2), >= 0.

    When every trajectory starts from the same state (as simulated ones do) the start is projected once.
    """
    line = shapely.linestrings(centreline)
    same = (centres[:, 0] == centres[0, 0]).all()
    start = shapely.line_locate_point(line, shapely.points(centres[:1, 0] if same else centres[:, 0]))
    return np.maximum(shapely.line_locate_point(line, shapely.points(centres[:, -1])) - start, 0.0)


def score_states(scene: PDMScene, states: np.ndarray) -> dict[str, np.ndarray]:
    """Every sub-score but EP of simulated trajectories, and their raw progress.

    Args:
        scene: the scene.
        states: (N, 41, 7) simulated states (``pdm_sim.simulate``); row 0 is the logged state, whose speed is
            hypot of ``scene.ego_velocity`` (:func:`ego_speed`).
    Returns:
        nc, dac, ddc, ttc, c and progress (metres), (N,) each.
    """
    centres, corners = sim.ego_footprint(states, scene.ego_shape)
    off_road = ~inside_polygons(scene.drivable_area, corners.reshape(-1, 2)).any(axis=1)
    off_road = off_road.reshape(corners.shape[:3]).any(axis=-1)  # (N, T) some corner outside every polygon
    speed = ego_speed(states, scene.ego_velocity)  # row 0 of every trajectory is the logged state
    agents = relevant_agents(scene, centres, speed)
    events = overlaps(scene, agents, centres, states[..., YAW], np.arange(states.shape[1]))
    return {"nc": no_at_fault_collisions(scene, states, corners, off_road, events, speed),
            "dac": (~off_road.any(axis=1)).astype(np.float64),
            "ddc": driving_direction(scene, centres),
            "ttc": time_to_collision(scene, agents, states, centres, corners, off_road, speed),
            "c": comfort(states),
            "progress": route_progress(scene.centreline, centres)}


def normalised_progress(progress: np.ndarray, multiplier: np.ndarray, best: np.ndarray) -> np.ndarray:
    """EP (section 1.12, v1.1): NC * DAC masked progress over the batch's best masked progress, 5 m rule.

    Args:
        progress: (N,) raw progress, metres.
        multiplier: (N,) NC * DAC.
        best: (N,) the largest masked progress of the batch each trajectory is compared within.
    Returns:
        (N,) masked / best where best > 5 m, else 1 (0 where NC * DAC = 0).
    """
    masked = progress * multiplier
    ratio = np.divide(masked, best, out=np.zeros_like(masked), where=best > PROGRESS_THRESHOLD)
    return np.where(best > PROGRESS_THRESHOLD, ratio, (multiplier > 0).astype(np.float64))


def pdm_score(nc: np.ndarray, dac: np.ndarray, ep: np.ndarray, ttc: np.ndarray, c: np.ndarray,
              ddc: np.ndarray | float = 0.0) -> np.ndarray:
    """PDMS = NC * DAC * (5 EP + 5 TTC + 2 C + 0 DDC) / 12 (v1.1: DDC weighs 0); arrays broadcast."""
    weighted = WEIGHTS["ep"] * np.asarray(ep) + WEIGHTS["ttc"] * ttc + WEIGHTS["c"] * c + WEIGHTS["ddc"] * ddc
    return np.asarray(nc, dtype=np.float64) * dac * weighted / sum(WEIGHTS.values())


def score_trajectories(scene: PDMScene, trajectories: np.ndarray, reference: np.ndarray,
                       regulariser: sim.VelocityRegulariser = "navsim") -> PDMScores:
    """The PDM score of N planned trajectories of one scene, each against the scene's reference.

    Args:
        scene: the scene (``build_scene_from_log`` or hand-made).
        trajectories: (N, 8, 3) ego-frame rear-axle poses (x, y, yaw) at 0.5, 1.0, ..., 4.0 s.
        reference: (41, 3) world poses of the EP reference at 10 Hz (``pdm_reference.reference_trajectory``
            plans NavSim's; the scorer takes it as input and plans nothing itself).
        regulariser: the LQR velocity fit's penalty, NavSim's (default) or the jerk it is described with
            (``pdm.velocity_regulariser``; pdm_sim.acceleration_regulariser).
    Returns:
        The sub-scores and PDMS of each trajectory.
    """
    trajectories = np.asarray(trajectories, dtype=np.float64)
    if trajectories.ndim != 3 or trajectories.shape[1:] != (sim.NUM_WAYPOINTS, 3):
        raise ValueError(f"trajectories must be (N, {sim.NUM_WAYPOINTS}, 3), got {trajectories.shape}")
    if not np.isfinite(trajectories).all():
        raise ValueError("trajectories must be finite")
    reference = np.asarray(reference, dtype=np.float64)
    if reference.shape != (NUM_STATES, 3):
        raise ValueError(f"reference must be ({NUM_STATES}, 3), got {reference.shape}")
    world = local_to_world(trajectories, scene.ego_pose)
    poses = np.concatenate([reference[None], sim.interpolate_waypoints(world, scene.ego_pose)])  # (1 + N, 41, 3)
    start = sim.initial_state(scene.ego_pose, scene.ego_velocity, scene.ego_acceleration)
    raw = score_states(scene, sim.simulate(poses, start, regulariser))  # index 0: the reference, as NavSim stacks
    multiplier = raw["nc"] * raw["dac"]
    masked_reference = raw["progress"][0] * multiplier[0]
    best = np.maximum(raw["progress"][1:] * multiplier[1:], masked_reference)
    ep = normalised_progress(raw["progress"][1:], multiplier[1:], best)
    sub = {key: value[1:] for key, value in raw.items()}
    return PDMScores(pdms=pdm_score(sub["nc"], sub["dac"], ep, sub["ttc"], sub["c"], sub["ddc"]),
                     nc=sub["nc"], dac=sub["dac"], ddc=sub["ddc"], ttc=sub["ttc"], ep=ep, c=sub["c"],
                     progress=sub["progress"], reference_progress=float(masked_reference))


def aggregate_pdm(rows: Sequence[Mapping[str, float]]) -> dict[str, float | int | str]:
    """Dataset PDMS: the mean over scenes of each scene's PDMS and sub-scores, x 100 as in NavSim's tables.

    Args:
        rows: one row per scene (``PDMScores.row`` of the trajectory the planner chose).
    Returns:
        pdms, nc, dac, ddc, ttc, ep, c on 0-100, the version ("v1.1") and the number of scenes.
    """
    if not rows:
        raise ValueError("aggregate_pdm needs at least one scene")
    table = np.array([[float(row[key]) for key in SCORE_KEYS] for row in rows])
    if not np.isfinite(table).all():
        raise ValueError("every scene's sub-scores must be finite")
    means = 100.0 * table.mean(axis=0)
    return {**{key: float(v) for key, v in zip(SCORE_KEYS, means, strict=True)}, "version": VERSION,
            "scenes": len(rows)}


















