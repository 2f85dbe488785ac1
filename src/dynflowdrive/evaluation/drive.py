"""Drive a planner in the loop in the embedded world (``dynflowdrive drive``; docs/metrics.md "Driving in the loop").

An episode starts at a key frame of a stored scene with the logged ego state. Every 0.5 s the planner's inputs
are rendered from where the ego actually is (cameras, LiDAR BEV where the world has it, the previous frame for
a planner with history, ego status, a command from the route ahead), the planner plans, and for the next 0.5 s
the PDM score's LQR tracker and kinematic bicycle (``metrics.pdm_sim``) follow the plan at 10 Hz while the other
road users move (``data.synthetic.driving``: the log replayed, or the world's own behaviour reacting to the
ego). The episode ends at its time limit, at the route's end, at a collision or on leaving the drivable area;
``metrics.driving`` scores it.

Dimensions: S steps of 0.1 s, T planned waypoints at 0.5 s. Poses are rear-axle (x, y, yaw), world frame unless
named ``local`` (the ego frame at the planning step).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
import torch
from tqdm import tqdm

from dynflowdrive.config import Config, WorldConfig, config_from_dict
from dynflowdrive.data.sample import AGENT_TYPES, PARKED, PEDESTRIAN, Batch, Sample, collate, command_from_trajectory
from dynflowdrive.data.synthetic.dataset import DRIVABLE_RESOLUTION, SyntheticDataset
from dynflowdrive.data.synthetic.driving import (
    AgentFrame,
    LogTraffic,
    Traffic,
    TrafficMode,
    reactive_traffic,
    route_position,
)
from dynflowdrive.data.synthetic.lidar import lidar_bev
from dynflowdrive.data.synthetic.logs import LogMap
from dynflowdrive.data.synthetic.renderer import Renderer
from dynflowdrive.data.synthetic.world.raster import ground_raster, sample_raster
from dynflowdrive.data.synthetic.world.roads import map_from_dict
from dynflowdrive.errors import UserError
from dynflowdrive.geometry import planar as geo
from dynflowdrive.geometry.cameras import make_rig
from dynflowdrive.io.files import read_json
from dynflowdrive.metrics import driving, pdm
from dynflowdrive.metrics import pdm_sim as sim
from dynflowdrive.metrics.closed_loop import extend_to_pdm_horizon
from dynflowdrive.metrics.pdm_sim import WHEELBASE, EgoShape

PlannerFn = Callable[[Batch], torch.Tensor]
FORMAT = "dynflowdrive-drive-v1"
REPLAN_STEPS = 5  # 0.5 s at 10 Hz: the planner's waypoint spacing
ROUTE_END_MARGIN = 5.0  # metres before the route's last point at which an episode has completed it


@dataclass(frozen=True)
class DriveOptions:
    """How episodes run.

    Attributes:
        seconds: the time limit of an episode.
        traffic: "reactive" (the world's behaviour) or "log" (the log replayed).
        start_keyframe: the key frame an episode starts from (>= 1, so that the previous frame exists).
        record: keep what a video needs (front camera, plans, road users at every plan).
    """

    seconds: float = 20.0
    traffic: TrafficMode = "reactive"
    start_keyframe: int = 1
    record: bool = False


@dataclass
class Episode:
    """What one episode did, step by step.

    Attributes:
        scene: "test/scene_00003".
        states: (S + 1, 7) the ego's simulated states.
        frames: (S + 1,) the road users at every step.
        events: collisions, leaving the road, red lights, as dicts with their time.
        termination: "time_limit", "route_end", "collision" or "off_road".
        planned_steps: the time limit in steps.
        expert: (S_planned + 1, 3) the logged expert's poses over the episode's time limit.
        recording: per plan: step, front camera (3, H, W), planned world poses (T, 3), command.
    """

    scene: str
    states: np.ndarray
    frames: list[AgentFrame]
    events: list[dict]
    termination: str
    planned_steps: int
    expert: np.ndarray
    recording: list[dict] = field(default_factory=list)


class WorldCameras:
    """Renders a stored scene's cameras (and LiDAR BEV, where the world has it) at any rear-axle pose.

    Args:
        world: the manifest's world section.
        road_map: the scene's map.
    """

    def __init__(self, world: dict, road_map) -> None:
        rig = make_rig(world["cameras"], world["image_height"], world["image_width"], world["num_cameras"])
        self.renderer = Renderer(rig, supersample=world["supersample"])
        self.ground = ground_raster(road_map)
        self.kerbs = road_map.kerbs() if world["lidar"] else None
        self.lidar_size = world["lidar_bev_size"]

    def __call__(self, pose: np.ndarray, frame: AgentFrame) -> tuple[np.ndarray, np.ndarray | None]:
        """Cameras (V, 3, H, W) uint8 and the LiDAR BEV (1, Hb, Wb) or None."""
        boxes = frame.boxes[:, :7]
        images = self.renderer.render(self.ground, pose, boxes, frame.colours)
        lidar = None
        if self.kerbs is not None:
            lidar = lidar_bev(pose, boxes, self.kerbs, size=self.lidar_size).astype(np.float32)
        return images, lidar


@dataclass
class SceneWorld:
    """A scene as an episode reads it: its log, map polygons, route, drivable raster and cameras.

    Attributes:
        name: "test/scene_00003".
        log: the scene's ``log.npz`` arrays (the logged expert, key frames, calibration, the ego's shape).
        map: its polygons.
        route: (n, 2) the route path, points 1 m apart (``log["route"]``), and ``route_s`` (n,) their arc length.
        drivable: the world drivable raster and its ``origin`` (the samples' ego-centred crops come from it).
        render: pose, road users -> cameras and LiDAR BEV (:class:`WorldCameras`).
    """

    name: str
    log: dict[str, np.ndarray]
    map: LogMap
    route: np.ndarray
    route_s: np.ndarray
    drivable: np.ndarray
    origin: np.ndarray
    render: Callable[[np.ndarray, AgentFrame], tuple[np.ndarray, np.ndarray | None]]

    @classmethod
    def from_dataset(cls, dataset: SyntheticDataset, index: int) -> SceneWorld:
        """Scene ``index`` of a stored split."""
        stored = dataset.scene(index)
        map_data = read_json(dataset.root / dataset.scene_names[index] / "map.json")
        name = f"{dataset.split}/{dataset.scene_names[index].rsplit('/', 1)[-1]}"
        return cls(name, stored.log, LogMap.from_dict(map_data), stored.route, stored.route_s, stored.drivable,
                   stored.origin, WorldCameras(dataset.manifest["world"], map_from_dict(map_data)))

    @property
    def shape(self) -> EgoShape:
        """The ego's box as the log records it."""
        return EgoShape(*map(float, self.log["ego_shape"]))

    @functools.cached_property
    def centreline(self) -> shapely.LineString:
        """The route centreline of the map, for progress."""
        return shapely.linestrings(self.map.centreline)

    def progress(self, poses: np.ndarray) -> np.ndarray:
        """(K,) arc length of the box centres of rear-axle poses (K, 3) along the route centreline."""
        centres, _ = sim.ego_footprint(poses, self.shape)
        return shapely.line_locate_point(self.centreline, shapely.points(centres))


def initial_state(log: dict[str, np.ndarray], step: int) -> np.ndarray:
    """(7,) the logged ego at ``step`` as a bicycle state; the steering angle follows the logged curvature."""
    x, y, yaw, v, a, yaw_rate, kappa = np.asarray(log["ego"][step], dtype=np.float64)
    return np.array([x, y, yaw, v, a, v * yaw_rate, np.arctan(kappa * WHEELBASE)])


def ego_status(state: np.ndarray) -> np.ndarray:
    """The planner's ego status (v_x, v_y, a_x, a_y, yaw rate) of a bicycle state, as the dataset composes it."""
    v, a, steer = state[sim.V], state[sim.AX], state[sim.STEER]
    kappa = np.tan(steer) / WHEELBASE
    return np.array([v, 0.0, a, v * v * kappa, v * kappa], np.float32)


def route_command(world: SceneWorld, pose: np.ndarray, route_s: float, speed: float, horizon: float) -> int:
    """The command from the route: where it lies after ``horizon`` seconds at the current speed, in the ego frame
    (the dataset's rule, with the route standing in for the logged future)."""
    ahead = route_s + max(speed, 0.0) * horizon
    point = np.array([[np.interp(ahead, world.route_s, world.route[:, 0]),
                       np.interp(ahead, world.route_s, world.route[:, 1])]])
    return command_from_trajectory(geo.to_frame(point, pose))


def compose_sample(world: SceneWorld, config: Config, state: np.ndarray, frame: AgentFrame, images: np.ndarray,
                   lidar: np.ndarray | None, prev_images: np.ndarray | None, route_s: float, log_step: int,
                   meta: dict) -> Sample:
    """The planner's sample at the ego's simulated state.

    The inputs are rendered where the ego is. ``gt_trajectory`` holds the logged expert's future poses in the
    ego's frame (only the expert reference row reads it; planners read their inputs alone, ``Planner.forward``),
    the road users are those of now (their futures are unknown: masked), and the command comes from the route.
    """
    data = config.data
    pose = state[:3]
    steps = log_step + REPLAN_STEPS * np.arange(1, data.num_future + 1)
    ego_log = world.log["ego"]
    valid = steps < len(ego_log)
    future = ego_log[np.minimum(steps, len(ego_log) - 1)]
    gt = np.zeros((data.num_future, 3), np.float32)
    gt[:, :2] = geo.to_frame(future[:, :2], pose)
    gt[:, 2] = geo.wrap_angle(future[:, 2] - pose[2])
    gt[~valid] = 0.0
    order = np.argsort(np.hypot(*(frame.boxes[:, :2] - pose[:2]).T), kind="stable")[: data.max_agents]
    agent_boxes = np.zeros((data.max_agents, 5), np.float32)
    agent_boxes[: len(order), :2] = geo.to_frame(frame.boxes[order, :2], pose)
    agent_boxes[: len(order), 2:4] = frame.boxes[order, 3:5]
    agent_boxes[: len(order), 4] = geo.wrap_angle(frame.boxes[order, 6] - pose[2])
    agent_types = np.zeros(data.max_agents, np.int64)
    agent_types[: len(order)] = frame.types[order]
    agent_mask = np.arange(data.max_agents) < len(order)
    route_xy = np.stack([np.interp(route_s + 2.0 * np.arange(data.route_points), world.route_s, world.route[:, i])
                         for i in range(2)], axis=1)
    drivable = sample_raster(world.drivable, world.origin, DRIVABLE_RESOLUTION, pose, data.drivable_cells,
                             data.drivable_resolution)
    command = route_command(world, pose, route_s, float(state[sim.V]), 0.5 * data.num_future)
    return Sample(
        images=images, next_images=np.zeros_like(images), next_valid=False, intrinsics=world.log["intrinsics"],
        extrinsics=world.log["extrinsics"], command=command, ego_status=ego_status(state), gt_trajectory=gt,
        gt_trajectory_mask=valid, agent_boxes=agent_boxes, agent_types=agent_types, agent_mask=agent_mask,
        agent_boxes_future=np.zeros((data.num_future, data.max_agents, 5), np.float32),
        agent_future_mask=np.zeros((data.num_future, data.max_agents), bool), drivable_area=drivable.astype(bool),
        route=geo.to_frame(route_xy, pose).astype(np.float32), lidar_bev=lidar,
        prev_images=prev_images if data.history else None, meta=meta)


def reference_poses(plan_local: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A plan (T, 3) in the ego frame as the LQR's 4 s reference from the current pose: poses (1, 41, 3) and the
    fitted speed and curvature profiles (1, 40) each (T < 8 is extended as the PDM score extends it)."""
    waypoints = geo.local_to_world(extend_to_pdm_horizon(plan_local[None])[0], state[:3])
    poses = sim.interpolate_waypoints(waypoints[None], state[:3])
    velocity = sim.fit_velocity_profile(poses)
    return poses, velocity, sim.fit_curvature_profile(poses, velocity)


def step_checks(world: SceneWorld, state: np.ndarray, frame: AgentFrame, t: float) -> tuple[list[dict], bool]:
    """Collision events and whether the ego is off the road at one step."""
    off_road = driving.is_off_road(state, world.shape, world.map.drivable_area)
    boxes = frame.boxes[:, [0, 1, 6, 3, 4]]
    speeds = np.hypot(frame.boxes[:, 7], frame.boxes[:, 8])
    touched, at_fault = driving.collisions(state, world.shape, boxes, speeds, frame.types == PARKED, off_road,
                                           world.map.lane_polygons)
    events = [{"kind": "collision", "time": t, "track": int(frame.tracks[i]),
               "agent": driving.collision_kind(int(frame.types[i])), "at_fault": bool(fault)}
              for i, fault in zip(touched, at_fault, strict=True)]
    return events, off_road


def drive_episode(world: SceneWorld, planner: PlannerFn, config: Config, options: DriveOptions,
                  traffic: Traffic) -> Episode:
    """Run one episode (see the module docstring).

    Args:
        world: the scene.
        planner: Batch -> planned poses (B, T, 3) in the ego frame.
        config: the planner's config (its data section composes the samples).
        options: time limit, traffic, start, recording.
        traffic: the road users, at the episode's first step.
    """
    start = int(world.log["keyframe_steps"][options.start_keyframe])
    steps = int(round(options.seconds / sim.DT))
    state = initial_state(world.log, start)
    route_s = float(world.log["ego_s"][start])
    frame = traffic.frame()
    previous = LogTraffic(world.log, start - REPLAN_STEPS).frame()
    prev_images, _ = world.render(world.log["ego"][start - REPLAN_STEPS, :3], previous)
    states, frames, events, recording = [state], [frame], [], []
    red_seen: set[tuple[float, float]] = set()
    termination = "time_limit"
    reference = None
    for k in range(steps):
        t = k * sim.DT
        if k % REPLAN_STEPS == 0:
            images, lidar = world.render(state[:3], frame)
            sample = compose_sample(world, config, state, frame, images, lidar, prev_images, route_s, start + k,
                                    {"scene": world.name, "token": f"{world.name}@{t:.1f}", "time": t})
            with torch.no_grad():
                plan = planner(collate([sample])).double().cpu().numpy()[0]
            reference = reference_poses(plan[:, :3], state)
            prev_images = images
            if options.record:
                recording.append({"step": k, "camera": images, "plan": geo.local_to_world(plan[:, :3], state[:3]),
                                  "command": sample.command, "red_light": traffic.red_light()})
        poses, velocity, curvature = reference
        accel, steering_rate = sim.lqr_commands(state[None], k % REPLAN_STEPS, poses, velocity, curvature)
        traffic.advance(np.array([*state[:2], state[sim.YAW], state[sim.V], state[sim.AX]]))
        state = sim.bicycle_step(state[None], accel, steering_rate)[0]
        frame = traffic.frame()
        route_s = route_position(world.route, state[:2], route_s)
        states.append(state)
        frames.append(frame)
        now = (k + 1) * sim.DT
        red = traffic.red_light()
        if np.isfinite(red).all() and tuple(np.round(red, 1)) not in red_seen:
            front_s = float(world.progress(state[None, :3])[0]) + world.shape.length / 2
            stop_s = float(shapely.line_locate_point(world.centreline, shapely.points(red)))
            if driving.passes_red_light(front_s, stop_s):
                red_seen.add(tuple(np.round(red, 1)))
                events.append({"kind": "red_light", "time": now})
        hits, off_road = step_checks(world, state, frame, now)
        events += hits
        if hits:
            termination = "collision"
            break
        if off_road:
            events.append({"kind": "off_road", "time": now})
            termination = "off_road"
            break
        if route_s >= world.route_s[-1] - ROUTE_END_MARGIN:
            termination = "route_end"
            break
    last = min(start + steps, len(world.log["ego"]) - 1)
    return Episode(world.name, np.array(states), frames, events, termination, steps,
                   np.asarray(world.log["ego"][start : last + 1, :3], dtype=np.float64), recording)


def episode_scenes(world: SceneWorld, episode: Episode) -> list[pdm.PDMScene]:
    """The PDM scenes of the episode's 4 s windows (one per replanning), for the TTC and comfort checks."""
    tracks = sorted({int(t) for frame in episode.frames for t in frame.tracks})
    column = {t: j for j, t in enumerate(tracks)}
    count = len(episode.frames)
    boxes = np.zeros((count, len(tracks), 5))
    velocity = np.zeros((count, len(tracks), 2))
    present = np.zeros((count, len(tracks)), bool)
    classes = np.zeros(len(tracks), np.int64)
    for s, frame in enumerate(episode.frames):
        j = np.array([column[int(t)] for t in frame.tracks], dtype=np.int64)
        boxes[s, j] = frame.boxes[:, [0, 1, 6, 3, 4]]
        velocity[s, j] = frame.boxes[:, 7:9]
        present[s, j] = True
        classes[j] = np.where(frame.types == PEDESTRIAN, pdm.AGENT_CLASSES.index("pedestrian"), 0)
    scenes = []
    for w in driving.window_starts(count, REPLAN_STEPS):
        frames = slice(w, w + driving.WINDOW_FRAMES)
        state = episode.states[w]
        scenes.append(pdm.PDMScene(
            ego_pose=state[:3], ego_velocity=np.array([state[sim.V], 0.0]),
            ego_acceleration=np.array([state[sim.AX], state[sim.AY]]), agent_boxes=boxes[frames],
            agent_velocity=velocity[frames], agent_present=present[frames], agent_static=np.zeros(len(tracks), bool),
            drivable_area=world.map.drivable_area, lanes=world.map.lane_polygons, route_lanes=world.map.route_lanes,
            intersections=world.map.intersections, centreline=world.map.centreline, speed_limit=1.0,
            ego_shape=world.shape, agent_class=classes))
    return scenes


def score_episode(world: SceneWorld, episode: Episode) -> dict[str, Any]:
    """The episode's record: what ended it, its infractions, progress, route completion and driving score."""
    driven = len(episode.states) - 1
    progress = world.progress(episode.states[[0, -1], :3])
    expert = world.progress(episode.expert[[0, -1]])
    ego_progress, expert_progress = float(progress[1] - progress[0]), float(expert[1] - expert[0])
    completion = driving.route_completion(ego_progress, expert_progress, driven / episode.planned_steps)
    collisions = [e for e in episode.events if e["kind"] == "collision"]
    at_fault = [e["agent"] for e in collisions if e["at_fault"]]
    red_lights = [e["time"] for e in episode.events if e["kind"] == "red_light"]
    off_road = next((e["time"] for e in episode.events if e["kind"] == "off_road"), None)
    scenes = episode_scenes(world, episode)
    starts = driving.window_starts(len(episode.states), REPLAN_STEPS)
    windows = np.stack([episode.states[w : w + driving.WINDOW_STEPS] for w in starts]) if len(starts) else None
    ttc, comfort = driving.window_checks(scenes, windows) if windows is not None else (np.zeros(0), np.zeros(0))
    distance = float(np.abs(episode.states[:-1, sim.V]).sum() * sim.DT)
    deviation = np.linalg.norm(episode.states[:, :2] - episode.expert[: driven + 1, :2], axis=1).max()
    return {
        "scene": episode.scene,
        "termination": episode.termination,
        "seconds_planned": episode.planned_steps * sim.DT,
        "seconds_driven": driven * sim.DT,
        "distance_m": distance,
        "progress_m": ego_progress,
        "expert_progress_m": expert_progress,
        "progress_ratio": ego_progress / expert_progress if expert_progress >= driving.PROGRESS_THRESHOLD else None,
        "route_completion": 100.0 * completion,
        "max_deviation_m": float(deviation),
        "collisions": collisions,
        "at_fault_collisions": {kind: at_fault.count(kind) for kind in driving.COLLISION_KINDS},
        "off_road_time": off_road,
        "red_light_times": red_lights,
        "ttc_windows": len(ttc),
        "ttc_violations": int((ttc < 1.0).sum()),
        "comfort_windows": len(comfort),
        "comfort_violations": int((comfort < 1.0).sum()),
        "driving_score": driving.driving_score(completion, at_fault, len(red_lights), off_road is not None),
    }


def open_traffic(dataset: SyntheticDataset, index: int, world: SceneWorld, options: DriveOptions) -> Traffic:
    """The episode's road users at its first step: the log, or the world re-run to that step."""
    start = int(world.log["keyframe_steps"][options.start_keyframe])
    if options.traffic == "log":
        return LogTraffic(world.log, start)
    world_config = config_from_dict(dataset.manifest["world"], WorldConfig)
    return reactive_traffic(world_config, int(dataset.manifest["seed"]), dataset.split, index, start, world.log,
                            str(dataset.root / dataset.scene_names[index]))


def check_time_limit(dataset: SyntheticDataset, options: DriveOptions, future_steps: int) -> None:
    """Refuse a start or time limit the scenes' logs cannot hold (the expert's logged future included)."""
    world = dataset.manifest["world"]
    keyframes = int(round(world["scene_seconds"] * world["keyframe_hz"]))
    if not 1 <= options.start_keyframe < keyframes:
        raise UserError(f"--start-keyframe must be in [1, {keyframes - 1}] (key frame 0 has no previous frame), "
                        f"got {options.start_keyframe}")
    every = world["sim_hz"] // world["keyframe_hz"]
    log_seconds = world["scene_seconds"] + world["future_seconds"]
    available = log_seconds - options.start_keyframe * every / world["sim_hz"] - future_steps * sim.DT
    if options.seconds > available + 1e-9:
        raise UserError(f"--seconds {options.seconds:g}: the scenes of {dataset.root} log {log_seconds:g} s, which "
                        f"leaves {available:g} s after key frame {options.start_keyframe}"
                        + (" and the expert's logged future" if future_steps else ""))


def drive(dataset: SyntheticDataset, planner: PlannerFn, config: Config, options: DriveOptions, scenes: int | None,
          expert: bool = False, progress: bool = True) -> tuple[list[dict], list[Episode], dict]:
    """Drive every scene of a split (its first ``scenes``): per-episode records, the episodes and the summary."""
    future_steps = REPLAN_STEPS * config.data.num_future if expert else 0
    check_time_limit(dataset, options, future_steps)
    count = len(dataset.scene_names) if scenes is None else min(scenes, len(dataset.scene_names))
    records, episodes = [], []
    started = time.perf_counter()
    for index in tqdm(range(count), desc=f"driving ({options.traffic} traffic)", unit="episode", disable=not progress):
        world = SceneWorld.from_dataset(dataset, index)
        episode = drive_episode(world, planner, config, options, open_traffic(dataset, index, world, options))
        records.append(score_episode(world, episode))
        episodes.append(episode)
    summary = driving.summarise(records, time.perf_counter() - started)
    summary["agent_types"] = list(AGENT_TYPES)
    return records, episodes, summary
