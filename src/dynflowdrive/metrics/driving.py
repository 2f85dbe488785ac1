"""Closed-loop driving metrics of episodes in the embedded world (docs/metrics.md "Driving in the loop").

Pure functions of what an episode recorded: the ego's 10 Hz states, the road users' boxes at every step, the
map's polygons, the route. The checks reuse the PDM score's own pieces (``pdm``): its box overlap and
at-fault rule for collisions, its drivable-area test for leaving the road, and its TTC and comfort
sub-scores on 4 s windows of the driven states. The driving score follows the CARLA leaderboard's form,
route completion times one penalty factor per infraction.

Dimensions: S steps of 0.1 s; N road users of a step; W windows. States are rows of ``pdm_sim`` (x, y, yaw,
v, a_x, a_y, steering angle), rear axle, world frame.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import shapely

from dynflowdrive.data.sample import AGENT_TYPES, PARKED, PEDESTRIAN
from dynflowdrive.metrics import pdm
from dynflowdrive.metrics import pdm_sim as sim
from dynflowdrive.metrics.pdm_sim import NUM_STATES, EgoShape

# the CARLA leaderboard's penalty factors; leaving the road counts as its "collision with the static layout"
COLLISION_PENALTIES = {"pedestrian": 0.50, "vehicle": 0.60, "parked": 0.65}
RED_LIGHT_PENALTY = 0.70
OFF_ROAD_PENALTY = 0.65
OFF_ROAD_TOLERANCE = 0.3  # metres a corner may stray outside the drivable area (nuPlan's closed-loop threshold)
RED_LIGHT_MARGIN = 1.0  # metres past the stop line the front bumper may creep (the junction entry lies there)
PROGRESS_THRESHOLD = 5.0  # metres: an expert that moves less is not a yardstick of progress
WINDOW_STEPS = NUM_STATES  # the PDM score's 4 s of states; TTC looks 0.9 s further
WINDOW_FRAMES = NUM_STATES + pdm.TTC_OFFSETS[-1]
COLLISION_KINDS = tuple(COLLISION_PENALTIES)


def collision_kind(agent_type: int) -> str:
    """"vehicle", "pedestrian" or "parked" for an index into ``data.sample.AGENT_TYPES``."""
    if agent_type == PEDESTRIAN:
        return "pedestrian"
    return "parked" if agent_type == PARKED else "vehicle"


def collisions(state: np.ndarray, shape: EgoShape, boxes: np.ndarray, speeds: np.ndarray, parked: np.ndarray,
               off_road: bool, lanes: Sequence[shapely.Geometry]) -> tuple[np.ndarray, np.ndarray]:
    """The road users the ego's box touches at one step, and whether each touch is the ego's fault.

    Args:
        state: (7,) the ego.
        shape: the ego's box.
        boxes: (N, 5) road users (x, y, yaw, length, width).
        speeds: (N,) their speeds, m/s.
        parked: (N,) parked cars (always standing).
        off_road: whether the ego is outside the drivable area at this step.
        lanes: lane polygons, for the PDM rule's "across lanes".
    Returns:
        indices (K,) of the touched road users and (K,) bool at fault (``pdm.collision_at_fault``).
    """
    centre, corners = sim.ego_footprint(state, shape)
    hit = sim.boxes_intersect(np.broadcast_to(centre, (len(boxes), 2)), np.full(len(boxes), state[sim.YAW]),
                              np.array([shape.length, shape.width]) / 2, boxes[:, :2], boxes[:, 2], boxes[:, 3:5] / 2)
    touched = np.nonzero(hit)[0]
    stopped = parked[touched] | (speeds[touched] <= pdm.STOPPED_SPEED)
    count = len(touched)
    at_fault = pdm.collision_at_fault(np.broadcast_to(state, (count, len(state))), np.broadcast_to(
        corners, (count, 4, 2)), boxes[touched], stopped, np.full(count, off_road), lanes)
    return touched, at_fault


def is_off_road(state: np.ndarray, shape: EgoShape, drivable: Sequence[shapely.Geometry]) -> bool:
    """Whether a corner of the ego's box lies more than OFF_ROAD_TOLERANCE outside every drivable polygon
    (the PDM score's DAC test with nuPlan's closed-loop allowance)."""
    _, corners = sim.ego_footprint(state, shape)
    outside = corners[~pdm.inside_polygons(drivable, corners).any(axis=1)]
    if not len(outside):
        return False
    distance = shapely.distance(np.asarray(drivable, dtype=object)[None, :], shapely.points(outside)[:, None])
    return bool((distance.min(axis=1) > OFF_ROAD_TOLERANCE).any())


def passes_red_light(front_s: float, stop_s: float) -> bool:
    """Whether the front bumper, at arc length ``front_s`` along the route, has entered the junction whose stop
    line lies at ``stop_s`` (more than RED_LIGHT_MARGIN past it)."""
    return front_s > stop_s + RED_LIGHT_MARGIN


def window_starts(steps: int, every: int) -> np.ndarray:
    """First steps of the 4 s windows the TTC and comfort checks score, one per replanning (``every`` steps),
    for an episode of ``steps`` recorded states; a window needs WINDOW_FRAMES of road users."""
    return np.arange(0, max(steps - WINDOW_FRAMES + 1, 0), every)


def window_checks(scenes: Sequence[pdm.PDMScene], states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The PDM score's TTC and comfort sub-scores of driven 4 s windows.

    Args:
        scenes: (W,) each window's road users from its first step on (F >= WINDOW_FRAMES) and the map.
        states: (W, 41, 7) the driven states of each window.
    Returns:
        ttc (W,) and comfort (W,), 1.0 where the window passes.
    """
    if not len(scenes):
        return np.zeros(0), np.zeros(0)
    ttc = np.empty(len(scenes))
    for w, scene in enumerate(scenes):
        window = states[w : w + 1]
        centres, corners = sim.ego_footprint(window, scene.ego_shape)
        off_road = ~pdm.inside_polygons(scene.drivable_area, corners.reshape(-1, 2)).any(axis=1)
        off_road = off_road.reshape(corners.shape[:3]).any(axis=-1)
        agents = pdm.relevant_agents(scene, centres, window[..., sim.V])
        ttc[w] = pdm.time_to_collision(scene, agents, window, centres, corners, off_road)[0]
    return ttc, pdm.comfort(states)


def route_completion(progress: float, expert_progress: float, driven_fraction: float) -> float:
    """The share of the episode's route the ego completed, in [0, 1].

    The episode's route is the stretch the logged expert drove in the same time; where the expert moved less
    than PROGRESS_THRESHOLD (it waited), the share is the fraction of the episode's time the ego survived.
    """
    if expert_progress < PROGRESS_THRESHOLD:
        return float(np.clip(driven_fraction, 0.0, 1.0))
    return float(np.clip(progress / expert_progress, 0.0, 1.0))


def driving_score(completion: float, at_fault: Sequence[str], red_lights: int, off_road: bool) -> float:
    """Route completion (0-1) times every infraction's penalty factor, 0-100.

    Args:
        completion: ``route_completion``.
        at_fault: the kind of each at-fault collision ("vehicle", "pedestrian", "parked").
        red_lights: junctions entered without the grant.
        off_road: whether the ego left the drivable area.
    """
    penalty = np.prod([COLLISION_PENALTIES[kind] for kind in at_fault]) if at_fault else 1.0
    penalty *= RED_LIGHT_PENALTY**red_lights * (OFF_ROAD_PENALTY if off_road else 1.0)
    return float(100.0 * completion * penalty)


def summarise(episodes: Sequence[Mapping], wall_seconds: float) -> dict:
    """The aggregate of per-episode records (``evaluation.drive.score_episode``): means, rates per km, counts."""
    count = len(episodes)
    km = sum(e["distance_m"] for e in episodes) / 1000.0

    def mean(key: str) -> float:
        values = [e[key] for e in episodes if e[key] is not None]  # progress_ratio: None where the expert stood
        return float(np.mean(values)) if values else float("nan")

    def per_km(value: float) -> float:
        return value / km if km > 0 else float("nan")

    at_fault = {kind: sum(e["at_fault_collisions"][kind] for e in episodes) for kind in COLLISION_KINDS}
    windows = {name: sum(e[f"{name}_windows"] for e in episodes) for name in ("ttc", "comfort")}
    violations = {name: sum(e[f"{name}_violations"] for e in episodes) for name in ("ttc", "comfort")}
    simulated = sum(e["seconds_driven"] for e in episodes)
    terminations: dict[str, int] = {}
    for e in episodes:
        terminations[e["termination"]] = terminations.get(e["termination"], 0) + 1
    return {
        "episodes": count,
        "driving_score": mean("driving_score"),
        "route_completion": mean("route_completion"),
        "progress_ratio": mean("progress_ratio"),
        "max_deviation_m": mean("max_deviation_m"),
        "km": km,
        "at_fault_collisions": at_fault,
        "at_fault_collisions_per_km": per_km(sum(at_fault.values())),
        "at_fault_collisions_per_km_by_kind": {kind: per_km(n) for kind, n in at_fault.items()},
        "collisions_not_at_fault": sum(len(e["collisions"]) - sum(c["at_fault"] for c in e["collisions"])
                                       for e in episodes),
        "off_road_episodes": sum(e["off_road_time"] is not None for e in episodes),
        "red_light_infractions": sum(len(e["red_light_times"]) for e in episodes),
        "red_light_infractions_per_km": per_km(sum(len(e["red_light_times"]) for e in episodes)),
        "ttc_violation_rate": violations["ttc"] / windows["ttc"] if windows["ttc"] else float("nan"),
        "comfort_violation_rate": violations["comfort"] / windows["comfort"] if windows["comfort"] else float("nan"),
        "terminations": terminations,
        "simulated_seconds": simulated,
        "wall_seconds": wall_seconds,
        "simulated_seconds_per_wall_second": simulated / wall_seconds if wall_seconds > 0 else float("nan"),
        "agent_types": list(AGENT_TYPES),
    }
