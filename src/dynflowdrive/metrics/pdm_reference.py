"""The EP reference of the PDM score: NavSim v1.1's PDM-Closed as its metric cache runs it (docs/metrics.md).

Fifteen proposals follow the route centreline and its +-1 m offsets, each with an IDM speed profile
whose target is a fraction (0.2 to 1.0) of the starting lane's speed limit. Every proposal is simulated
(LQR + bicycle) and scored by the PDM scorer against constant-velocity forecasts of the road users seen
at t = 0, EP normalised across the proposals; the best-scoring proposal's 10 Hz path poses are the
reference, which ``pdm.score_trajectories`` then simulates and scores against the logged road users.

Everything follows NavSim's code (``PDMGenerator``, ``BatchIDMPolicy``, ``PDMObservation``,
``PDMObjectManager``), its quirks included:
- the IDM's free-road exponent is 10; its gap is the leader's progress minus the ego's minus the leader's
  rear length, at least 1 m; its speed is integrated with forward Euler at 0.1 s and never clipped;
- leaders are looked for every second step (2, 4, ..., 40) and held in between; step 1 still sees the
  all-zero leader, a 1 m gap, so a moving ego brakes at the full 3 m/s^2 for 0.1 s;
- a leader is a forecast road user or red light whose polygon meets the driving corridor (the path from
  the ego's start to 5 s at the full speed limit, widened by half the ego's width, square ends) and whose
  centroid projects ahead of the ego's rear axle of the step before; the nearest by the distance between
  the ego's box (of the step before) and its polygon wins, its speed being its t = 0 speed along the ego's
  heading (negative when oncoming, 0 for static objects and red lights); with nothing ahead the path's end
  stands as the leader. The leader record is carried across the five proposals of one path, so a field the
  chosen branch does not write keeps the previous proposal's value, as in NavSim;
- road users are forecast along their heading (reversed when they drive backwards) at their speed, in
  0.2 s steps held for two frames; only the nearest 50 vehicles, 25 pedestrians, 10 bicycles and 50 static
  objects within 100 m of the ego's centre, and none that overlaps the ego at t = 0;
- a red light is the polygon of a red lane connector on the route, a standing object for the leader search
  (ignored when the ego stands wholly inside it at t = 0) but not for the scoring;
- every proposal's pose 0 is the rear axle projected on its path, with the path's heading.
Where our data differ: the path runs from 10 m behind the ego to the end of the scene's route (NavSim's to
the end of up to 30 roadblocks ahead), resampled every 0.5 m; our logs know only the ego's own red light.

Dimensions: R = 15 proposals (paths outer: offsets 0, -1, +1 m; speed fractions inner, so ties go to
the centreline and the slower profile), P path points, M road users. World frame, metres, seconds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely
import shapely.ops

from dynflowdrive.geometry.planar import oriented_box_corners
from dynflowdrive.metrics import pdm_sim as sim
from dynflowdrive.metrics.pdm import AGENT_CLASSES, PDMScene, normalised_progress, pdm_score, score_states

SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
LATERAL_OFFSETS = (0.0, -1.0, 1.0)  # metres, positive to the left
FALLBACK_SPEED = 15.0  # m/s when the lane has no limit
IDM_MIN_GAP, IDM_HEADWAY = 1.0, 1.5  # metres, seconds
IDM_ACCEL, IDM_DECEL, IDM_EXPONENT = 1.5, 3.0, 10.0
LEAD_UPDATE_EVERY = 2  # steps between leading-agent updates
FORECAST_EVERY = 2  # steps each forecast map holds (0.2 s)
CORRIDOR_SECONDS = 5.0  # the corridor reaches 5 s at the full speed limit (the trajectory's 50 steps)
OBSERVATION_RADIUS = 100.0  # metres from the ego's centre
MAX_FORECAST = {"vehicle": 50, "pedestrian": 25, "bicycle": 10}
MAX_STATIC = 50
PATH_SPACING = 0.5  # metres between path points
PATH_BEHIND = 10.0  # metres of centreline kept behind the ego
X_LEAD, V_LEAD, REAR_LEAD = range(3)  # the leader record of the IDM


def forecast_agents(scene: PDMScene) -> np.ndarray:
    """Indices of the road users PDM-Closed forecasts, static objects first, then by class, each nearest first.

    Present at t = 0, centre within 100 m of the ego's centre, at most MAX_STATIC static objects and
    MAX_FORECAST of each class, and not overlapping the ego's box at t = 0 (NavSim's collided tracks).
    """
    now = np.nonzero(scene.agent_present[0])[0]
    centre = sim.ego_footprint(scene.ego_pose, scene.ego_shape)[0]
    distance = np.hypot(*(scene.agent_boxes[0, now, :2] - centre).T)
    near, distance = now[distance <= OBSERVATION_RADIUS], distance[distance <= OBSERVATION_RADIUS]
    static = scene.agent_static[near]
    groups = [(static, MAX_STATIC)] + [(~static & (scene.agent_class[near] == AGENT_CLASSES.index(name)), cap)
                                       for name, cap in MAX_FORECAST.items()]
    keep = np.concatenate([near[member][np.argsort(distance[member], kind="stable")][:cap] for member, cap in groups])
    boxes, shape = scene.agent_boxes[0, keep], scene.ego_shape
    overlapping = sim.boxes_intersect(np.repeat(centre[None], len(keep), axis=0),
                                      np.full(len(keep), scene.ego_pose[2]), np.array([shape.length, shape.width]) / 2,
                                      boxes[:, :2], boxes[:, 2], boxes[:, 3:5] / 2)
    return keep[~overlapping]


def forecast_scene(scene: PDMScene) -> PDMScene:
    """The forecast road users (``forecast_agents``) moved along their heading at their t = 0 speed.

    Frame f holds the forecast of time 0.1 * FORECAST_EVERY * (f // FORECAST_EVERY) s, as PDM-Closed's
    occupancy maps at 0.2 s do; static objects stay put.
    """
    keep = forecast_agents(scene)
    frames = len(scene.agent_present)
    boxes0, velocity0 = scene.agent_boxes[0, keep], scene.agent_velocity[0, keep]
    yaw = boxes0[:, 2]
    backwards = np.abs(sim.wrap(yaw - np.arctan2(velocity0[:, 1], velocity0[:, 0]))) >= np.pi / 2
    heading = np.where(backwards, yaw + np.pi, yaw)
    speed = np.where(scene.agent_static[keep], 0.0, np.hypot(velocity0[:, 0], velocity0[:, 1]))
    velocity = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)  # (M', 2)
    t = (np.arange(frames) // FORECAST_EVERY * FORECAST_EVERY * sim.DT)[:, None, None]
    boxes = np.repeat(boxes0[None], frames, axis=0)
    boxes[..., :2] += t * velocity[None]
    return dataclasses.replace(scene, agent_boxes=boxes, agent_velocity=np.repeat(velocity[None], frames, axis=0),
                               agent_present=np.ones((frames, len(keep)), bool), agent_static=scene.agent_static[keep],
                               agent_class=scene.agent_class[keep])


def active_red_lights(scene: PDMScene) -> tuple[shapely.Geometry, ...]:
    """The scene's red lights but those the ego's box lies wholly within at t = 0 (NavSim's collided ones)."""
    ego = shapely.Polygon(sim.ego_footprint(scene.ego_pose, scene.ego_shape)[1])
    return tuple(light for light in scene.red_lights if not shapely.within(ego, light))


def centreline_paths(scene: PDMScene) -> tuple[np.ndarray, np.ndarray]:
    """The route centreline from just behind the ego to the route's end, resampled, and its lateral offsets.

    Returns:
        paths: (3, P, 3) x, y, unwrapped yaw of each offset path.
        arc: (3, P) arc length along each path.
    """
    line = scene.centreline
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    keep = np.concatenate([[True], np.diff(s) > 1e-6])
    line, s = line[keep], s[keep]
    here = shapely.line_locate_point(shapely.linestrings(line), shapely.Point(scene.ego_pose[:2]))
    target = np.arange(max(here - PATH_BEHIND, 0.0), s[-1], PATH_SPACING)
    target = np.append(target, s[-1]) if s[-1] - target[-1] > 1e-6 else target
    points = np.stack([np.interp(target, s, line[:, 0]), np.interp(target, s, line[:, 1])], axis=1)
    tangent = np.gradient(points, axis=0)
    yaw = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    normal = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    paths = np.stack([np.column_stack([points + offset * normal, yaw]) for offset in LATERAL_OFFSETS])
    steps = np.linalg.norm(np.diff(paths[..., :2], axis=1), axis=-1)
    return paths, np.concatenate([np.zeros((len(paths), 1)), np.cumsum(steps, axis=1)], axis=1)


def path_poses(path: np.ndarray, arc: np.ndarray, progress: np.ndarray) -> np.ndarray:
    """(K, 3) poses at arc lengths (K,) of a path (P, 3), clipped to [1e-5, length], headings wrapped."""
    at = np.clip(progress, 1e-5, arc[-1])
    poses = np.stack([np.interp(at, arc, path[:, column]) for column in range(3)], axis=-1)
    poses[:, 2] = sim.wrap(poses[:, 2])
    return poses


def driving_corridor(path: np.ndarray, arc: np.ndarray, start: float, reach: float, width: float) -> shapely.Geometry:
    """The path's vertices from ``start`` to ``start + reach`` widened by ``width / 2``, square ends."""
    inside = (arc >= start) & (arc <= start + reach)
    if inside.sum() > 1:
        line = shapely.linestrings(path[inside, :2])
    else:  # shorter than one spacing: cut the line itself
        line = shapely.ops.substring(shapely.linestrings(path[:, :2]), start, min(start + reach, arc[-1]))
    return shapely.buffer(line, width / 2, cap_style="square")


def idm_step(progress: np.ndarray, v: np.ndarray, leader: np.ndarray, target: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """One forward-Euler IDM step of 0.1 s (``BatchIDMPolicy.propagate``).

    Args:
        progress: (R,) the rear axle's arc length.
        v: (R,) its speed.
        leader: (R, 3) the leader's progress, speed and rear length (X_LEAD, V_LEAD, REAR_LEAD).
        target: (R,) the target speed.
    Returns:
        The next progress (advanced at the old speed) and speed (not clipped at 0), (R,) each.
    """
    desired_gap = IDM_MIN_GAP + v * IDM_HEADWAY + v * (v - leader[:, V_LEAD]) / (2.0 * np.sqrt(IDM_ACCEL * IDM_DECEL))
    gap = np.maximum(leader[:, X_LEAD] - progress - leader[:, REAR_LEAD], IDM_MIN_GAP)
    accel = IDM_ACCEL * (1.0 - (v / target) ** IDM_EXPONENT - (desired_gap / gap) ** 2)
    return progress + sim.DT * v, v + sim.DT * np.clip(accel, -IDM_DECEL, IDM_ACCEL)


@dataclasses.dataclass(frozen=True)
class _Obstacles:
    """What the leader search of every update step can see: the forecast road users, then the red lights.

    Attributes:
        polygons: (U, K) shapely polygons at each update step (steps 2, 4, ..., 40).
        centroids: (U, K) their centroids.
        speed: (K,) t = 0 speed (0 for static objects and red lights).
        yaw: (K,) t = 0 heading.
        red: (K,) whether it is a red light.
    """

    polygons: np.ndarray
    centroids: np.ndarray
    speed: np.ndarray
    yaw: np.ndarray
    red: np.ndarray

    @classmethod
    def of(cls, forecast: PDMScene, red_lights: tuple[shapely.Geometry, ...], steps: np.ndarray) -> _Obstacles:
        boxes = forecast.agent_boxes[steps]  # (U, M, 5)
        agents = shapely.polygons(oriented_box_corners(boxes[..., :2], boxes[..., 2], boxes[..., 3], boxes[..., 4]))
        lights = np.broadcast_to(np.asarray(red_lights, dtype=object).reshape(1, -1), (len(steps), len(red_lights)))
        polygons = np.concatenate([agents.reshape(len(steps), -1), lights], axis=1).astype(object)
        speed = np.where(forecast.agent_static, 0.0, np.hypot(*forecast.agent_velocity[0].T))
        count = boxes.shape[1]
        return cls(polygons, shapely.centroid(polygons), np.concatenate([speed, np.zeros(len(red_lights))]),
                   np.concatenate([forecast.agent_boxes[0, :, 2], np.zeros(len(red_lights))]),
                   np.arange(count + len(red_lights)) >= count)


def _leaders(obstacles: _Obstacles, chosen: np.ndarray, along: np.ndarray, update: int, shape: sim.EgoShape,
             progress: np.ndarray, poses: np.ndarray, path_length: float) -> np.ndarray:
    """(R', 3) the leader of each proposal of one path (``PDMGenerator._update_leading_agents``).

    One record is carried across the proposals and only the fields of the branch taken are written.

    Args:
        obstacles: what every update step can see.
        chosen: (K',) the obstacles whose polygon meets the path's corridor at this update.
        along: (K',) their centroids' arc length on the path.
        update: the update's row of ``obstacles.polygons``.
        shape: the ego's box.
        progress: (R',) each proposal's rear-axle progress one step before.
        poses: (R', 3) its pose one step before.
        path_length: the path's length (the free-road leader).
    """
    record, leaders = np.zeros(3), np.zeros((len(progress), 3))
    egos = shapely.polygons(sim.ego_footprint(poses, shape)[1])  # (R',)
    for i, ego_progress in enumerate(progress):
        ahead = chosen[along > ego_progress]
        if len(ahead):
            distance = shapely.distance(egos[i], obstacles.polygons[update, ahead])
            k = int(np.argmin(distance))
            record[X_LEAD] = ego_progress + distance[k]
            if not obstacles.red[ahead[k]]:
                record[V_LEAD] = obstacles.speed[ahead[k]] * np.cos(obstacles.yaw[ahead[k]] - poses[i, 2])
        else:  # free road: the path's end stands ahead
            record[X_LEAD], record[REAR_LEAD] = path_length, shape.length / 2
        leaders[i] = record
    return leaders


def idm_proposals(scene: PDMScene, forecast: PDMScene,
                  red_lights: tuple[shapely.Geometry, ...] = ()) -> np.ndarray:
    """The 15 proposals' poses (``PDMGenerator.generate_proposals``).

    Args:
        scene: the scene (ego state, centreline, speed limit).
        forecast: ``forecast_scene(scene)``, the road users the IDM yields to.
        red_lights: ``active_red_lights(scene)``, standing obstacles for the IDM.
    Returns:
        (R, 41, 3) world poses at 10 Hz; pose 0 is the rear axle projected on each path.
    """
    paths, arc = centreline_paths(scene)
    limit = scene.speed_limit if scene.speed_limit > 0 else FALLBACK_SPEED
    target = np.asarray(SPEED_FRACTIONS) * limit
    count, steps = len(SPEED_FRACTIONS), sim.NUM_STATES
    updates = np.arange(LEAD_UPDATE_EVERY, steps, LEAD_UPDATE_EVERY)  # (U,) the steps that look for leaders
    obstacles = _Obstacles.of(forecast, red_lights, updates)
    poses = np.empty((len(paths) * count, steps, 3))
    for p, (path, length) in enumerate(zip(paths, arc, strict=True)):
        line = shapely.linestrings(path[:, :2])
        start = float(shapely.line_locate_point(line, shapely.Point(scene.ego_pose[:2])))
        corridor = driving_corridor(path, length, start, limit * CORRIDOR_SECONDS, scene.ego_shape.width)
        meets = np.asarray(shapely.intersects(obstacles.polygons, corridor), bool)  # (U, K)
        along = np.full(meets.shape, -np.inf)
        along[meets] = shapely.line_locate_point(line, obstacles.centroids[meets])
        progress, v = np.full(count, start), np.full(count, float(scene.ego_velocity[0]))
        rows = slice(p * count, (p + 1) * count)
        poses[rows, 0] = path_poses(path, length, progress)
        leaders = np.zeros((count, 3))  # step 1 sees the record before any update
        for step in range(1, steps):
            if step % LEAD_UPDATE_EVERY == 0:
                u = step // LEAD_UPDATE_EVERY - 1
                chosen = np.nonzero(meets[u])[0]
                leaders = _leaders(obstacles, chosen, along[u, chosen], u, scene.ego_shape, progress,
                                   poses[rows, step - 1], float(length[-1]))
            progress, v = idm_step(progress, v, leaders, target)
            poses[rows, step] = path_poses(path, length, progress)
    return poses


def reference_trajectory(scene: PDMScene, regulariser: sim.VelocityRegulariser = "navsim") -> np.ndarray:
    """The PDM-Closed-style reference: the best of the 15 proposals scored against the forecast.

    Args:
        scene: the scene.
        regulariser: the velocity fit's penalty of the simulation the proposals are scored through.
    Returns:
        (41, 3) world poses at 10 Hz over 0..4 s.
    """
    forecast = forecast_scene(scene)
    proposals = idm_proposals(scene, forecast, active_red_lights(scene))
    start = sim.initial_state(scene.ego_pose, scene.ego_velocity, scene.ego_acceleration)
    raw = score_states(forecast, sim.simulate(proposals, start, regulariser))
    multiplier = raw["nc"] * raw["dac"]
    best = np.full(len(proposals), (raw["progress"] * multiplier).max())  # EP across the proposals
    ep = normalised_progress(raw["progress"], multiplier, best)
    scores = pdm_score(raw["nc"], raw["dac"], ep, raw["ttc"], raw["c"])
    return proposals[int(np.argmax(scores))]
