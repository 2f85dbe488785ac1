"""Write a synthetic dataset as a nuScenes v1.0 dataset that the real devkit loads (`dynflowdrive export-nuscenes`).

The nuScenes loader and cache are tested on it: ``NuScenes(version=..., dataroot=OUT)`` reads what this
writes, and our loader must give back the synthetic dataset's own samples. Layout under OUT (what the
devkit reads)::

    OUT/<version>/*.json                 the 13 tables (every field of the v1.0 schema)
    OUT/samples/CAM_*/*.jpg              key-frame camera images
    OUT/samples/LIDAR_TOP/*.pcd.bin      key-frame point clouds, (N, 5) float32 x, y, z, intensity, ring
    OUT/sweeps/LIDAR_TOP/*.pcd.bin       the non-key-frame sweeps at the simulation rate (10 Hz)
    OUT/maps/<token>.png                 one drivable-area mask per location, 0.1 m per pixel (the map table)
    OUT/maps/expansion/<location>.json   the map expansion v1.3: drivable area, lanes, lane connectors,
                                         pedestrian crossings, arcline paths and connectivity, all 4 locations
    OUT/can_bus/scene-NNNN_{pose,route}.json   CAN bus expansion messages at the simulation rate
    OUT/dynflowdrive_export.json         which synthetic scene became which nuScenes scene, and the source

Frames. The global frame of a location is the synthetic world frame of each scene shifted by a per-scene
offset, so that the scenes sharing one of the 4 real location names lie side by side at positive
coordinates (the map masks start at the global origin). ``ego_pose`` is the rear axle, as in nuScenes.
LIDAR_TOP is mounted like nuScenes' (0.94 m ahead of the rear axle, 1.84 m up) with an exact -90 degree
yaw (sensor x right, y forward), no tilt. Cameras keep the synthetic rig. Every sample_data of a key
frame shares that frame's pose (the real cameras fire a few ms apart).

Annotations. Every road user present at a key frame gets a box (centre, size as width/length/height,
yaw quaternion): moving vehicles are ``vehicle.car`` (``vehicle.truck`` from 6 m long), parked cars
``vehicle.car`` with attribute ``vehicle.parked``, pedestrians ``human.pedestrian.adult``.
``num_lidar_pts`` counts the key-frame LiDAR returns inside the box (2D ray casting of data/synthetic/lidar.py,
so occluded and distant agents have none); there is no radar. Category tokens depend only on the
name, so the table can be rewritten in either list order (``write_category_table``).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from tqdm import tqdm

from dynflowdrive import __version__
from dynflowdrive.data.sample import PARKED, PEDESTRIAN
from dynflowdrive.data.store import MANIFEST, check_files, read_manifest
from dynflowdrive.data.synthetic.lidar import LidarSensor, lidar_points
from dynflowdrive.data.synthetic.world.roads import map_from_dict
from dynflowdrive.errors import DatasetError, UserError
from dynflowdrive.geometry import planar as geo
from dynflowdrive.io.files import atomic_write_text, read_json, sha256
from dynflowdrive.io.kinds import EXPORT_RECORD
from dynflowdrive.io.outputs import staged_folder

LOCATIONS = ("boston-seaport", "singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown")
# [width, height] in metres of the real maps (the devkit's NuScenesMap docstring): the canvas of an unused location
REAL_CANVAS = {"boston-seaport": (2979.5, 2118.1), "singapore-onenorth": (1585.6, 2025.0),
               "singapore-hollandvillage": (2808.3, 2922.9), "singapore-queenstown": (3228.6, 3687.1)}
# category.json of nuScenes v1.0 in its list order (the order VAD's cat2idx enumerates)
CATEGORIES_V1 = (
    "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.wheelchair", "human.pedestrian.stroller",
    "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.construction_worker",
    "animal", "vehicle.car", "vehicle.motorcycle", "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid",
    "vehicle.truck", "vehicle.construction", "vehicle.emergency.ambulance", "vehicle.emergency.police",
    "vehicle.trailer", "movable_object.barrier", "movable_object.trafficcone", "movable_object.pushable_pullable",
    "movable_object.debris", "static_object.bicycle_rack",
)
ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving")
VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
VERSION_SPLITS = {"v1.0-trainval": ("train", "val"), "v1.0-mini": ("mini_train", "mini_val")}
CAN_BUS_MISSING = set(range(161, 177)) | set(range(309, 315))  # scene numbers the CAN bus API refuses
LIDAR_TRANSLATION = (0.943713, 0.0, 1.84023)  # metres, ego frame, like the nuScenes LIDAR_TOP
LIDAR_YAW = -np.pi / 2  # sensor x right, y forward
LIDAR_RANGE = 70.0  # metres
MAP_RESOLUTION = 0.1  # metres per pixel of the map table's masks (the devkit's native resolution)
MAP_MARGIN = 60.0  # metres around each scene's content in its location's canvas
BASE_UTIME = 1_533_000_000_000_000  # microseconds
SCENE_GAP_US = 1_000_000_000  # scenes start 1000 s apart
EXPORT_FORMAT = "dynflowdrive-nuscenes-export"


def token(*parts: object) -> str:
    """A deterministic 32-hex-digit token (the nuScenes format) naming a record."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def yaw_quaternion(yaw: float) -> list[float]:
    """(w, x, y, z) of a rotation by ``yaw`` radians about z."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def matrix_quaternion(rotation: np.ndarray) -> list[float]:
    """(w, x, y, z) of a 3x3 rotation matrix (the largest-component branch, numerically stable)."""
    m = np.asarray(rotation, np.float64)
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0] * 4
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q) * (1.0 if q[0] >= 0 else -1.0)
    return [float(v) for v in q / np.linalg.norm(q)]


def official_scene_names(version: str, split: str, count: int) -> list[str]:
    """The first ``count`` scene names of the official ``split`` of ``version`` that have CAN bus data.

    Args:
        version: "v1.0-trainval" or "v1.0-mini".
        split: "train" or "val".
        count: how many names.
    Returns:
        Names such as "scene-0001", from ``nuscenes.utils.splits``.
    """
    from nuscenes.utils import splits

    if version not in VERSION_SPLITS:
        raise UserError(f"version must be one of {', '.join(VERSION_SPLITS)}, got {version!r}")
    official = VERSION_SPLITS[version][("train", "val").index(split)]
    names = [n for n in getattr(splits, official) if int(n[-4:]) not in CAN_BUS_MISSING]
    if count > len(names):
        raise UserError(f"{version} has {len(names)} {split} scene names, the synthetic dataset {count} scenes "
                         f"(export to v1.0-trainval)")
    return names[:count]


def category_records(order: Literal["v1.0", "lidarseg"]) -> list[dict]:
    """The category table: the 23 v1.0 classes in their list order, or the 32 lidarseg classes by index."""
    from nuscenes.utils.color_map import get_colormap

    if order == "v1.0":
        return [{"token": token("category", n), "name": n, "description": n} for n in CATEGORIES_V1]
    if order == "lidarseg":  # the devkit's colormap lists the lidarseg classes in index order
        return [{"token": token("category", n), "name": n, "description": n, "index": i}
                for i, n in enumerate(get_colormap())]
    raise ValueError(f"category order must be 'v1.0' or 'lidarseg', got {order!r}")


def write_category_table(dataroot: str | Path, version: str, order: Literal["v1.0", "lidarseg"]) -> None:
    """Rewrite DATAROOT/VERSION/category.json in another list order (instances keep resolving: tokens are by name)."""
    atomic_write_text(Path(dataroot) / version / "category.json", json.dumps(category_records(order), indent=0))


@dataclass
class _Scene:
    """One synthetic scene on its way out."""

    split: str
    index: int
    folder: Path
    log: dict
    road: dict
    name: str
    location: str
    serial: int
    offset: np.ndarray  # (2,) synthetic world -> location global frame

    @property
    def logfile(self) -> str:
        return f"synthetic-{self.split}-{self.index:05d}"

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) corners of everything the scene holds."""
        boxes = self.log["boxes"][..., :2][self.log["present"]]
        points = np.concatenate([*map(np.asarray, self.road["drivable_area"]), self.log["ego"][:, :2], boxes])
        return points.min(axis=0), points.max(axis=0)


class _Tables:
    """The 13 tables as lists of records."""

    def __init__(self, category_order: Literal["v1.0", "lidarseg"]):
        self.rows: dict[str, list[dict]] = {name: [] for name in TABLES}
        self.rows["category"] = category_records(category_order)
        self.rows["attribute"] = [{"token": token("attribute", n), "name": n, "description": n} for n in ATTRIBUTES]
        self.rows["visibility"] = [{"token": t, "level": lv, "description": f"visibility of whole object {lv}"}
                                   for t, lv in VISIBILITY]

    def add(self, table: str, **record: object) -> str:
        self.rows[table].append(record)
        return str(record["token"])

    def write(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        for name in TABLES:
            (folder / f"{name}.json").write_text(json.dumps(self.rows[name], indent=0))


def _place(scenes: list[_Scene]) -> tuple[float, float]:
    """Shelf-pack the scenes of one location at positive coordinates; returns the canvas (width, height)."""
    extents = [scene.bounds() for scene in scenes]
    sizes = [hi - lo + 2 * MAP_MARGIN for lo, hi in extents]
    limit = max(max(s[0] for s in sizes), float(np.sqrt(sum(s[0] * s[1] for s in sizes))))
    x = y = row = width = 0.0
    for scene, (lo, _), size in zip(scenes, extents, sizes, strict=True):
        if x > 0 and x + size[0] > limit:
            x, y, row = 0.0, y + row, 0.0
        scene.offset = np.array([x + MAP_MARGIN - lo[0], y + MAP_MARGIN - lo[1]])
        x, row, width = x + size[0], max(row, size[1]), max(width, x + size[0])
    return width, y + row


def _lidar_scan(pose: np.ndarray, boxes: np.ndarray, kerbs: np.ndarray, sensor: LidarSensor) -> np.ndarray:
    """(N, 3) returns in the ego frame (rear axle) of a LIDAR_TOP at LIDAR_TRANSLATION; z above the ground."""
    ahead = LIDAR_TRANSLATION[0]
    mount = np.array([pose[0] + ahead * np.cos(pose[2]), pose[1] + ahead * np.sin(pose[2]), pose[2]])
    points = lidar_points(mount, boxes, kerbs, sensor, radius=LIDAR_RANGE)
    return points + np.array([ahead, LIDAR_TRANSLATION[1], 0.0])


def _points_in_boxes(points: np.ndarray, boxes: np.ndarray, pose: np.ndarray, tolerance: float = 0.05) -> np.ndarray:
    """How many ego-frame points (N, 3) lie in each world box (M, 7: x, y, z_bottom, l, w, h, yaw)."""
    if len(points) == 0 or len(boxes) == 0:
        return np.zeros(len(boxes), np.int64)
    centre = geo.to_frame(boxes[:, :2].astype(np.float64), pose)  # (M, 2)
    yaw = boxes[:, 6] - pose[2]
    d = points[None, :, :2] - centre[:, None]  # (M, N, 2)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    along, across = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    z = points[None, :, 2]
    inside = ((np.abs(along) <= boxes[:, 3:4] / 2 + tolerance) & (np.abs(across) <= boxes[:, 4:5] / 2 + tolerance)
              & (z >= boxes[:, 2:3] - tolerance) & (z <= boxes[:, 2:3] + boxes[:, 5:6] + tolerance))
    return inside.sum(axis=1)


def _write_points(path: Path, points_ego: np.ndarray) -> None:
    """A .pcd.bin file: (N, 5) float32 x, y, z, intensity, ring in the LIDAR_TOP frame."""
    rel = points_ego - np.asarray(LIDAR_TRANSLATION)
    c, s = np.cos(LIDAR_YAW), np.sin(LIDAR_YAW)
    cloud = np.zeros((len(points_ego), 5), np.float32)
    cloud[:, 0] = c * rel[:, 0] + s * rel[:, 1]  # R^T (p - t)
    cloud[:, 1] = -s * rel[:, 0] + c * rel[:, 1]
    cloud[:, 2] = rel[:, 2]
    cloud[:, 3] = 100.0
    path.parent.mkdir(parents=True, exist_ok=True)
    cloud.tofile(path)


def _category(kind: int, length: float) -> str:
    if kind == PEDESTRIAN:
        return "human.pedestrian.adult"
    return "vehicle.truck" if kind != PARKED and length >= 6.0 else "vehicle.car"


def _attribute(kind: int, speed: float) -> str:
    if kind == PEDESTRIAN:
        return "pedestrian.moving" if speed > 0.2 else "pedestrian.standing"
    if kind == PARKED:
        return "vehicle.parked"
    return "vehicle.moving" if speed > 0.2 else "vehicle.stopped"


class _SceneWriter:
    """Writes one scene's records and files."""

    def __init__(self, out: Path, tables: _Tables, scene: _Scene, sim_hz: int, jpeg_quality: int):
        self.out, self.tables, self.scene = out, tables, scene
        self.dt_us = int(round(1e6 / sim_hz))
        self.t0 = BASE_UTIME + scene.serial * SCENE_GAP_US
        self.jpeg_quality = jpeg_quality

    def utime(self, step: int) -> int:
        return self.t0 + int(step) * self.dt_us

    def global_pose(self, step: int) -> tuple[list[float], list[float]]:
        x, y, yaw = self.scene.log["ego"][step, :3]
        ox, oy = self.scene.offset
        return [float(x + ox), float(y + oy), 0.0], yaw_quaternion(float(yaw))

    def ego_pose(self, step: int, channel: str) -> str:
        translation, rotation = self.global_pose(step)
        return self.tables.add("ego_pose", token=token("ego_pose", self.scene.name, channel, step),
                               timestamp=self.utime(step), rotation=rotation, translation=translation)

    def calibration(self) -> dict[str, str]:
        log, name, add = self.scene.log, self.scene.name, self.tables.add
        calibrated = {}
        for view, channel in enumerate(str(c) for c in log["camera_names"]):
            extrinsic = log["extrinsics"][view].astype(np.float64)
            calibrated[channel] = add("calibrated_sensor", token=token("calibrated_sensor", name, channel),
                                      sensor_token=token("sensor", channel),
                                      translation=[float(v) for v in extrinsic[:3, 3]],
                                      rotation=matrix_quaternion(extrinsic[:3, :3]),
                                      camera_intrinsic=log["intrinsics"][view].astype(np.float64).tolist())
        calibrated["LIDAR_TOP"] = add("calibrated_sensor", token=token("calibrated_sensor", name, "LIDAR_TOP"),
                                      sensor_token=token("sensor", "LIDAR_TOP"), translation=list(LIDAR_TRANSLATION),
                                      rotation=yaw_quaternion(LIDAR_YAW), camera_intrinsic=[])
        return calibrated

    def write(self, sweeps: bool, can_bus: bool) -> int:
        scene, log, add = self.scene, self.scene.log, self.tables.add
        keys = [int(s) for s in log["keyframe_steps"]]
        samples = [token("sample", scene.name, k) for k in range(len(keys))]
        for k, step in enumerate(keys):
            add("sample", token=samples[k], timestamp=self.utime(step), prev=samples[k - 1] if k else "",
                next=samples[k + 1] if k + 1 < len(keys) else "", scene_token=token("scene", scene.name))
        calibrated = self.calibration()
        self._cameras(keys, samples, calibrated)
        key_points = self._lidar(keys, samples, calibrated["LIDAR_TOP"], sweeps)
        self._annotations(keys, samples, key_points)
        if can_bus:
            self._can_bus(keys[-1])
        add("log", token=token("log", scene.name), logfile=scene.logfile,
            vehicle="n008" if scene.location.startswith("boston") else "n015", date_captured="2018-08-01",
            location=scene.location)
        add("scene", token=token("scene", scene.name), log_token=token("log", scene.name), nbr_samples=len(keys),
            first_sample_token=samples[0], last_sample_token=samples[-1], name=scene.name,
            description=f"synthetic {scene.split}/scene_{scene.index:05d}")
        return len(keys)

    def _cameras(self, keys: list[int], samples: list[str], calibrated: dict[str, str]) -> None:
        scene = self.scene
        images = np.load(scene.folder / "images.npy", mmap_mode="r")  # (K, V, 3, H, W) RGB
        height, width = images.shape[-2:]
        params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality]
        for view, channel in enumerate(str(c) for c in scene.log["camera_names"]):
            tokens = [token("sample_data", scene.name, channel, k) for k in range(len(keys))]
            for k, step in enumerate(keys):
                filename = f"samples/{channel}/{scene.logfile}__{channel}__{self.utime(step)}.jpg"
                bgr = np.ascontiguousarray(images[k, view].transpose(1, 2, 0)[..., ::-1])
                ok, jpeg = cv2.imencode(".jpg", bgr, params)
                if not ok:
                    raise RuntimeError(f"{filename}: JPEG encoding failed")
                (self.out / filename).parent.mkdir(parents=True, exist_ok=True)
                (self.out / filename).write_bytes(jpeg.tobytes())
                self.tables.add("sample_data", token=tokens[k], sample_token=samples[k],
                                ego_pose_token=self.ego_pose(step, channel),
                                calibrated_sensor_token=calibrated[channel], timestamp=self.utime(step),
                                fileformat="jpg", is_key_frame=True, height=int(height), width=int(width),
                                filename=filename, prev=tokens[k - 1] if k else "",
                                next=tokens[k + 1] if k + 1 < len(keys) else "")

    def _lidar(self, keys: list[int], samples: list[str], calibrated: str, sweeps: bool) -> dict[int, np.ndarray]:
        """LIDAR_TOP key frames and sweeps; returns the key frames' ego-frame points by step."""
        scene, log = self.scene, self.scene.log
        kerbs = map_from_dict(scene.road).kerbs()
        sensor = LidarSensor(height=LIDAR_TRANSLATION[2])
        steps = list(range(keys[0], keys[-1] + 1)) if sweeps else keys
        tokens = [token("sample_data", scene.name, "LIDAR_TOP", step) for step in steps]
        key_points = {}
        for i, step in enumerate(steps):
            present = log["present"][step]
            points = _lidar_scan(log["ego"][step, :3], log["boxes"][step, present][:, :7].astype(np.float64), kerbs,
                                 sensor)
            is_key = step in keys
            if is_key:
                key_points[step] = points
            folder = "samples" if is_key else "sweeps"
            filename = f"{folder}/LIDAR_TOP/{scene.logfile}__LIDAR_TOP__{self.utime(step)}.pcd.bin"
            _write_points(self.out / filename, points)
            nearest = int(np.argmin(np.abs(np.asarray(keys) - step - 1e-3)))  # ties go to the later key frame
            self.tables.add("sample_data", token=tokens[i], sample_token=samples[nearest],
                            ego_pose_token=self.ego_pose(step, "LIDAR_TOP"), calibrated_sensor_token=calibrated,
                            timestamp=self.utime(step), fileformat="pcd", is_key_frame=is_key, height=0, width=0,
                            filename=filename, prev=tokens[i - 1] if i else "",
                            next=tokens[i + 1] if i + 1 < len(steps) else "")
        return key_points

    def _annotations(self, keys: list[int], samples: list[str], key_points: dict[int, np.ndarray]) -> None:
        scene, log, add = self.scene, self.scene.log, self.tables.add
        boxes, present, types = log["boxes"], log["present"], log["types"]
        ox, oy = scene.offset
        for track in np.nonzero(present[keys].any(axis=0))[0]:
            frames = [k for k, step in enumerate(keys) if present[step, track]]
            tokens = [token("sample_annotation", scene.name, int(track), k) for k in frames]
            kind, instance = int(types[track]), token("instance", scene.name, int(track))
            category = _category(kind, float(boxes[keys[frames[0]], track, 3]))
            for i, k in enumerate(frames):
                step = keys[k]
                x, y, z, length, width, height, yaw, vx, vy = (float(v) for v in boxes[step, track])
                points = int(_points_in_boxes(key_points[step], boxes[step, track:track + 1, :7].astype(np.float64),
                                              log["ego"][step, :3])[0])
                add("sample_annotation", token=tokens[i], sample_token=samples[k], instance_token=instance,
                    visibility_token="4" if points else "1",
                    attribute_tokens=[token("attribute", _attribute(kind, float(np.hypot(vx, vy))))],
                    translation=[x + ox, y + oy, z + height / 2], size=[width, length, height],
                    rotation=yaw_quaternion(yaw), prev=tokens[i - 1] if i else "",
                    next=tokens[i + 1] if i + 1 < len(frames) else "", num_lidar_pts=points, num_radar_pts=0)
            add("instance", token=instance, category_token=token("category", category), nbr_annotations=len(frames),
                first_annotation_token=tokens[0], last_annotation_token=tokens[-1])

    def _can_bus(self, last_step: int) -> None:
        """CAN bus pose messages (ego frame velocity, acceleration, yaw rate) and the route, global frame."""
        scene, ego = self.scene, self.scene.log["ego"]
        pose = []
        for step in range(last_step + 1):
            translation, rotation = self.global_pose(step)
            v, a, yaw_rate, kappa = (float(x) for x in ego[step, 3:7])
            pose.append({"utime": self.utime(step), "pos": translation, "orientation": rotation, "vel": [v, 0.0, 0.0],
                         "accel": [a, v * v * kappa, 0.0], "rotation_rate": [0.0, 0.0, yaw_rate]})
        route = (np.asarray(scene.log["route"]) + scene.offset).tolist()
        folder = self.out / "can_bus"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"{scene.name}_pose.json").write_text(json.dumps(pose))
        (folder / f"{scene.name}_route.json").write_text(json.dumps(route))


class _MapJson:
    """One location's map expansion (version 1.3) built from its scenes' synthetic maps."""

    def __init__(self, location: str, canvas: tuple[float, float]):
        self.location = location
        layers = ("node", "line", "polygon", "drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
                  "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
                  "lane_connector")
        self.data: dict = {"version": "1.3", "canvas_edge": [float(canvas[0]), float(canvas[1])]}
        self.data.update({name: [] for name in layers})
        self.data["arcline_path_3"], self.data["connectivity"] = {}, {}

    def _node(self, key: tuple, point: np.ndarray) -> str:
        node = token("node", self.location, *key)
        self.data["node"].append({"token": node, "x": float(point[0]), "y": float(point[1])})
        return node

    def polygon(self, key: tuple, points: np.ndarray) -> str:
        nodes = [self._node((*key, i), p) for i, p in enumerate(np.asarray(points, np.float64))]
        polygon = token("polygon", self.location, *key)
        self.data["polygon"].append({"token": polygon, "exterior_node_tokens": nodes, "holes": []})
        return polygon

    def line(self, key: tuple, points: np.ndarray) -> str:
        nodes = [self._node((*key, i), p) for i, p in enumerate(np.asarray(points, np.float64))]
        line = token("line", self.location, *key)
        self.data["line"].append({"token": line, "node_tokens": nodes})
        return line

    def add_scene(self, scene: _Scene) -> None:
        road, off, name = scene.road, scene.offset, scene.name
        polygons = [self.polygon((name, "drivable", i), np.asarray(p) + off) for i, p in
                    enumerate(road["drivable_area"])]
        self.data["drivable_area"].append({"token": token("drivable_area", name), "polygon_tokens": polygons})
        lane_token = {lane["id"]: token("lane", name, lane["id"]) for lane in road["lanes"]}
        for lane in road["lanes"]:
            centre = np.asarray(lane["centreline"], np.float64) + off
            record = {"token": lane_token[lane["id"]],
                      "polygon_token": self.polygon((name, "lane", lane["id"]), np.asarray(lane["polygon"]) + off)}
            if lane["junction"] >= 0:
                self.data["lane_connector"].append(record)
            else:
                record.update(lane_type="CAR", left_lane_divider_segments=[], right_lane_divider_segments=[],
                              from_edge_line_token=self.line((name, "from", lane["id"]), _edge(centre, 0)),
                              to_edge_line_token=self.line((name, "to", lane["id"]), _edge(centre, -1)))
                self.data["lane"].append(record)
            self.data["arcline_path_3"][lane_token[lane["id"]]] = arcline_paths(centre)
            self.data["connectivity"][lane_token[lane["id"]]] = {
                "incoming": [lane_token[i] for i in lane["predecessors"]],
                "outgoing": [lane_token[i] for i in lane["successors"]]}
        for cw in road["crosswalks"]:
            polygon = self.polygon((name, "crosswalk", cw["id"]), np.asarray(cw["polygon"]) + off)
            self.data["ped_crossing"].append({"token": token("ped_crossing", name, cw["id"]), "polygon_token": polygon})


def _edge(centre: np.ndarray, at: int, half_width: float = 1.75) -> np.ndarray:
    """A 2-point line across a lane at one end of its centreline."""
    yaw = geo.headings(centre)[at]
    normal = np.array([-np.sin(yaw), np.cos(yaw)])
    return np.stack([centre[at] - half_width * normal, centre[at] + half_width * normal])


def arcline_paths(centreline: np.ndarray, spacing: float = 2.0) -> list[dict]:
    """A centreline as nuScenes arcline paths: one circular arc (or straight) per piece of about ``spacing`` metres.

    Each arc leaves a piece's start with the centreline's heading there and turns twice the angle between
    that heading and the chord, so it ends exactly on the next piece's start.

    Args:
        centreline: (n, 2) global points.
        spacing: metres per piece.
    Returns:
        Records with start_pose (x, y, yaw), shape, radius and segment_length, as ``arcline_path_3`` stores them.
    """
    if len(centreline) < 2:
        return []
    s = geo.arc_length(centreline)
    dense_yaw = np.unwrap(geo.headings(centreline))
    target = np.linspace(0.0, s[-1], max(int(np.ceil(s[-1] / spacing)), 1) + 1)
    points = np.stack([np.interp(target, s, centreline[:, 0]), np.interp(target, s, centreline[:, 1])], axis=1)
    yaw = np.interp(target, s, dense_yaw)
    paths = []
    for i in range(len(points) - 1):
        step = points[i + 1] - points[i]
        chord = float(np.hypot(*step))
        turn = 2.0 * float(geo.wrap_angle(np.arctan2(step[1], step[0]) - yaw[i]))
        start = [float(points[i, 0]), float(points[i, 1]), float(geo.wrap_angle(yaw[i]))]
        if abs(turn) < 1e-4:
            paths.append({"start_pose": start, "end_pose": start, "shape": "LSL", "radius": 999.999,
                          "segment_length": [0.0, chord, 0.0]})
            continue
        radius = chord / (2.0 * abs(np.sin(turn / 2)))
        paths.append({"start_pose": start, "end_pose": start, "shape": "LSL" if turn > 0 else "RSR",
                      "radius": float(radius), "segment_length": [float(radius * abs(turn)), 0.0, 0.0]})
    return paths


def _write_maps(out: Path, tables: _Tables, scenes: list[_Scene], canvases: dict[str, tuple[float, float]],
                expansion: bool) -> None:
    """The map table with one drivable mask per location, and (optionally) the 4 map expansion files."""
    for location in LOCATIONS:
        members = [s for s in scenes if s.location == location]
        if expansion:
            layers = _MapJson(location, canvases.get(location, REAL_CANVAS[location]))
            for scene in members:
                layers.add_scene(scene)
            path = out / "maps" / "expansion" / f"{location}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(layers.data))
        if not members:
            continue
        width, height = canvases[location]
        rows, cols = int(np.ceil(height / MAP_RESOLUTION)), int(np.ceil(width / MAP_RESOLUTION))
        mask = np.zeros((rows, cols), np.uint8)
        polygons = []
        for scene in members:
            for polygon in scene.road["drivable_area"]:
                p = (np.asarray(polygon) + scene.offset) / MAP_RESOLUTION
                # the devkit's MapMask: column x / res, row (height - y / res), pixel centres on integers
                polygons.append(np.round(np.stack([p[:, 0], rows - p[:, 1]], axis=1) * 16).astype(np.int32))
        cv2.fillPoly(mask, polygons, 255, lineType=cv2.LINE_8, shift=4)
        map_token = token("map", location)
        filename = f"maps/{map_token}.png"
        (out / "maps").mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(out / filename), mask):
            raise RuntimeError(f"{out / filename}: the map mask could not be written")
        tables.add("map", token=map_token, log_tokens=[token("log", s.name) for s in members],
                   category="semantic_prior", filename=filename)


def _load_scenes(root: Path, manifest: dict, version: str) -> list[_Scene]:
    scenes = []
    for split in ("train", "val"):
        folders = sorted({n.rsplit("/", 1)[0] for n in manifest["files"] if n.startswith(f"{split}/")})
        names = official_scene_names(version, split, len(folders))
        for i, (rel, name) in enumerate(zip(folders, names, strict=True)):
            check_files(root, manifest, [f"{rel}/{f}" for f in ("images.npy", "log.npz", "map.json")],
                        checksums=True)
            with np.load(root / rel / "log.npz", allow_pickle=False) as log:
                data = {key: log[key] for key in log.files}
            road = read_json(root / rel / "map.json")
            index = int(rel.rsplit("_", 1)[-1])
            scenes.append(_Scene(split, index, root / rel, data, road, name, LOCATIONS[i % len(LOCATIONS)],
                                 len(scenes), np.zeros(2)))
    return scenes


def export_nuscenes(synthetic_dir: str | Path, out_dir: str | Path, version: str = "v1.0-trainval",
                    category_order: Literal["v1.0", "lidarseg"] = "v1.0", jpeg_quality: int = 95, sweeps: bool = True,
                    can_bus: bool = True, map_expansion: bool = True, progress: bool = True,
                    overwrite: bool = False) -> dict:
    """Write a synthetic dataset as nuScenes v1.0 tables, JPEGs, point clouds, map masks and expansion, CAN bus.

    Train scenes get the first names of the official train split of ``version``, val scenes those of val,
    so ``nuscenes.utils.splits`` puts them back in their split; locations go round the 4 real names.

    Args:
        synthetic_dir: a dataset folder written by ``dynflowdrive generate``.
        out_dir: the nuScenes dataroot to write; replaced only once the export is complete, and only the files
            its old export record lists: every other file there is kept.
        version: "v1.0-trainval" or "v1.0-mini" (10 scenes at most).
        category_order: the list order of category.json: "v1.0" (the 23 classes as nuScenes v1.0 ships them)
            or "lidarseg" (the 32 classes by lidarseg index); see ``NuScenesConfig.categories``.
        jpeg_quality: of the camera JPEGs.
        sweeps: also write the LIDAR_TOP sweeps between key frames at the simulation rate.
        can_bus: also write the CAN bus pose and route messages.
        map_expansion: also write maps/expansion/<location>.json for the 4 locations.
        progress: show a progress bar.
        overwrite: write ``out_dir`` even when it is not an export of this package (its files are kept).
    Returns:
        The export record also written to ``OUT/dynflowdrive_export.json``.
    Raises:
        OutputError: ``out_dir`` holds something that is not an export (without ``overwrite``), or another
            process writes it; checked before anything is exported.
    """
    from dynflowdrive.io.outputs import check_folder_output, clean_stale_staging, output_lock

    root, out = Path(synthetic_dir), Path(out_dir)
    check_nuscenes_rig(root, read_manifest(root))  # before --out is touched
    with output_lock(out):
        clean_stale_staging(out)
        check_folder_output(out, is_export, overwrite, "a nuScenes export", writes={EXPORT_RECORD: "export_record"})
        return _export(root, out, version, category_order, jpeg_quality, sweeps, can_bus, map_expansion, progress)


def check_nuscenes_rig(root: Path, manifest: dict) -> None:
    """Refuse a world whose cameras are not the six of the nuScenes rig: ``prepare-nuscenes`` reads every one of
    them for every sample, so an export of another rig could not be prepared.

    Raises:
        DatasetError: one line naming the dataset, its rig and the config that gives the nuScenes one.
    """
    from dynflowdrive.geometry.cameras import PRESETS

    world = manifest.get("world", {})
    rig = world.get("cameras")
    if rig != "nuscenes":
        count = len(PRESETS[rig]) if rig in PRESETS else world.get("num_cameras")
        raise DatasetError(f"{root}: its world has {count} camera(s) (world.cameras={rig}); a nuScenes export needs "
                           f"the six of the nuScenes rig ({', '.join(PRESETS['nuscenes'])}), which prepare-nuscenes "
                           "reads: generate the world with world.cameras=nuscenes")


def export_files(path: Path) -> set[str]:
    """The files of the export at ``path`` that its record lists, the record included (none for a folder that
    holds no export): what exporting again replaces or removes; every other file there is kept."""
    from dynflowdrive.io.kinds import records

    return set(records(path).get(EXPORT_RECORD, {}))


def is_export(path: Path) -> bool:
    """Whether ``path`` holds an export this package wrote (its export record says so)."""
    from dynflowdrive.io.outputs import json_format

    return json_format(Path(path) / EXPORT_RECORD) == EXPORT_FORMAT


def _export(root: Path, out: Path, version: str, category_order: Literal["v1.0", "lidarseg"], jpeg_quality: int,
            sweeps: bool, can_bus: bool, map_expansion: bool, progress: bool) -> dict:
    manifest = read_manifest(root)
    scenes = _load_scenes(root, manifest, version)
    if not scenes:
        raise DatasetError(f"{root}: the dataset has no scenes to export")
    canvases = {loc: _place([s for s in scenes if s.location == loc]) for loc in LOCATIONS
                if any(s.location == loc for s in scenes)}
    with staged_folder(out, export_files, "a nuScenes export") as tmp:
        tables = _Tables(category_order)
        for channel in [str(c) for c in scenes[0].log["camera_names"]] + ["LIDAR_TOP"]:
            tables.add("sensor", token=token("sensor", channel), channel=channel,
                       modality="lidar" if channel == "LIDAR_TOP" else "camera")
        counts = []
        for scene in tqdm(scenes, desc="exporting scenes", unit="scene", disable=not progress):
            writer = _SceneWriter(tmp, tables, scene, int(manifest["world"]["sim_hz"]), jpeg_quality)
            counts.append(writer.write(sweeps, can_bus))
        _write_maps(tmp, tables, scenes, canvases, map_expansion)
        tables.write(tmp / version)
        record = {
            "format": EXPORT_FORMAT, "generator": f"dynflowdrive {__version__}", "version": version,
            "category_order": category_order, "jpeg_quality": jpeg_quality, "sweeps": sweeps, "can_bus": can_bus,
            "map_expansion": map_expansion,
            "source": {"path": str(root.resolve()), "manifest_sha256": sha256(root / MANIFEST)},
            "scenes": [{"name": s.name, "split": s.split, "synthetic": f"{s.split}/scene_{s.index:05d}",
                        "location": s.location, "offset": [float(v) for v in s.offset], "samples": n}
                       for s, n in zip(scenes, counts, strict=True)],
            "files": sorted(p.relative_to(tmp).as_posix() for p in tmp.rglob("*") if p.is_file()),
        }
        atomic_write_text(tmp / EXPORT_RECORD, json.dumps(record, indent=1))
    return record
