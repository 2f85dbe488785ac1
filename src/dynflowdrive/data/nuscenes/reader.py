"""nuScenes through the official devkit as canonical Samples (``pip install dynflowdrive[nuscenes]``).

One sample per key frame of the scenes of an official split (``nuscenes.utils.splits``: train/val of
v1.0-trainval, mini_train/mini_val of v1.0-mini, test of v1.0-test), composed as in the VAD data converter
(docs/nuscenes.md) and converted to our frame (docs/design.md section 2):

- **Frame.** ``origin="lidar"`` (default, the VAD protocol): the current key frame's LIDAR_TOP, its axes
  turned from (x right, y forward) to x forward, y left (x_fwd = y_lidar, y_left = -x_lidar).
  ``origin="rear_axle"``: the ego frame of the LIDAR_TOP sample_data's ego pose (the nuScenes ego frame:
  rear axle, x forward, y left). Every position, box, calibration and raster of a sample is in that frame.
- **GT trajectory.** The 6 next key frames' LIDAR_TOP positions (``rear_axle``: ego positions) at 0.5 s
  steps, as positions (not VAD's per-step offsets), with the yaw of the ego at each step; the mask is False
  (and the row zero) where the scene has ended, so the last 6 samples of a scene are not fully valid.
- **Command** by the VAD rule on the last available GT position: y <= -2 m right, y >= 2 m left, else
  straight (VAD: x_lidar >= 2 right, <= -2 left).
- **Cameras.** The 6 key-frame images (order of ``geometry.cameras.PRESETS["nuscenes"]``), resized to
  ``image_height x image_width`` with the intrinsics scaled; extrinsics camera -> sample frame through each
  camera's own ego pose (real cameras fire a few ms from the LiDAR).
- **next_images** from the key frame ``delta`` ahead in the same scene, masked (zeros, ``next_valid``
  False) past the scene's end.
- **Ego status** (vx, vy, ax, ay, yaw rate in the ego frame) by finite differences of the LIDAR_TOP
  sample_data poses around the key frame (sweeps included), or with ``can_bus`` from the CAN bus
  expansion's pose messages interpolated at the key frame (poses for the scenes it has no data of).
- **Agents.** The key frame's annotations, nearest first, with their boxes (x, y, length, width, yaw) at
  each future key frame where the same instance is annotated (per-step masks; a track gap is masked,
  where VAD's converter would take the next annotation of the instance as the next step). Classes
  ``by_name``: vehicle.* -> vehicle (parked_vehicle with attribute vehicle.parked), human.* -> pedestrian,
  others dropped. ``vad_compat``: the category's list position in category.json (VAD's ``cat2idx``) in
  {2..8} -> pedestrian, {14..23} -> vehicle, others dropped; this equals ``by_name`` only when
  category.json is in lidarseg index order, and with the v1.0 order it drops trucks, buses, motorcycles,
  bicycles and adults and counts cars as pedestrians, as VAD-lineage numbers may (planners.md 3.6).
  ``box_filter="vad"``: current centre within |x_lidar| < 15 m and |y_lidar| < 30 m, one of the 10
  detection classes, at least ``min_lidar_points`` LiDAR points.
- **Drivable area** from the map expansion's drivable_area layer (maps/expansion/<location>.json), else
  from the map table's mask (the devkit's semantic prior, which also covers sidewalks). **Route**: the
  logged path ahead (the remaining LIDAR_TOP poses of the scene; privileged, nuScenes has no route), or
  with ``can_bus`` the CAN bus route; 2 m apart, held at its last point past its end.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import shapely
from torch.utils.data import Dataset

from dynflowdrive.config import DataConfig, NuScenesConfig
from dynflowdrive.data.sample import GO_STRAIGHT, PARKED, PEDESTRIAN, TURN_LEFT, TURN_RIGHT, VEHICLE, Sample
from dynflowdrive.errors import DatasetError
from dynflowdrive.geometry.cameras import PRESETS

CAMERAS = PRESETS["nuscenes"]
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
SPLITS = {"v1.0-trainval": {"train": "train", "val": "val"}, "v1.0-mini": {"train": "mini_train", "val": "mini_val"},
          "v1.0-test": {"test": "test"}}
VAD_WINDOW_LIDAR = (15.0, 30.0)  # |x_right| < 15 m, |y_forward| < 30 m on the current centre
VAD_PEDESTRIAN_INDICES = range(2, 9)  # {2..8}: VAD's "human" occupancy layer by category index
VAD_VEHICLE_INDICES = range(14, 24)  # {14..23}: VAD's "vehicle" layer
COMMAND_THRESHOLD = 2.0  # metres
MAP_RESOLUTION = 0.1  # metres per pixel of the map table's masks
# (x right, y forward, z up) of LIDAR_TOP -> (x forward, y left, z up)
LIDAR_AXES = np.array([[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------- pure functions

def quaternion_matrix(q: list[float] | np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def pose_matrix(translation: list[float], rotation: list[float]) -> np.ndarray:
    """(4, 4) transform of a nuScenes pose record (child -> parent frame)."""
    matrix = np.eye(4)
    matrix[:3, :3] = quaternion_matrix(rotation)
    matrix[:3, 3] = translation
    return matrix


def planar_yaw(rotation: np.ndarray) -> float:
    """Heading (radians) of the x axis of a (3, 3) rotation, projected on the xy plane."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


def vad_command(xy: np.ndarray, valid: np.ndarray, threshold: float = COMMAND_THRESHOLD) -> int:
    """The VAD converter's command from the GT position at the last available future step.

    Args:
        xy: (T, 2) future positions, x forward, y left, metres.
        valid: (T,) bool, which steps exist; with none the position is the current one (straight).
        threshold: metres.
    Returns:
        0 turn right (y <= -threshold, VAD: x_lidar >= 2), 1 turn left (y >= threshold), else 2 straight.
    """
    steps = np.nonzero(np.asarray(valid, bool))[0]
    y = float(np.asarray(xy)[steps[-1], 1]) if len(steps) else 0.0
    if y <= -threshold:
        return TURN_RIGHT
    if y >= threshold:
        return TURN_LEFT
    return GO_STRAIGHT


def agent_type(category: str, attributes: list[str], index: int, mode: str) -> int | None:
    """Our agent type (AGENT_TYPES index) of a nuScenes annotation, or None when it is not a road user we keep.

    Args:
        category: the category name, e.g. "vehicle.car".
        attributes: the annotation's attribute names.
        index: the category's position in category.json (what VAD's ``cat2idx`` holds).
        mode: "by_name" or "vad_compat" (see the module docstring).
    """
    if mode == "vad_compat":
        if index in VAD_PEDESTRIAN_INDICES:
            return PEDESTRIAN
        return VEHICLE if index in VAD_VEHICLE_INDICES else None
    if mode != "by_name":
        raise ValueError(f"categories must be 'by_name' or 'vad_compat', got {mode!r}")
    if category.startswith("vehicle."):
        return PARKED if "vehicle.parked" in attributes else VEHICLE
    return PEDESTRIAN if category.startswith("human.") else None


def ego_status_from_poses(times: np.ndarray, poses: np.ndarray, index: int) -> np.ndarray:
    """(vx, vy, ax, ay, yaw rate) in the ego frame at ``poses[index]`` by finite differences of its neighbours.

    Args:
        times: (N,) seconds.
        poses: (N, 4, 4) ego -> global transforms.
        index: the current pose.
    Returns:
        (5,) float32: central differences where both neighbours exist, one-sided (and no acceleration)
        at the ends, zeros for a single pose.
    """
    rotation = poses[index, :3, :3]

    def velocity(a: int, b: int) -> np.ndarray:
        return rotation.T @ (poses[b, :3, 3] - poses[a, :3, 3]) / (times[b] - times[a])

    def turn(a: int, b: int) -> float:
        d = planar_yaw(poses[b, :3, :3]) - planar_yaw(poses[a, :3, :3])
        return float((d + np.pi) % (2 * np.pi) - np.pi) / (times[b] - times[a])

    before, after = index - 1 if index > 0 else None, index + 1 if index + 1 < len(times) else None
    status = np.zeros(5)
    if before is not None and after is not None:
        status[:2] = velocity(before, after)[:2]
        status[2:4] = ((velocity(index, after) - velocity(before, index)) / ((times[after] - times[before]) / 2))[:2]
        status[4] = turn(before, after)
    elif before is not None or after is not None:
        a, b = (before, index) if after is None else (index, after)
        status[:2], status[4] = velocity(a, b)[:2], turn(a, b)
    return status.astype(np.float32)


def path_points(polyline: np.ndarray, spacing: float, count: int) -> np.ndarray:
    """``count`` points ``spacing`` metres apart along a polyline from its first point, held at its end."""
    polyline = np.asarray(polyline, np.float64).reshape(-1, 2)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(polyline, axis=0), axis=1))])
    target = spacing * np.arange(count)
    return np.stack([np.interp(target, s, polyline[:, 0]), np.interp(target, s, polyline[:, 1])], axis=1)


def polyline_from(polyline: np.ndarray) -> np.ndarray:
    """The part of a polyline (n, 2) from the point nearest the origin on, starting at that point."""
    polyline = np.asarray(polyline, np.float64).reshape(-1, 2)
    if len(polyline) < 2:
        return polyline
    a, b = polyline[:-1], polyline[1:]
    d = b - a
    u = np.clip(-(a * d).sum(1) / np.maximum((d * d).sum(1), 1e-12), 0.0, 1.0)
    nearest = a + u[:, None] * d
    i = int(np.argmin(np.linalg.norm(nearest, axis=1)))
    return np.concatenate([nearest[i:i + 1], polyline[i + 1:]])


def rasterise_polygons(polygons: list, cells: int, resolution: float) -> np.ndarray:
    """Ego-centred bool raster of shapely polygons given in the sample frame; row 0 front (+x), column 0 left (+y).

    A cell is set when its centre lies inside a polygon (and outside its holes); polygons are OR-ed.
    """
    raster = np.zeros((cells, cells), np.uint8)

    def pixels(ring: shapely.LinearRing) -> np.ndarray:
        xy = np.asarray(ring.coords)[:, :2]
        # cell (row, col) has its centre at x = (cells/2 - row - 0.5) res, y = (cells/2 - col - 0.5) res
        col, row = cells / 2 - xy[:, 1] / resolution - 0.5, cells / 2 - xy[:, 0] / resolution - 0.5
        return np.round(np.stack([col, row], axis=1) * 16).astype(np.int32)

    for polygon in polygons:
        for part in getattr(polygon, "geoms", [polygon]):
            if part.is_empty or part.geom_type != "Polygon":
                continue
            if not part.interiors:
                cv2.fillPoly(raster, [pixels(part.exterior)], 1, lineType=cv2.LINE_8, shift=4)
                continue
            one = np.zeros_like(raster)
            cv2.fillPoly(one, [pixels(part.exterior)], 1, lineType=cv2.LINE_8, shift=4)
            cv2.fillPoly(one, [pixels(h) for h in part.interiors], 0, lineType=cv2.LINE_8, shift=4)
            raster |= one
    return raster.astype(bool)


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(..., 3) points through a (4, 4) transform."""
    return points @ matrix[:3, :3].T + matrix[:3, 3]


# ----------------------------------------------------------------------------------------------- the devkit

def check_nuscenes(dataroot: str | Path, version: str) -> Path:
    """Check that DATAROOT/VERSION holds the 13 tables and the map masks they name; one-line errors.

    Returns:
        The table folder.
    Raises:
        DatasetError: naming the missing folder, table or map file.
    """
    root = Path(dataroot)
    if not root.is_dir():
        raise DatasetError(f"{root}: nuScenes dataroot does not exist (download nuScenes or run "
                           "`dynflowdrive export-nuscenes`)")
    tables = root / version
    if not tables.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise DatasetError(f"{tables}: no nuScenes version {version!r} in {root} "
                           f"(found: {', '.join(found) or 'none'})")
    for name in TABLES:
        if not (tables / f"{name}.json").is_file():
            raise DatasetError(f"{tables / f'{name}.json'}: nuScenes table {name!r} is missing")
    try:
        maps = json.loads((tables / "map.json").read_text())
    except json.JSONDecodeError as error:
        raise DatasetError(f"{tables / 'map.json'}: not valid JSON ({error.msg} at line {error.lineno})") from None
    for record in maps:
        if not (root / record.get("filename", "")).is_file():
            raise DatasetError(f"{root / record.get('filename', '')}: map mask of map {record.get('token')} is missing")
    return tables


def load_nuscenes(dataroot: str | Path, version: str):
    """``nuscenes.NuScenes`` after ``check_nuscenes``, with devkit failures turned into one-line DatasetErrors."""
    try:
        from nuscenes import NuScenes
    except ImportError:
        raise DatasetError("nuScenes support needs the devkit: pip install dynflowdrive[nuscenes]") from None
    tables = check_nuscenes(dataroot, version)
    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except json.JSONDecodeError as error:
        raise DatasetError(f"{tables}: a table is not valid JSON ({error.msg} at line {error.lineno})") from None
    except KeyError as error:
        raise DatasetError(f"{tables}: a record refers to a token or field that does not exist ({error})") from None


def split_scene_names(version: str, split: str) -> list[str]:
    """The official scene names of ``split`` ("train", "val", "test" or a devkit split name) of ``version``."""
    from nuscenes.utils.splits import create_splits_scenes

    if version not in SPLITS:
        raise DatasetError(f"unknown nuScenes version {version!r} (valid: {', '.join(SPLITS)})")
    official = create_splits_scenes()
    name = SPLITS[version].get(split, split)
    if name not in official or (split not in SPLITS[version] and name not in SPLITS[version].values()):
        raise DatasetError(f"{version} has no split {split!r} (valid: {', '.join(SPLITS[version])})")
    return list(official[name])


class NuScenesDataset(Dataset):
    """Canonical samples of the key frames of one official split, read through ``nuscenes.NuScenes``.

    Args:
        dataroot: the nuScenes folder (holds VERSION/, samples/, sweeps/, maps/, optionally can_bus/).
        version: "v1.0-trainval", "v1.0-mini" or "v1.0-test".
        split: "train" or "val" ("test" for v1.0-test).
        data: how samples are composed (T, delta, A, raster sizes).
        options: frame, classes, filters, image size, CAN bus (``NuScenesConfig``; its dataroot and version
            are not used here).
        nusc: an already loaded ``NuScenes`` of this dataroot and version, to share it between splits.
    """

    def __init__(self, dataroot: str | Path, version: str = "v1.0-trainval", split: str = "train",
                 data: DataConfig | None = None, options: NuScenesConfig | None = None, nusc=None):
        self.dataroot, self.version, self.split = Path(dataroot), version, split
        self.data = data or DataConfig()
        self.options = options or NuScenesConfig()
        names = split_scene_names(version, split)
        self.nusc = nusc if nusc is not None else load_nuscenes(dataroot, version)
        order = {name: i for i, name in enumerate(names)}
        self.scenes = sorted((s for s in self.nusc.scene if s["name"] in order), key=lambda s: order[s["name"]])
        if not self.scenes:
            raise DatasetError(f"{self.dataroot / version}: none of the {len(names)} scenes of the official "
                               f"{split} split is present")
        self.samples: list[tuple[int, int, str]] = []  # (scene, key frame, sample token)
        self.scene_samples: list[list[str]] = []
        for i, scene in enumerate(self.scenes):
            tokens, current = [], scene["first_sample_token"]
            while current:
                tokens.append(current)
                current = self.nusc.get("sample", current)["next"]
            self.scene_samples.append(tokens)
            first = 1 if self.data.history else 0  # with data.history the first key frame has no past input
            self.samples += [(i, k, t) for k, t in enumerate(tokens) if k >= first]
        self.category_index = {c["token"]: i for i, c in enumerate(self.nusc.category)}
        self._chains: dict[int, dict] = {}
        self._maps: dict[str, tuple] = {}
        self._can = None

    def __len__(self) -> int:
        return len(self.samples)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_maps"], state["_can"] = {}, None  # rebuilt in each worker
        return state

    def __getitem__(self, item: int) -> Sample:
        return self.compose(item)

    # -------------------------------------------------------------------------------------- frames and poses
    def _chain(self, scene_index: int) -> dict:
        """The scene's LIDAR_TOP sample_data from its first to its last key frame (sweeps included)."""
        if scene_index not in self._chains:
            nusc, tokens = self.nusc, self.scene_samples[scene_index]
            first = nusc.get("sample", tokens[0])["data"]["LIDAR_TOP"]
            last = nusc.get("sample", tokens[-1])["data"]["LIDAR_TOP"]
            times, ego, lidar, keys = [], [], [], {}
            current = first
            while current:
                sd = nusc.get("sample_data", current)
                pose = nusc.get("ego_pose", sd["ego_pose_token"])
                calib = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                if sd["is_key_frame"]:
                    keys[sd["sample_token"]] = len(times)
                times.append(sd["timestamp"] * 1e-6)
                ego.append(pose_matrix(pose["translation"], pose["rotation"]))
                lidar.append(pose_matrix(calib["translation"], calib["rotation"]))
                current = "" if current == last else sd["next"]
            self._chains[scene_index] = {"times": np.array(times), "ego": np.stack(ego), "lidar": np.stack(lidar),
                                         "keys": keys}
        return self._chains[scene_index]

    def _to_sample_frame(self, ego: np.ndarray, lidar: np.ndarray) -> np.ndarray:
        """(4, 4) global -> sample frame, from the current ego -> global and LIDAR_TOP -> ego transforms."""
        if self.options.origin == "rear_axle":
            return np.linalg.inv(ego)
        return LIDAR_AXES @ np.linalg.inv(ego @ lidar)

    def _origin_positions(self, chain: dict, indices: np.ndarray) -> np.ndarray:
        """(N, 3) global positions of the sample-frame origin (LIDAR_TOP or rear axle) at chain ``indices``."""
        if self.options.origin == "rear_axle":
            return chain["ego"][indices, :3, 3]
        return np.einsum("nij,nj->ni", chain["ego"][indices, :3], np.concatenate(
            [chain["lidar"][indices, :3, 3], np.ones((len(indices), 1))], axis=1))

    # -------------------------------------------------------------------------------------- one sample
    def compose(self, item: int, with_next: bool = True) -> Sample:
        """The canonical sample ``item`` (``with_next=False`` leaves next_images zero, as the cache stores it)."""
        cfg, nusc = self.data, self.nusc
        scene_index, k, sample_token = self.samples[item]
        scene, tokens = self.scenes[scene_index], self.scene_samples[scene_index]
        sample, log = nusc.get("sample", sample_token), nusc.get("log", scene["log_token"])
        chain = self._chain(scene_index)
        j = chain["keys"][sample_token]
        frame = self._to_sample_frame(chain["ego"][j], chain["lidar"][j])  # global -> sample frame
        future_tokens = tokens[k + 1:k + 1 + cfg.num_future]
        gt, valid = self._trajectory(chain, [chain["keys"][t] for t in future_tokens], frame)
        images, intrinsics, extrinsics, files = self._cameras(sample, frame)
        kn = k + cfg.delta
        next_valid = kn < len(tokens)
        next_images = np.zeros_like(images)
        if next_valid and with_next:
            next_images = self._cameras(nusc.get("sample", tokens[kn]), frame)[0]
        prev_images = self._cameras(nusc.get("sample", tokens[k - 1]), frame)[0] if cfg.history else None
        agents = self._agents(sample, future_tokens, frame)
        meta = {"scene": scene["name"], "token": sample_token, "keyframe": k, "timestamp": sample["timestamp"] * 1e-6,
                "location": log["location"], "split": self.split, "camera_files": files}
        return Sample(
            images=images, next_images=next_images, next_valid=bool(next_valid), intrinsics=intrinsics,
            extrinsics=extrinsics, command=vad_command(gt[:, :2], valid), ego_status=self._ego_status(scene, chain, j),
            gt_trajectory=gt, gt_trajectory_mask=valid, **agents, drivable_area=self._drivable(log, frame),
            route=self._route(scene, chain, j, frame), prev_images=prev_images, meta=meta)

    def _trajectory(self, chain: dict, future: list[int], frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """GT (T, 3) as (x, y, yaw) of the origin at the future key frames (chain indices), and its (T,) mask."""
        steps = self.data.num_future
        valid = np.arange(steps) < len(future)
        gt = np.zeros((steps, 3), np.float32)
        if future:
            gt[:len(future), :2] = transform_points(frame, self._origin_positions(chain, np.array(future)))[:, :2]
            gt[:len(future), 2] = [planar_yaw(frame[:3, :3] @ chain["ego"][i, :3, :3]) for i in future]
        return gt, valid

    def _cameras(self, sample: dict, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """Images (V, 3, H, W), intrinsics (V, 3, 3) for the output size, extrinsics camera -> sample frame."""
        nusc, opts = self.nusc, self.options
        images, intrinsics, extrinsics, files = [], [], [], []
        for channel in CAMERAS:
            if channel not in sample["data"]:
                raise DatasetError(f"{self.dataroot / self.version}: sample {sample['token']} has no {channel} image")
            sd = nusc.get("sample_data", sample["data"][channel])
            path = self.dataroot / sd["filename"]
            image = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
            if image is None:
                raise DatasetError(f"{path}: camera image is {'unreadable' if path.is_file() else 'missing'} "
                                   f"({channel} of sample {sample['token']})")
            height, width = image.shape[:2]
            if opts.image_height and (height, width) != (opts.image_height, opts.image_width):
                shrink = opts.image_height < height
                image = cv2.resize(image, (opts.image_width, opts.image_height),
                                   interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            calib = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            scale = np.diag([image.shape[1] / width, image.shape[0] / height, 1.0])
            intrinsics.append(scale @ np.asarray(calib["camera_intrinsic"], np.float64))
            extrinsics.append(frame @ pose_matrix(pose["translation"], pose["rotation"])
                              @ pose_matrix(calib["translation"], calib["rotation"]))
            images.append(image[..., ::-1].transpose(2, 0, 1))
            files.append(sd["filename"])
        return (np.ascontiguousarray(np.stack(images)), np.stack(intrinsics).astype(np.float32),
                np.stack(extrinsics).astype(np.float32), files)

    def _ego_status(self, scene: dict, chain: dict, j: int) -> np.ndarray:
        messages = self._can_messages(scene["name"], "pose") if self.options.can_bus else None
        if not messages:
            return ego_status_from_poses(chain["times"], chain["ego"], j)
        t = np.array([m["utime"] for m in messages]) * 1e-6
        values = np.array([[*m["vel"][:2], *m["accel"][:2], m["rotation_rate"][2]] for m in messages])
        return np.array([np.interp(chain["times"][j], t, v) for v in values.T], np.float32)

    def _can_messages(self, scene_name: str, message: str) -> list | None:
        """The scene's CAN bus messages, or None for the scenes the CAN bus expansion has no data of."""
        if self._can is None:
            from nuscenes.can_bus.can_bus_api import NuScenesCanBus

            try:
                self._can = NuScenesCanBus(dataroot=str(self.dataroot))
            except Exception as error:  # the devkit raises a bare Exception without can_bus/
                raise DatasetError(f"{self.dataroot / 'can_bus'}: {error}") from None
        if int(scene_name[-4:]) in self._can.can_blacklist:  # 161-176 and 309-314: poses and logged path instead
            return None
        try:
            return self._can.get_messages(scene_name, message, print_warnings=False)
        except FileNotFoundError:
            raise DatasetError(f"{self.dataroot / 'can_bus' / f'{scene_name}_{message}.json'}: CAN bus file is "
                               "missing") from None

    def _route(self, scene: dict, chain: dict, j: int, frame: np.ndarray) -> np.ndarray:
        cfg = self.data
        route = self._can_messages(scene["name"], "route") if self.options.can_bus else None
        if route:
            route = np.asarray(route, np.float64).reshape(-1, 2)
            xy = transform_points(frame, np.concatenate([route, np.zeros((len(route), 1))], axis=1))[:, :2]
            xy = polyline_from(xy)
        else:
            ahead = np.arange(j, len(chain["times"]))
            xy = transform_points(frame, self._origin_positions(chain, ahead))[:, :2]
        return path_points(xy, 2.0, cfg.route_points).astype(np.float32)

    # -------------------------------------------------------------------------------------- agents
    def _annotations(self, sample: dict, frame: np.ndarray) -> dict[str, tuple[np.ndarray, dict]]:
        """instance token -> (box (5,) in the sample frame, annotation) for every annotation of a sample."""
        out = {}
        for ann_token in sample["anns"]:
            ann = self.nusc.get("sample_annotation", ann_token)
            centre = transform_points(frame, np.asarray(ann["translation"], np.float64))
            yaw = planar_yaw(frame[:3, :3] @ quaternion_matrix(ann["rotation"]))
            width, length = ann["size"][0], ann["size"][1]
            out[ann["instance_token"]] = (np.array([centre[0], centre[1], length, width, yaw]), ann)
        return out

    def _keep(self, ann: dict, lidar_xy: np.ndarray) -> int | None:
        """The agent type of an annotation at t, or None when the classes or the VAD filters drop it.

        Args:
            ann: the sample_annotation record.
            lidar_xy: (2,) its centre in the current LIDAR_TOP frame (x right, y forward), metres.
        """
        from nuscenes.eval.detection.utils import category_to_detection_name

        nusc, opts = self.nusc, self.options
        instance = nusc.get("instance", ann["instance_token"])
        attributes = [nusc.get("attribute", a)["name"] for a in ann.get("attribute_tokens", [])]
        kind = agent_type(ann["category_name"], attributes, self.category_index[instance["category_token"]],
                          opts.categories)
        if kind is None or opts.box_filter == "none":
            return kind
        inside = abs(lidar_xy[0]) < VAD_WINDOW_LIDAR[0] and abs(lidar_xy[1]) < VAD_WINDOW_LIDAR[1]
        points = ann.get("num_lidar_pts", 0) >= opts.min_lidar_points
        return kind if inside and points and category_to_detection_name(ann["category_name"]) else None

    def _agents(self, sample: dict, future_tokens: list[str], frame: np.ndarray) -> dict[str, np.ndarray]:
        cfg = self.data
        current = self._annotations(sample, frame)
        to_lidar = np.linalg.inv(self._lidar_global(sample))  # global -> LIDAR_TOP (x right, y forward)
        kept = []
        for instance, (box, ann) in current.items():
            lidar_xy = transform_points(to_lidar, np.asarray(ann["translation"], np.float64))[:2]
            kind = self._keep(ann, lidar_xy)
            if kind is not None:
                kept.append((instance, box, kind))
        kept.sort(key=lambda row: float(np.hypot(row[1][0], row[1][1])))
        kept = kept[:cfg.max_agents]
        count = len(kept)
        boxes = np.zeros((cfg.max_agents, 5), np.float32)
        types = np.zeros(cfg.max_agents, np.int64)
        mask = np.zeros(cfg.max_agents, bool)
        future = np.zeros((cfg.num_future, cfg.max_agents, 5), np.float32)
        future_mask = np.zeros((cfg.num_future, cfg.max_agents), bool)
        if count:
            boxes[:count] = np.stack([row[1] for row in kept])
            types[:count] = [row[2] for row in kept]
            mask[:count] = True
        for step, token in enumerate(future_tokens):
            later = self._annotations(self.nusc.get("sample", token), frame)
            for a, (instance, _, _) in enumerate(kept):
                if instance in later:
                    future[step, a] = later[instance][0]
                    future_mask[step, a] = True
        return {"agent_boxes": boxes, "agent_types": types, "agent_mask": mask, "agent_boxes_future": future,
                "agent_future_mask": future_mask}

    def _lidar_global(self, sample: dict) -> np.ndarray:
        sd = self.nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose = self.nusc.get("ego_pose", sd["ego_pose_token"])
        calib = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        return pose_matrix(pose["translation"], pose["rotation"]) @ pose_matrix(calib["translation"],
                                                                                 calib["rotation"])

    # -------------------------------------------------------------------------------------- maps
    def _map_source(self, log: dict) -> tuple:
        """("polygons", STRtree, polygons) from the map expansion, else ("mask", array) from the map table."""
        location = log["location"]
        if location not in self._maps:
            expansion = self.dataroot / "maps" / "expansion" / f"{location}.json"
            if expansion.is_file():
                from nuscenes.map_expansion.map_api import NuScenesMap

                layers = NuScenesMap(dataroot=str(self.dataroot), map_name=location)
                polygons = [layers.extract_polygon(p) for record in layers.drivable_area
                            for p in record["polygon_tokens"]]
                self._maps[location] = ("polygons", shapely.STRtree(polygons), polygons)
            else:
                record = self.nusc.get("map", log["map_token"])
                mask = cv2.imread(os.fspath(self.dataroot / record["filename"]), cv2.IMREAD_GRAYSCALE)
                if mask is None:
                    raise DatasetError(f"{self.dataroot / record['filename']}: map mask cannot be read")
                self._maps[location] = ("mask", mask)
        return self._maps[location]

    def _drivable(self, log: dict, frame: np.ndarray) -> np.ndarray:
        cells, res = self.data.drivable_cells, self.data.drivable_resolution
        source = self._map_source(log)
        to_global = np.linalg.inv(frame)
        if source[0] == "mask":
            mask = source[1]
            centres = (cells / 2 - np.arange(cells) - 0.5) * res
            x, y = np.meshgrid(centres, centres, indexing="ij")  # row -> x ahead, column -> y left
            g = transform_points(to_global, np.stack([x, y, np.zeros_like(x)], axis=-1))
            px = np.round(g[..., 0] / MAP_RESOLUTION).astype(np.int64)
            py = np.round(mask.shape[0] - g[..., 1] / MAP_RESOLUTION).astype(np.int64)
            inside = (px >= 0) & (px < mask.shape[1]) & (py >= 0) & (py < mask.shape[0])
            out = np.zeros((cells, cells), bool)
            out[inside] = mask[py[inside], px[inside]] == 255
            return out
        _, tree, polygons = source
        centre, reach = to_global[:2, 3], cells * res / np.sqrt(2.0) + res
        lo, hi = centre - reach, centre + reach
        local = []
        for i in tree.query(shapely.box(lo[0], lo[1], hi[0], hi[1])):
            clipped = shapely.clip_by_rect(polygons[i], lo[0], lo[1], hi[0], hi[1])
            if not clipped.is_empty:
                local.append(shapely.transform(clipped, lambda p: transform_points(
                    frame, np.concatenate([p, np.zeros((len(p), 1))], axis=1))[:, :2]))
        return rasterise_polygons(local, cells, res)
