"""The EP reference of the PDM score: a PDM-Closed-style planner (reference/navsim_pdms.md section 1.12).

Fifteen proposals follow the route centreline and its +-1 m offsets, each with an IDM speed profile
whose target is a fraction (0.2 to 1.0) of the starting lane's speed limit. Every proposal is simulated
(LQR + bicycle) and scored by the PDM scorer against constant-velocity forecasts of the road users seen
at t = 0, EP normalised across the proposals; the best-scoring proposal's 10 Hz poses are the
reference, which ``pdm.score_trajectories`` then scores against the logged road users.

Choices where the notes leave room: the leading road user is the nearest one whose box overlaps the
ego-width corridor along the proposal's path ahead of the front bumper, its speed projected on the path;
the IDM integrates with forward Euler at 0.1 s (speed clipped at 0); the proposal's first pose is the
current ego pose and the next 40 lie on its path; the path runs 150 m ahead and its end is no obstacle
(our routes outlast every scene); PDM-Closed's emergency brake is left out. A red light (the scene's
``red_lights``: the stop line of a junction entry refused to the ego at t = 0, kept for the whole
horizon as PDM-Closed keeps the light states of t = 0) is a standing leader at its arc length on every
path, from its stop line on; once the front bumper is past a stop line, it no longer applies.

Dimensions: R = 15 proposals (paths outer: offsets 0, -1, +1 m; speed fractions inner, so ties go to
the centreline and the slower profile), P path points, M road users. World frame, metres, seconds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely

from dynflowdrive.metrics import pdm_sim as sim
from dynflowdrive.metrics.pdm import PDMScene, normalised_progress, pdm_score, score_states

SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
LATERAL_OFFSETS = (0.0, -1.0, 1.0)  # metres, positive to the left
FALLBACK_SPEED = 15.0  # m/s when the lane has no limit
IDM_MIN_GAP, IDM_HEADWAY = 1.0, 1.5  # metres, seconds
IDM_ACCEL, IDM_DECEL, IDM_EXPONENT = 1.5, 3.0, 4.0
LEAD_UPDATE_EVERY = 2  # steps between leading-agent updates
PATH_SPACING = 0.5  # metres between path points
PATH_BEHIND, PATH_AHEAD = 10.0, 150.0  # metres of centreline kept around the ego


def forecast_scene(scene: PDMScene) -> PDMScene:
    """The scene with every road user present at t = 0 moved on at its t = 0 velocity (static ones stay)."""
    now = np.nonzero(scene.agent_present[0])[0]
    frames = len(scene.agent_present)
    velocity = np.where(scene.agent_static[now, None], 0.0, scene.agent_velocity[0, now])  # (M0, 2)
    t = np.arange(frames)[:, None, None] * sim.DT
    boxes = np.repeat(scene.agent_boxes[:1, now], frames, axis=0)
    boxes[..., :2] += t * velocity[None]
    return dataclasses.replace(scene, agent_boxes=boxes, agent_velocity=np.repeat(velocity[None], frames, axis=0),
                               agent_present=np.ones((frames, len(now)), bool), agent_static=scene.agent_static[now])


def centreline_paths(scene: PDMScene) -> tuple[np.ndarray, np.ndarray]:
    """The centreline around the ego, resampled, and its lateral offsets.

    Returns:
        paths: (3, P, 3) x, y, unwrapped yaw of each offset path.
        arc: (3, P) arc length along each path.
    """
    line = scene.centreline
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    keep = np.concatenate([[True], np.diff(s) > 1e-6])
    line, s = line[keep], s[keep]
    here = shapely.line_locate_point(shapely.linestrings(line), shapely.Point(scene.ego_pose[:2]))
    target = np.arange(max(here - PATH_BEHIND, 0.0), min(here + PATH_AHEAD, s[-1]), PATH_SPACING)
    points = np.stack([np.interp(target, s, line[:, 0]), np.interp(target, s, line[:, 1])], axis=1)
    tangent = np.gradient(points, axis=0)
    yaw = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    normal = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    paths = np.stack([np.column_stack([points + offset * normal, yaw]) for offset in LATERAL_OFFSETS])
    steps = np.linalg.norm(np.diff(paths[..., :2], axis=1), axis=-1)
    return paths, np.concatenate([np.zeros((len(paths), 1)), np.cumsum(steps, axis=1)], axis=1)


def project(points: np.ndarray, path: np.ndarray, arc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length and signed lateral offset (left positive) of points (K, 2) on a smooth polyline (P, 2).

    The foot lies on one of the two segments beside the nearest vertex (the path is smooth and finely
    sampled), so only those two are tested.
    """
    dx, dy = points[:, None, 0] - path[None, :, 0], points[:, None, 1] - path[None, :, 1]
    nearest = np.argmin(dx * dx + dy * dy, axis=1)  # (K,)
    best_s, best_d, best_e = np.zeros(len(points)), np.zeros(len(points)), np.full(len(points), np.inf)
    for first in (np.maximum(nearest - 1, 0), np.minimum(nearest, len(path) - 2)):
        segment = path[first + 1] - path[first]
        length = np.maximum(np.linalg.norm(segment, axis=1), 1e-9)
        rel = points - path[first]
        u = np.clip((rel * segment).sum(axis=1) / length**2, 0.0, 1.0)
        error = np.linalg.norm(rel - u[:, None] * segment, axis=1)
        better = error < best_e
        best_e = np.where(better, error, best_e)
        best_s = np.where(better, arc[first] + u * length, best_s)
        best_d = np.where(better, (segment[:, 0] * rel[:, 1] - segment[:, 1] * rel[:, 0]) / length, best_d)
    return best_s, best_d


def corridor_agents(forecast: PDMScene, paths: np.ndarray) -> np.ndarray:
    """Indices of the forecast road users that can enter any path's corridor within 4 s."""
    boxes, speed = forecast.agent_boxes[0], np.hypot(*forecast.agent_velocity[0].T)
    points = paths[..., :2].reshape(-1, 2)
    dx, dy = boxes[:, None, 0] - points[None, :, 0], boxes[:, None, 1] - points[None, :, 1]
    distance = np.sqrt((dx * dx + dy * dy).min(axis=1))
    reach = (forecast.ego_shape.width / 2 + PATH_SPACING + np.hypot(boxes[:, 3], boxes[:, 4]) / 2
             + speed * sim.DT * sim.NUM_STATES)
    return np.nonzero(distance <= reach)[0]


def _leaders(forecast: PDMScene, agents: np.ndarray, paths: np.ndarray, arc: np.ndarray, frame: int,
             front: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gap (metres, front bumper to the leader's nearest point) and leader speed along each proposal's path.

    Args:
        forecast: the forecast scene.
        agents: the road users to consider (``corridor_agents``).
        paths: (3, P, 3) the offset paths.
        arc: (3, P) their arc lengths.
        frame: the forecast frame.
        front: (R,) arc length of each proposal's front bumper on its path.
    Returns:
        gap (R,) (inf when the path ahead is free) and lead speed (R,).
    """
    per_path, half_width = len(SPEED_FRACTIONS), forecast.ego_shape.width / 2
    gap, lead = np.full(len(front), np.inf), np.zeros(len(front))
    boxes, velocity = forecast.agent_boxes[frame, agents], forecast.agent_velocity[frame, agents]
    corners = sim.box_corners(boxes[:, :2], boxes[:, 2], boxes[:, 3], boxes[:, 4])  # (M', 4, 2)
    for p in range(len(paths)):
        ends = slice(p * per_path, (p + 1) * per_path)
        _, centre_offset = project(boxes[:, :2], paths[p, :, :2], arc[p])
        near = np.nonzero(np.abs(centre_offset) <= half_width + np.hypot(boxes[:, 3], boxes[:, 4]) / 2)[0]
        if not len(near):
            continue
        s, d = project(corners[near].reshape(-1, 2), paths[p, :, :2], arc[p])
        s, d = s.reshape(-1, 4), d.reshape(-1, 4)
        in_corridor = (d.min(axis=1) <= half_width) & (d.max(axis=1) >= -half_width)
        idx = np.minimum(np.searchsorted(arc[p], s.min(axis=1)), arc.shape[1] - 1)
        along = velocity[near, 0] * np.cos(paths[p, idx, 2]) + velocity[near, 1] * np.sin(paths[p, idx, 2])
        ahead = in_corridor[None] & (s.max(axis=1)[None] > front[ends, None])  # (per_path, M)
        gaps = np.where(ahead, np.maximum(s.min(axis=1)[None] - front[ends, None], 0.0), np.inf)
        first = np.argmin(gaps, axis=1)
        closer = gaps[np.arange(per_path), first] < gap[ends]
        gap[ends] = np.where(closer, gaps[np.arange(per_path), first], gap[ends])
        lead[ends] = np.where(closer, np.maximum(along[first], 0.0), 0.0)
    return gap, lead


def red_light_arcs(scene: PDMScene, paths: np.ndarray, arc: np.ndarray) -> np.ndarray:
    """(3, lights) arc length of each red light's stop line on each offset path."""
    if not len(scene.red_lights):
        return np.zeros((len(paths), 0))
    return np.stack([project(scene.red_lights, paths[p, :, :2], arc[p])[0] for p in range(len(paths))])


def idm_acceleration(v: np.ndarray, target: np.ndarray, gap: np.ndarray, lead: np.ndarray) -> np.ndarray:
    """Intelligent Driver Model acceleration, clipped to [-IDM_DECEL, IDM_ACCEL] (all (R,))."""
    desired_gap = IDM_MIN_GAP + v * IDM_HEADWAY + v * (v - lead) / (2.0 * np.sqrt(IDM_ACCEL * IDM_DECEL))
    interaction = np.where(np.isfinite(gap), (desired_gap / np.maximum(gap, 1e-3)) ** 2, 0.0)
    accel = IDM_ACCEL * (1.0 - (v / target) ** IDM_EXPONENT - interaction)
    return np.clip(accel, -IDM_DECEL, IDM_ACCEL)


def idm_proposals(scene: PDMScene, forecast: PDMScene) -> np.ndarray:
    """The 15 proposals' poses.

    Args:
        scene: the scene (ego state, centreline, speed limit).
        forecast: ``forecast_scene(scene)``, the road users the IDM yields to.
    Returns:
        (R, 41, 3) world poses at 10 Hz; pose 0 is the ego pose.
    """
    paths, arc = centreline_paths(scene)
    agents = corridor_agents(forecast, paths)
    count = len(SPEED_FRACTIONS)
    path_of = np.repeat(np.arange(len(paths)), count)
    start = np.array([project(scene.ego_pose[None, :2], paths[p, :, :2], arc[p])[0][0] for p in range(len(paths))])
    progress = start[path_of].astype(np.float64)
    limit = scene.speed_limit if scene.speed_limit > 0 else FALLBACK_SPEED
    target = np.tile(np.asarray(SPEED_FRACTIONS) * limit, len(paths))
    v = np.full(len(progress), float(scene.ego_velocity[0]))
    red = red_light_arcs(scene, paths, arc)[path_of]  # (R, lights)
    front = scene.ego_shape.front
    history = np.empty((sim.NUM_STATES, len(progress)))
    history[0] = progress
    for step in range(sim.NUM_STATES - 1):
        if step % LEAD_UPDATE_EVERY == 0:
            gap, lead = _leaders(forecast, agents, paths, arc, step, progress + front)
            ahead = red - (progress + front)[:, None]  # (R, lights) front bumper to each stop line
            red_gap = np.where(ahead >= 0.0, ahead, np.inf).min(axis=1, initial=np.inf)
            gap, lead = np.minimum(gap, red_gap), np.where(red_gap < gap, 0.0, lead)
        else:
            gap = gap - v * sim.DT + lead * sim.DT  # the leader and the ego moved since the update
        accel = idm_acceleration(v, target, gap, lead)
        progress = progress + v * sim.DT
        v = np.maximum(v + accel * sim.DT, 0.0)
        history[step + 1] = progress
    poses = np.empty((len(progress), sim.NUM_STATES, 3))
    for r, p in enumerate(path_of):
        for column in range(3):
            poses[r, :, column] = np.interp(history[:, r], arc[p], paths[p, :, column])
    poses[:, 0] = scene.ego_pose
    return poses


def reference_trajectory(scene: PDMScene, regulariser: sim.VelocityRegulariser = "jerk") -> np.ndarray:
    """The PDM-Closed-style reference: the best of the 15 proposals scored against the forecast.

    Args:
        scene: the scene.
        regulariser: the velocity fit's penalty of the simulation the proposals are scored through.
    Returns:
        (41, 3) world poses at 10 Hz over 0..4 s.
    """
    forecast = forecast_scene(scene)
    proposals = idm_proposals(scene, forecast)
    start = sim.initial_state(scene.ego_pose, scene.ego_velocity, scene.ego_acceleration)
    raw = score_states(forecast, sim.simulate(proposals, start, regulariser))
    multiplier = raw["nc"] * raw["dac"]
    best = np.full(len(proposals), (raw["progress"] * multiplier).max())  # EP across the proposals
    ep = normalised_progress(raw["progress"], multiplier, best)
    scores = pdm_score(raw["nc"], raw["dac"], ep, raw["ttc"], raw["c"])
    return proposals[int(np.argmax(scores))]
