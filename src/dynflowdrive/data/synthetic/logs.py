"""The synthetic world's scene logs as PDM scenes: the adapter between our data and the pure PDM scorer.

``build_scene_from_log`` turns a stored 10 Hz log and its map at one key frame into a :class:`PDMScene`;
:class:`SyntheticLogs` does it for every sample of a split, with the EP reference trajectory
(``metrics.pdm_reference``) that the scorer takes as input.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from dynflowdrive.io.files import read_json
from dynflowdrive.metrics import pdm
from dynflowdrive.metrics import pdm_sim as sim
from dynflowdrive.metrics.pdm import AGENT_CLASSES, LOG_PEDESTRIAN, MAP_RADIUS, NUM_FRAMES, PDMScene
from dynflowdrive.metrics.pdm_reference import reference_trajectory
from dynflowdrive.metrics.pdm_sim import DT, NAVSIM_EGO, EgoShape


class SyntheticLogs:
    """The PDM scenes of a stored synthetic split; one scene's log and map are kept in memory at a time.

    The EP reference of a scene depends on the scene alone, so it is planned once per process and reused
    by every planner scored on it (the main job scores four on one split); the cache is keyed by the log
    file and its modification time.

    Args:
        root: the dataset folder (``dynflowdrive generate``).
        regulariser: the LQR velocity fit's penalty (``pdm.velocity_regulariser``): the jerk or NavSim's.
    """

    _references: dict[tuple[str, int, int, str], np.ndarray] = {}

    def __init__(self, root: str | Path, regulariser: sim.VelocityRegulariser = "navsim") -> None:
        self.root = Path(root)
        self.regulariser = regulariser
        self._name: str | None = None
        self._log: dict[str, np.ndarray] = {}
        self._map: LogMap | None = None
        self._stamp: tuple[str, int] = ("", 0)

    def _load(self, name: str) -> None:
        if name == self._name:
            return
        folder = self.root / name
        with np.load(folder / "log.npz", allow_pickle=False) as log:
            self._log = {key: log[key] for key in log.files}
        self._map = LogMap.from_dict(read_json(folder / "map.json"))
        self._stamp = self._stamp_of(name)
        self._name = name

    def scene(self, meta: dict) -> pdm.PDMScene:
        """The PDM scene of a sample, from its ``meta`` ("scene": "val/scene_00000", "keyframe": k)."""
        self._load(meta["scene"])
        return build_scene_from_log(self._log, self._map, int(self._log["keyframe_steps"][int(meta["keyframe"])]))

    def scene_and_reference(self, meta: dict) -> tuple[pdm.PDMScene, np.ndarray]:
        """The sample's PDM scene and its EP reference (41, 3), planned at the first request only."""
        scene = self.scene(meta)
        key = (*self._stamp, int(meta["keyframe"]), self.regulariser)
        if key not in self._references:
            self._references[key] = reference_trajectory(scene, self.regulariser)
        return scene, self._references[key]

    def _stamp_of(self, name: str) -> tuple[str, int]:
        """What the reference cache knows a scene's log by: its resolved path and modification time."""
        path = (self.root / name / "log.npz").resolve()
        return str(path), path.stat().st_mtime_ns

    def _key(self, name: str, keyframe: int) -> tuple[str, int, int, str]:
        return *self._stamp_of(name), keyframe, self.regulariser

    def prefetch(self, dataset, workers: int | None = None) -> int:
        """Plan the EP references of every sample of ``dataset`` (a SyntheticDataset of this folder) that the cache
        lacks, one scene per task on ``workers`` processes (None: the CPUs this process may use). A scene's
        reference depends on that scene alone, so they are the same as planned one by one (a test compares them).

        Returns:
            The number of references planned.
        """
        wanted: dict[str, list[int]] = {}
        stamps: dict[str, tuple[str, int]] = {}
        for scene_index, k in dataset.index:
            name = f"{dataset.split}/{dataset.scene_names[scene_index].rsplit('/', 1)[-1]}"
            if name not in stamps:
                stamps[name] = self._stamp_of(name)
            if (*stamps[name], k, self.regulariser) not in self._references:
                wanted.setdefault(name, []).append(k)
        workers = min(len(wanted), workers or len(os.sched_getaffinity(0)))
        if workers < 2:
            planned = [_scene_references(str(self.root), name, ks, self.regulariser) for name, ks in wanted.items()]
        else:
            # fork, as the data loader's workers: the tasks run numpy and shapely only, and a spawned process would
            # have to import the caller's __main__ again (a script read from stdin has none)
            context = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods()
                                                  else "spawn")
            with ProcessPoolExecutor(workers, mp_context=context) as pool:
                planned = list(pool.map(_scene_references, [str(self.root)] * len(wanted), list(wanted),
                                        list(wanted.values()), [self.regulariser] * len(wanted)))
        for (name, keyframes), references in zip(wanted.items(), planned, strict=True):
            for k, reference in zip(keyframes, references, strict=True):
                self._references[(*stamps[name], k, self.regulariser)] = reference
        return sum(map(len, wanted.values()))


def _scene_references(root: str, name: str, keyframes: Sequence[int],
                      regulariser: sim.VelocityRegulariser) -> list[np.ndarray]:
    """The EP references of one scene's key frames (a task of :meth:`SyntheticLogs.prefetch`)."""
    logs = SyntheticLogs(root, regulariser)
    return [logs.scene_and_reference({"scene": name, "keyframe": k})[1] for k in keyframes]


def pdm_logs(dataset, regulariser: sim.VelocityRegulariser = "navsim") -> tuple[SyntheticLogs | None, str]:
    """The PDM scenes of a dataset when it carries what the score needs, and a note saying so or why not.

    Args:
        dataset: a SyntheticDataset (scene logs and maps on disk) or any other source of Samples.
        regulariser: ``pdm.velocity_regulariser``, the LQR velocity fit's penalty (NavSim's by default).
    """
    from dynflowdrive.data.synthetic.dataset import SyntheticDataset

    if isinstance(dataset, SyntheticDataset):
        return SyntheticLogs(dataset.root, regulariser), "NavSim v1.1 PDM score on the stored scene logs and maps"
    return None, (f"PDM score skipped: {type(dataset).__name__} carries no 10 Hz scene logs and maps "
                  "(only the synthetic world does)")


# ---------------------------------------------------------------------------------------- our logs
def _polygon(points: Sequence) -> shapely.Geometry:
    polygon = shapely.Polygon(np.asarray(points, dtype=np.float64))
    return polygon if polygon.is_valid else shapely.make_valid(polygon)


def _direction_at(points: np.ndarray, near: np.ndarray) -> np.ndarray:
    """(2,) travel direction of a polyline (P, 2) at the vertex nearest to ``near`` (2,)."""
    i = int(np.argmin(((points - near) ** 2).sum(axis=1)))
    return points[min(i + 1, len(points) - 1)] - points[max(i - 1, 0)]


def _roadblock_lanes(lanes: Sequence[Mapping], route: Sequence[int]) -> np.ndarray:
    """(L,) the lanes of the route's roadblocks: same-direction lanes of route roads, connectors between them."""
    by_id = {lane["id"]: lane for lane in lanes}
    on_route = set(route)
    for lane_id in route:
        lane = by_id[lane_id]
        if lane["road"] < 0:
            continue
        middle = np.asarray(lane["centreline"])[len(lane["centreline"]) // 2]
        ahead = _direction_at(np.asarray(lane["centreline"]), middle)
        for other in lanes:
            if other["road"] == lane["road"] and _direction_at(np.asarray(other["centreline"]), middle) @ ahead > 0:
                on_route.add(other["id"])
    for lane in lanes:  # connectors from a route lane to a route lane
        ends = set(lane["predecessors"]) | set(lane["successors"])
        if lane["junction"] >= 0 and lane["predecessors"] and lane["successors"] and ends <= on_route:
            on_route.add(lane["id"])
    return np.array([lane["id"] in on_route for lane in lanes])


def _start_speed_limit(road: LogMap, pose: np.ndarray) -> float:
    """Speed limit of the route lane holding the rear axle with the smallest heading error, else the nearest."""
    index = {lane["id"]: i for i, lane in enumerate(road.lanes)}
    keys = []
    for lane_id in road.route:
        lane = road.lanes[index[lane_id]]
        points = np.asarray(lane["centreline"])
        ahead = _direction_at(points, pose[:2])
        error = abs(float(sim.wrap(np.arctan2(ahead[1], ahead[0]) - pose[2])))
        inside = bool(shapely.contains_xy(road.lane_polygons[index[lane_id]], pose[0], pose[1]))
        distance = float(np.sqrt(((points - pose[:2]) ** 2).sum(axis=1).min()))
        keys.append((not inside, error if inside else distance, lane_id))
    return float(road.lanes[index[min(keys)[2]]]["speed_limit"])


def red_connector(road: LogMap, stop_line: np.ndarray) -> shapely.Geometry:
    """The polygon of the route's junction connector that a red light's stop line (2,) guards.

    The world logs where the ego must stop; NavSim's red light is the lane connector behind it, so the
    connector whose centreline starts nearest to the stop line is taken.
    """
    connectors = [i for i, lane in enumerate(road.lanes) if lane["junction"] >= 0 and lane["id"] in road.route]
    if not connectors:
        raise ValueError("the log has a red light but its route crosses no junction")
    starts = np.array([road.lanes[i]["centreline"][0] for i in connectors], dtype=np.float64)
    return road.lane_polygons[connectors[int(np.argmin(((starts - stop_line) ** 2).sum(axis=1)))]]


@dataclass(frozen=True, eq=False)
class LogMap:
    """A scene's ``map.json`` parsed once into the polygons every step of its log shares.

    Attributes:
        lanes: the lane dicts of the map, in file order.
        lane_polygons: (L,) their polygons.
        route_lanes: (L,) which lanes belong to the route's roadblocks.
        route: the route's lane ids, in travel order.
        drivable_area: drivable polygons.
        intersections: junction polygons.
        centreline: (P, 2) the route centreline.
    """

    lanes: tuple[Mapping, ...]
    lane_polygons: tuple[shapely.Geometry, ...]
    route_lanes: np.ndarray
    route: tuple[int, ...]
    drivable_area: tuple[shapely.Geometry, ...]
    intersections: tuple[shapely.Geometry, ...]
    centreline: np.ndarray

    @classmethod
    def from_dict(cls, map_data: Mapping) -> LogMap:
        """Parse a ``roads.map_to_dict`` record."""
        lanes = tuple(map_data["lanes"])
        return cls(lanes=lanes, lane_polygons=tuple(_polygon(lane["polygon"]) for lane in lanes),
                   route_lanes=_roadblock_lanes(lanes, map_data["route_lanes"]),
                   route=tuple(map_data["route_lanes"]),
                   drivable_area=tuple(map(_polygon, map_data["drivable_area"])),
                   intersections=tuple(_polygon(junction["polygon"]) for junction in map_data["junctions"]),
                   centreline=np.asarray(map_data["route"], dtype=np.float64))


def build_scene_from_log(log_arrays: Mapping[str, np.ndarray], map_data: Mapping | LogMap, step: int) -> PDMScene:
    """The PDM scene of a stored synthetic scene at a 10 Hz step of its log.

    Args:
        log_arrays: a scene's ``log.npz`` as arrays (ego (S, 7), boxes (S, M, 9), present (S, M), ...).
        map_data: the scene's parsed ``map.json`` (``roads.map_to_dict``), or its :class:`LogMap` (parse it
            once to build many steps of one scene).
        step: the 10 Hz index of t = 0 in the log.
    Returns:
        The scene: the road users over the next 5 s (moved on at constant velocity past the log's end),
        the map polygons within 100 m of the ego, and from format version 2 logs the ego's red light at
        t = 0 and the ego's own box.
    """
    road = map_data if isinstance(map_data, LogMap) else LogMap.from_dict(map_data)
    ego = np.asarray(log_arrays["ego"], dtype=np.float64)
    if not 0 <= step < len(ego):
        raise ValueError(f"step must be in [0, {len(ego)}), got {step}")
    last = len(ego) - 1
    frames = step + np.arange(NUM_FRAMES)
    logged = np.asarray(log_arrays["boxes"], dtype=np.float64)[np.minimum(frames, last)]  # (F, M, 9)
    beyond = (np.maximum(frames - last, 0) * DT)[:, None]
    boxes = np.stack([logged[..., 0] + beyond * logged[..., 7], logged[..., 1] + beyond * logged[..., 8],
                      logged[..., 6], logged[..., 3], logged[..., 4]], axis=-1)
    pose = ego[step, :3]
    point = shapely.Point(pose[:2])
    keep = [i for i, polygon in enumerate(road.lane_polygons) if shapely.dwithin(polygon, point, MAP_RADIUS)]

    def near(polygons: Sequence[shapely.Geometry]) -> tuple[shapely.Geometry, ...]:
        return tuple(p for p in polygons if shapely.dwithin(p, point, MAP_RADIUS))

    v, a, yaw_rate = ego[step, 3:6]
    red = np.asarray(log_arrays.get("ego_red_light", np.full((len(ego), 2), np.nan)), dtype=np.float64)[step]
    types = np.asarray(log_arrays.get("types", np.zeros(logged.shape[1], np.int64)))
    shape = EgoShape(*map(float, log_arrays["ego_shape"])) if "ego_shape" in log_arrays else NAVSIM_EGO
    return PDMScene(
        ego_pose=pose, ego_velocity=np.array([v, 0.0]), ego_acceleration=np.array([a, v * yaw_rate]),
        agent_boxes=boxes, agent_velocity=logged[..., 7:9].copy(),
        agent_present=np.asarray(log_arrays["present"], bool)[np.minimum(frames, last)],
        agent_static=np.zeros(logged.shape[1], bool), drivable_area=near(road.drivable_area),
        lanes=tuple(road.lane_polygons[i] for i in keep), route_lanes=road.route_lanes[keep],
        intersections=near(road.intersections), centreline=road.centreline,
        speed_limit=_start_speed_limit(road, pose),
        red_lights=(red_connector(road, red),) if np.isfinite(red).all() else (),
        ego_shape=shape, agent_class=np.where(types == LOG_PEDESTRIAN, AGENT_CLASSES.index("pedestrian"), 0))
