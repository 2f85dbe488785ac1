"""The torch Dataset over a stored synthetic world: composes canonical Samples from scene logs.

Images are memory-mapped; each scene's log is read (and its checksums verified) the first time a
worker touches the scene. A sample at key frame k of a scene takes the T future key frames of the log
as its GT (masked past the log's end), the agents present at t with their boxes at each future step,
``next_images`` from key frame k + delta (masked when the scene has none), with ``data.history``
``prev_images`` from key frame k - 1 (key frame 0 is then left out), the command from the GT
end point (docs/design.md section 2), an ego-centred drivable-area raster and the route ahead.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from torch.utils.data import Dataset

from dynflowdrive.config import DataConfig
from dynflowdrive.data.sample import Sample, command_from_trajectory
from dynflowdrive.data.store import MANIFEST, LazyScenes, check_files, read_manifest
from dynflowdrive.data.synthetic.world.raster import drivable_raster, sample_raster
from dynflowdrive.errors import DatasetError
from dynflowdrive.geometry import planar as geo
from dynflowdrive.geometry.cameras import PRESETS
from dynflowdrive.io.files import read_json

SCENE_FILES = ("images.npy", "log.npz", "map.json")
DRIVABLE_RESOLUTION = 0.5  # metres per cell of the per-scene world mask
FINITE_LOG_ARRAYS = ("ego", "boxes", "route", "intrinsics", "extrinsics")  # ego status and GT come from "ego"


def check_scene(folder: Path, images: np.ndarray, log: dict[str, np.ndarray], world: dict) -> None:
    """Refuse a stored scene whose log was not recorded at the manifest's timing and rig (:func:`check_timing`),
    whose camera images are not uint8 of the manifest's size or whose log holds NaN or inf.

    Args:
        folder: the scene's folder (named in the message).
        images: its images.npy (memory-mapped), (K, V, 3, H, W) uint8.
        log: the arrays of its log.npz.
        world: the manifest's world config.
    Raises:
        DatasetError: one line naming the file and what was expected.
    """
    if images.dtype != np.uint8:
        raise DatasetError(f"{folder / 'images.npy'}: camera images are {images.dtype}, the dataset format stores "
                           "uint8")
    check_timing(folder, log, world)  # the manifest's timing and rig, before the sizes they imply
    image_shape = images.shape
    keyframes = int(round(world["scene_seconds"] * world["keyframe_hz"]))
    expected = (keyframes, len(log["intrinsics"]), 3, world["image_height"], world["image_width"])
    if tuple(image_shape) != expected:
        raise DatasetError(f"{folder / 'images.npy'}: camera images are {tuple(image_shape)} (key frames, cameras, "
                           f"3, H, W), expected {expected} from the manifest's world config and the log's cameras")
    for key in FINITE_LOG_ARRAYS:
        values = log[key]
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise DatasetError(f"{folder / 'log.npz'}: {key} holds NaN or inf (first at row {row}); "
                               "ego status and trajectories must be finite")


def check_timing(folder: Path, log: dict[str, np.ndarray], world: dict) -> None:
    """Refuse a scene whose log was not recorded at the manifest's timing and rig: key frames every
    ``sim_hz // keyframe_hz`` log steps over ``scene_seconds``, a log of ``(scene_seconds + future_seconds)
    * sim_hz + 1`` steps, and the rig's camera count (what the ground truth, the horizons and the renders read).

    Args:
        folder: the scene's folder (its dataset's manifest.json is two folders up).
        log: the arrays of its log.npz.
        world: the manifest's world config.
    Raises:
        DatasetError: one line naming the manifest's fields and the log.
    """
    manifest, path = folder.parents[1] / MANIFEST, folder / "log.npz"
    every = world["sim_hz"] // world["keyframe_hz"]
    keyframes = int(round(world["scene_seconds"] * world["keyframe_hz"]))
    expected = np.arange(keyframes) * every
    found = np.asarray(log["keyframe_steps"])
    if found.shape != expected.shape or not np.array_equal(found, expected):
        spacing = np.unique(np.diff(found)).tolist() if len(found) > 1 else []
        raise DatasetError(f"{manifest}: world.sim_hz {world['sim_hz']}, keyframe_hz {world['keyframe_hz']} and "
                           f"scene_seconds {world['scene_seconds']} give {keyframes} key frames {every} log steps "
                           f"apart; {path} holds {len(found)} key frames {spacing} steps apart: the manifest does "
                           "not describe its logs")
    steps = int(round((world["scene_seconds"] + world["future_seconds"]) * world["sim_hz"])) + 1
    if len(log["ego"]) != steps:
        raise DatasetError(f"{manifest}: world.scene_seconds {world['scene_seconds']} + future_seconds "
                           f"{world['future_seconds']} at sim_hz {world['sim_hz']} give {steps} log steps; {path} "
                           f"holds {len(log['ego'])}: the manifest does not describe its logs")
    cameras = world["num_cameras"] if world["cameras"] == "ring" else len(PRESETS.get(world["cameras"], ()))
    if len(log["intrinsics"]) != cameras:
        raise DatasetError(f"{manifest}: world.cameras {world['cameras']!r} (num_cameras {world['num_cameras']}) "
                           f"is a rig of {cameras} cameras; {path} holds {len(log['intrinsics'])}: the manifest "
                           "does not describe its logs")


def check_lidar(folder: Path, lidar: np.ndarray, keyframes: int, world: dict) -> None:
    """Refuse a lidar.npy that is not (K, 1, S, S) for the manifest's ``lidar_bev_size`` S.

    Raises:
        DatasetError: one line naming the manifest's field and the file.
    """
    size = world["lidar_bev_size"]
    if tuple(lidar.shape) != (keyframes, 1, size, size):
        raise DatasetError(f"{folder.parents[1] / MANIFEST}: world.lidar_bev_size {size} gives rasters "
                           f"({keyframes}, 1, {size}, {size}); {folder / 'lidar.npy'} holds {tuple(lidar.shape)}: "
                           "the manifest does not describe its data")


class _Scene:
    """What one scene contributes to its samples, loaded (and checked) once per process."""

    def __init__(self, folder: Path, with_lidar: bool, world: dict):
        self.images = np.load(folder / "images.npy", mmap_mode="r")
        self.lidar = np.load(folder / "lidar.npy", mmap_mode="r") if with_lidar else None
        with np.load(folder / "log.npz", allow_pickle=False) as log:
            self.log = {key: log[key] for key in log.files}
        check_scene(folder, self.images, self.log, world)
        if self.lidar is not None:
            check_lidar(folder, self.lidar, len(self.images), world)
        road_map = read_json(folder / "map.json")
        self.drivable, self.origin = drivable_raster([np.asarray(p) for p in road_map["drivable_area"]],
                                                     DRIVABLE_RESOLUTION)
        self.route = self.log["route"]
        self.route_s = geo.arc_length(self.route)


class SyntheticDataset(LazyScenes, Dataset):
    """Canonical samples of one split of a generated synthetic world.

    Args:
        root: the dataset folder written by ``dynflowdrive generate``.
        split: "train" or "val".
        data: how samples are composed (T, delta, A, raster sizes).
        verify: "size" checks every file's size at open and each scene's checksums on first use;
            "full" also checks every checksum at open; "none" trusts the files.
    """

    def __init__(self, root: str | Path, split: str = "train", data: DataConfig | None = None,
                 verify: Literal["none", "size", "full"] = "size"):
        self.root = Path(root)
        self.split = split
        self.data = data or DataConfig()
        self.verify = verify
        self.manifest = read_manifest(self.root)
        if split not in self.manifest["splits"]:
            raise DatasetError(f"{self.root / 'manifest.json'}: no split {split!r} "
                               f"(has {', '.join(self.manifest['splits'])})")
        world = self.manifest["world"]
        self.keyframe_every = world["sim_hz"] // world["keyframe_hz"]
        self.with_lidar = bool(world["lidar"])
        names = sorted({n.rsplit("/", 1)[0] for n in self.manifest["files"] if n.startswith(f"{split}/")})
        self.scene_names = names
        unlisted = [n for n in names if (f"{n}/lidar.npy" in self.manifest["files"]) != self.with_lidar]
        if unlisted:
            raise DatasetError(f"{self.root / MANIFEST}: world.lidar is {world['lidar']} but {unlisted[0]} "
                               f"{'lacks' if self.with_lidar else 'holds'} a lidar.npy: the manifest does not "
                               "describe its data")
        expected = self.manifest["splits"][split]["scenes"]
        if len(names) != expected:
            raise DatasetError(f"{self.root / 'manifest.json'}: split {split} lists {len(names)} scenes, "
                               f"its count says {expected}")
        if verify != "none":
            files = [n for n in self.manifest["files"] if n.startswith(f"{split}/")]
            check_files(self.root, self.manifest, files, checksums=verify == "full")
        keyframes = int(round(world["scene_seconds"] * world["keyframe_hz"]))
        first = 1 if self.data.history else 0  # a scene's first key frame has no earlier one
        self.index = [(s, k) for s in range(len(names)) for k in range(first, keyframes)]

    def scene(self, i: int) -> _Scene:
        """The loaded scene ``i`` (verified on first use unless verify="none")."""
        files = SCENE_FILES + (("lidar.npy",) if self.with_lidar else ())
        return self._scene(i, self.scene_names[i], files,
                           lambda folder: _Scene(folder, self.with_lidar, self.manifest["world"]))

    def __getitem__(self, item: int) -> Sample:
        scene_index, k = self.index[item]
        return self.compose(scene_index, k)

    def token(self, scene_index: int, k: int) -> str:
        """The sample token of key frame ``k`` of scene ``scene_index`` (unique across splits)."""
        return f"{self.split}-{self.scene_names[scene_index].rsplit('/', 1)[-1]}-{k:03d}"

    def compose(self, scene_index: int, k: int) -> Sample:
        """The canonical sample at key frame ``k`` of scene ``scene_index``."""
        cfg = self.data
        scene = self.scene(scene_index)
        log = scene.log
        ego, boxes, present = log["ego"], log["boxes"], log["present"]
        steps = len(ego)
        t = int(log["keyframe_steps"][k])
        pose = ego[t, :3]
        # GT: future key frames of the log in the ego frame at t
        future = t + self.keyframe_every * np.arange(1, cfg.num_future + 1)
        valid = future < steps
        fut = np.clip(future, 0, steps - 1)
        gt = np.zeros((cfg.num_future, 3), np.float32)
        gt[:, :2] = geo.to_frame(ego[fut, :2], pose)
        gt[:, 2] = geo.wrap_angle(ego[fut, 2] - pose[2])
        gt[~valid] = 0.0
        last = int(np.nonzero(valid)[0][-1]) if valid.any() else 0
        command = command_from_trajectory(gt[: last + 1, :2])
        # ego status in the ego frame: vx, vy, ax, ay, yaw rate
        v, a, yaw_rate, kappa = ego[t, 3], ego[t, 4], ego[t, 5], ego[t, 6]
        ego_status = np.array([v, 0.0, a, v * v * kappa, yaw_rate], np.float32)
        agents = self._agents(boxes, present, t, fut, valid, pose, log["types"])
        images = np.asarray(scene.images[k])
        kn = k + cfg.delta
        next_valid = kn < len(scene.images)
        next_images = np.asarray(scene.images[kn]) if next_valid else np.zeros_like(images)
        drivable = sample_raster(scene.drivable, scene.origin, DRIVABLE_RESOLUTION, pose, cfg.drivable_cells,
                                 cfg.drivable_resolution)
        route_s = log["ego_s"][t] + 2.0 * np.arange(cfg.route_points)
        route_xy = np.stack([np.interp(route_s, scene.route_s, scene.route[:, 0]),
                             np.interp(route_s, scene.route_s, scene.route[:, 1])], axis=1)
        lidar = np.asarray(scene.lidar[k], np.float32) if scene.lidar is not None else None
        if cfg.history and k == 0:
            raise IndexError(f"{self.scene_names[scene_index]}: key frame 0 has no earlier frame (data.history)")
        prev_images = np.asarray(scene.images[k - 1]) if cfg.history else None
        name = self.scene_names[scene_index].rsplit("/", 1)[-1]
        meta = {"scene": f"{self.split}/{name}", "token": self.token(scene_index, k), "keyframe": k,
                "timestamp": t / (self.keyframe_every * self.manifest["world"]["keyframe_hz"])}
        return Sample(
            images=images, next_images=next_images, next_valid=bool(next_valid),
            intrinsics=log["intrinsics"], extrinsics=log["extrinsics"], command=command,
            ego_status=ego_status, gt_trajectory=gt, gt_trajectory_mask=valid, **agents,
            drivable_area=drivable.astype(bool), route=geo.to_frame(route_xy, pose).astype(np.float32),
            lidar_bev=lidar, prev_images=prev_images, meta=meta)

    def _agents(self, boxes: np.ndarray, present: np.ndarray, t: int, fut: np.ndarray, valid: np.ndarray,
                pose: np.ndarray, types: np.ndarray) -> dict[str, np.ndarray]:
        """The A nearest road users at t, their boxes now and at each future step, in the ego frame."""
        cfg = self.data
        now = np.nonzero(present[t])[0]
        xy = geo.to_frame(boxes[t, now, :2].astype(np.float64), pose)
        order = now[np.argsort(np.hypot(xy[:, 0], xy[:, 1]), kind="stable")][: cfg.max_agents]
        count = len(order)

        def in_ego(rows: np.ndarray) -> np.ndarray:  # (..., 9) world -> (..., 5) ego frame
            out = np.zeros(rows.shape[:-1] + (5,), np.float32)
            out[..., :2] = geo.to_frame(rows[..., :2].astype(np.float64), pose)
            out[..., 2:4] = rows[..., 3:5]
            out[..., 4] = geo.wrap_angle(rows[..., 6] - pose[2])
            return out

        agent_boxes = np.zeros((cfg.max_agents, 5), np.float32)
        agent_boxes[:count] = in_ego(boxes[t, order])
        agent_types = np.zeros(cfg.max_agents, np.int64)
        agent_types[:count] = types[order]
        agent_mask = np.zeros(cfg.max_agents, bool)
        agent_mask[:count] = True
        future = np.zeros((cfg.num_future, cfg.max_agents, 5), np.float32)
        future[:, :count] = in_ego(boxes[fut][:, order])
        future_mask = np.zeros((cfg.num_future, cfg.max_agents), bool)
        future_mask[:, :count] = present[fut][:, order] & valid[:, None]
        future[~future_mask] = 0.0
        return {"agent_boxes": agent_boxes, "agent_types": agent_types, "agent_mask": agent_mask,
                "agent_boxes_future": future, "agent_future_mask": future_mask}


