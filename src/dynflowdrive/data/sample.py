"""The canonical Sample (one key frame) and the collated Batch (docs/design.md section 2).

Every data source produces these records. Dimensions: V cameras, T future waypoints, A agents,
E ego-status values, P route points. Units are metres, radians and seconds; positions are in the ego
frame at t (x forward, y left, origin at the rear axle).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor

# Road-user types shared by every source.
AGENT_TYPES = ("vehicle", "pedestrian", "parked_vehicle")
VEHICLE, PEDESTRIAN, PARKED = range(len(AGENT_TYPES))

# Commands, the VAD/LAW convention.
TURN_RIGHT, TURN_LEFT, GO_STRAIGHT = 0, 1, 2
COMMAND_NAMES = ("right", "left", "straight")

EGO_STATUS_FIELDS = ("vx", "vy", "ax", "ay", "yaw_rate")  # ego frame at t: m/s, m/s^2, rad/s


def command_from_trajectory(xy: np.ndarray, threshold: float = 2.0) -> int:
    """The driving command from the GT position at the last future step (docs/design.md section 2).

    Args:
        xy: (T, 2) future positions in the ego frame (x forward, y left), metres; the last one decides.
        threshold: lateral offset in metres beyond which the command is a turn.
    Returns:
        0 = turn right (y <= -threshold), 1 = turn left (y >= threshold), else 2 = go straight.
    """
    y = float(xy[-1, 1])
    if y <= -threshold:
        return TURN_RIGHT
    if y >= threshold:
        return TURN_LEFT
    return GO_STRAIGHT


def _shape_error(name: str, expected: str, got: tuple) -> ValueError:
    return ValueError(f"{name} must be {expected}, got {tuple(got)}")


def _check_array(name: str, value: Any, ndim: int, dtypes: tuple, expected: str) -> None:
    if not isinstance(value, np.ndarray | Tensor):
        raise TypeError(f"{name} must be an array, got {type(value).__name__}")
    if value.ndim != ndim:
        raise _shape_error(name, expected, value.shape)
    dtype_name = str(value.dtype).replace("torch.", "")
    if dtype_name not in dtypes:
        raise TypeError(f"{name} must have dtype {' or '.join(dtypes)}, got {dtype_name}")


def _check_dims(name: str, shape: tuple, dims: dict[str, int], letters: str, expected: str) -> None:
    """Check ``shape`` against named dimensions, binding letters not yet in ``dims``."""
    for size, letter in zip(shape, letters, strict=True):
        if letter.isdigit():
            if size != int(letter):
                raise _shape_error(name, expected, shape)
        elif dims.setdefault(letter, size) != size:
            raise _shape_error(name, expected + f" with {letter}={dims[letter]}", shape)


FLOAT = ("float32",)
FLOATS = ("float32", "float64", "float16", "bfloat16")
# name: (dims with a leading batch dimension dropped, dtypes, what the values are)
SPEC: dict[str, tuple[str, tuple[str, ...], str]] = {
    "images": ("V3HW", ("uint8",), ""),
    "next_images": ("V3HW", ("uint8",), "like images"),
    "intrinsics": ("V33", FLOAT, ""),
    "extrinsics": ("V44", FLOAT, ""),
    "ego_status": ("E", FLOAT, ""),
    "gt_trajectory": ("T3", FLOAT, "as (x, y, yaw)"),
    "gt_trajectory_mask": ("T", ("bool",), ""),
    "agent_boxes": ("A5", FLOAT, "as (x, y, length, width, yaw)"),
    "agent_types": ("A", ("int64",), ""),
    "agent_mask": ("A", ("bool",), ""),
    "agent_boxes_future": ("TA5", FLOAT, ""),
    "agent_future_mask": ("TA", ("bool",), ""),
    "drivable_area": ("XY", ("bool",), "raster"),
    "route": ("P2", FLOAT, ""),
}
FINITE_FIELDS = ("ego_status", "gt_trajectory", "intrinsics", "extrinsics")
OPTIONAL = ("lidar_bev", "prev_images")  # fields a source may leave out (None in every sample of a batch)


def expected_shape(name: str) -> str:
    """The field's shape as error messages print it, e.g. "(V, 3, H, W) uint8" or "(T, 3) as (x, y, yaw)"."""
    letters, dtypes, note = SPEC[name]
    shape = "(" + ", ".join(letters) + ("," if len(letters) == 1 else "") + ")"
    words = [shape] + (["uint8"] if dtypes == ("uint8",) else []) + ([note] if note else [])
    return " ".join(words)


def _validate(record: Any, batched: bool) -> None:
    dims: dict[str, int] = {}
    lead = "B" if batched else ""
    for name, (letters, dtypes, _) in SPEC.items():
        value = getattr(record, name)
        expected = ("(B, " + expected_shape(name)[1:]) if batched else expected_shape(name)
        _check_array(name, value, len(lead + letters), dtypes, expected)
        _check_dims(name, tuple(value.shape), dims, lead + letters, expected)
    if record.lidar_bev is not None:
        _check_array("lidar_bev", record.lidar_bev, 3 + batched, FLOATS, "(C, Hb, Wb) float")
        if batched and record.lidar_bev.shape[0] != dims["B"]:
            raise _shape_error("lidar_bev", f"(B={dims['B']}, C, Hb, Wb)", record.lidar_bev.shape)
    if record.prev_images is not None:
        expected = ("(B, " if batched else "(") + "V, 3, H, W) uint8 like images"
        _check_array("prev_images", record.prev_images, 4 + batched, ("uint8",), expected)
        if tuple(record.prev_images.shape) != tuple(record.images.shape):
            raise _shape_error("prev_images", expected, record.prev_images.shape)


@dataclass
class Sample:
    """One key frame in canonical form (NumPy arrays, no batch dimension).

    Attributes:
        images: (V, 3, H, W) uint8 surround cameras at t.
        next_images: (V, 3, H, W) uint8, the same cameras at t + delta (zeros where ``next_valid`` is False).
        next_valid: whether a frame at t + delta exists in the same scene.
        intrinsics: (V, 3, 3) pinhole matrices in pixels.
        extrinsics: (V, 4, 4) camera-to-ego transforms (camera axes x right, y down, z forward).
        command: 0 right, 1 left, 2 straight.
        ego_status: (E,) see EGO_STATUS_FIELDS.
        gt_trajectory: (T, 3) future ego poses (x, y, yaw) at 0.5 s steps, ego frame at t.
        gt_trajectory_mask: (T,) False where the log ends early.
        agent_boxes: (A, 5) road users at t (x, y, length, width, yaw), nearest first, padded.
        agent_types: (A,) index into AGENT_TYPES.
        agent_mask: (A,) True for real agents.
        agent_boxes_future: (T, A, 5) the same agents at each future step.
        agent_future_mask: (T, A) True where the agent exists at that step.
        drivable_area: (X, Y) bool raster centred on the ego; row 0 is the front, column 0 the left.
        route: (P, 2) route centreline ahead of the ego.
        lidar_bev: optional (C, Hb, Wb) LiDAR raster.
        prev_images: optional (V, 3, H, W) uint8, the same cameras one key frame (0.5 s) before t: past
            input for a planner with ``model.history`` (``data.history`` makes a source provide it).
        meta: scene id, sample token, timestamp and the like.
    """

    images: np.ndarray
    next_images: np.ndarray
    next_valid: bool
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    command: int
    ego_status: np.ndarray
    gt_trajectory: np.ndarray
    gt_trajectory_mask: np.ndarray
    agent_boxes: np.ndarray
    agent_types: np.ndarray
    agent_mask: np.ndarray
    agent_boxes_future: np.ndarray
    agent_future_mask: np.ndarray
    drivable_area: np.ndarray
    route: np.ndarray
    lidar_bev: np.ndarray | None = None
    prev_images: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        _validate(self, batched=False)
        if self.command not in (TURN_RIGHT, TURN_LEFT, GO_STRAIGHT):
            raise ValueError(f"command must be 0 (right), 1 (left) or 2 (straight), got {self.command}")
        for name in FINITE_FIELDS:  # a NaN here would become a NaN loss many steps later
            value = np.asarray(getattr(self, name))
            if not np.isfinite(value).all():
                where = f" (sample {self.meta['token']})" if "token" in self.meta else ""
                raise ValueError(f"{name} must be finite, got NaN or inf{where}: {value.tolist()}")


@dataclass
class Batch:
    """Samples collated along a leading batch dimension B (torch tensors)."""

    images: Tensor
    next_images: Tensor
    next_valid: Tensor  # (B,) bool
    intrinsics: Tensor
    extrinsics: Tensor
    command: Tensor  # (B,) int64
    ego_status: Tensor
    gt_trajectory: Tensor
    gt_trajectory_mask: Tensor
    agent_boxes: Tensor
    agent_types: Tensor
    agent_mask: Tensor
    agent_boxes_future: Tensor
    agent_future_mask: Tensor
    drivable_area: Tensor
    route: Tensor
    lidar_bev: Tensor | None = None
    prev_images: Tensor | None = None
    meta: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        _validate(self, batched=True)
        size = self.images.shape[0]
        for name in ("next_valid", "command"):
            value = getattr(self, name)
            if tuple(value.shape) != (size,):
                raise _shape_error(name, f"(B,) with B={size}", value.shape)

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        """The same batch with every tensor on ``device``."""
        moved = {}
        for f in fields(self):
            value = getattr(self, f.name)
            moved[f.name] = value.to(device, non_blocking=non_blocking) if isinstance(value, Tensor) else value
        return Batch(**moved)

    def pin_memory(self) -> Batch:
        """Pinned copies of every tensor (called by the DataLoader with ``pin_memory=True``)."""
        pinned = {}
        for f in fields(self):
            value = getattr(self, f.name)
            pinned[f.name] = value.pin_memory() if isinstance(value, Tensor) else value
        return Batch(**pinned)


def collate(samples: list[Sample]) -> Batch:
    """Stack samples into a Batch; every sample must have the same V, T, A, E, P and image size."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    stacked: dict[str, Any] = {}
    for name in SPEC:
        arrays = [getattr(s, name) for s in samples]
        shapes = {a.shape for a in arrays}
        if len(shapes) > 1:
            raise ValueError(f"{name} has different shapes across the batch: {sorted(shapes)}")
        stacked[name] = torch.from_numpy(np.stack(arrays))
    stacked["next_valid"] = torch.tensor([s.next_valid for s in samples], dtype=torch.bool)
    stacked["command"] = torch.tensor([s.command for s in samples], dtype=torch.int64)
    for name in OPTIONAL:
        arrays = [getattr(s, name) for s in samples]
        if any(x is None for x in arrays) and not all(x is None for x in arrays):
            raise ValueError(f"{name} is present in some samples of the batch but not in others")
        stacked[name] = None if arrays[0] is None else torch.from_numpy(np.stack(arrays))
    stacked["meta"] = [s.meta for s in samples]
    return Batch(**stacked)
