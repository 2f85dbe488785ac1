"""Pinhole camera rigs mounted on the ego car, and projection between the ego frame and pixels.

Frames: ego x forward, y left, z up, origin at the rear axle (metres, radians); camera frame OpenCV
(x right, y down, z forward). Extrinsics are camera-to-ego 4x4 transforms, intrinsics 3x3 pinhole
matrices in pixels with the continuous pixel convention: pixel (column i, row j) covers
[i, i + 1) x [j, j + 1), so the principal point of a centred camera is (W / 2, H / 2) and the ray of a
pixel goes through its centre (i + 0.5, j + 0.5). V is the number of cameras.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import numpy as np

NEAR_PLANE = 0.1  # metres along the optical axis; nothing nearer is projected or rendered

# name: (x, y, z) mounting in the ego frame, yaw in degrees (0 = forward, + = to the left), horizontal FOV
_MOUNTS: dict[str, tuple[tuple[float, float, float], float, float]] = {
    "CAM_FRONT": ((1.70, 0.00, 1.51), 0.0, 70.0),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.52), -55.0, 70.0),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0, 70.0),
    "CAM_BACK": ((0.05, 0.00, 1.58), 180.0, 110.0),
    "CAM_BACK_LEFT": ((1.04, 0.81, 1.56), 110.0, 70.0),
    "CAM_BACK_RIGHT": ((1.05, -0.80, 1.57), -110.0, 70.0),
}

# preset: camera names in the order of the V axis (the nuScenes order used by BEVFormer-style code)
PRESETS: dict[str, tuple[str, ...]] = {
    "nuscenes": (
        "CAM_FRONT",
        "CAM_FRONT_RIGHT",
        "CAM_FRONT_LEFT",
        "CAM_BACK",
        "CAM_BACK_LEFT",
        "CAM_BACK_RIGHT",
    ),
    "front3": ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT"),
    "front": ("CAM_FRONT",),
}


def camera_count(world) -> int:
    """How many cameras the rig of a world config (``config.WorldConfig``) has."""
    return world.num_cameras if world.cameras == "ring" else len(PRESETS[world.cameras])


@dataclass(frozen=True)
class CameraRig:
    """V pinhole cameras rigidly mounted on the ego car.

    Attributes:
        names: (V,) camera names, e.g. ``("CAM_FRONT", "CAM_FRONT_RIGHT", ...)``.
        intrinsics: (V, 3, 3) float32 pinhole matrices in pixels.
        extrinsics: (V, 4, 4) float32 camera-to-ego transforms.
        height: image height H in pixels.
        width: image width W in pixels.
    """

    names: tuple[str, ...]
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    height: int
    width: int

    def __post_init__(self) -> None:
        num_views = len(self.names)
        if self.intrinsics.shape != (num_views, 3, 3):
            raise ValueError(f"intrinsics must be (V={num_views}, 3, 3), got {self.intrinsics.shape}")
        if self.extrinsics.shape != (num_views, 4, 4):
            raise ValueError(f"extrinsics must be (V={num_views}, 4, 4), got {self.extrinsics.shape}")
        if self.height < 1 or self.width < 1:
            raise ValueError(f"image size must be positive, got {self.height}x{self.width}")


def level_camera_to_ego(position: tuple[float, float, float], yaw: float) -> np.ndarray:
    """Camera-to-ego transform of a level camera (no pitch, no roll) looking along ``yaw``.

    Args:
        position: (x, y, z) of the optical centre in the ego frame, metres.
        yaw: heading of the optical axis in the ego frame, radians (0 = forward, + = left).
    Returns:
        (4, 4) float64 transform whose rotation columns are the camera x, y, z axes in the ego frame.
    """
    cos, sin = np.cos(yaw), np.sin(yaw)
    transform = np.eye(4)
    transform[:3, 0] = (sin, -cos, 0.0)  # camera x (right): the optical axis turned 90 degrees clockwise
    transform[:3, 1] = (0.0, 0.0, -1.0)  # camera y (down)
    transform[:3, 2] = (cos, sin, 0.0)  # camera z (forward)
    transform[:3, 3] = position
    return transform


def ring_mounts(count: int) -> dict[str, tuple[tuple[float, float, float], float, float]]:
    """``count`` cameras evenly spaced in yaw on the roof (the first looks forward), overlapping by 10 degrees."""
    fov = min(360.0 / count + 10.0, 120.0)
    mounts = {}
    for k in range(count):
        yaw = 360.0 * k / count
        yaw = yaw - 360.0 if yaw > 180.0 else yaw
        position = (1.0 + 0.6 * np.cos(np.radians(yaw)), 0.6 * np.sin(np.radians(yaw)), 1.6)
        mounts[f"CAM_RING_{k}"] = (position, yaw, fov)
    return mounts


def make_rig(preset: Literal["nuscenes", "front3", "front", "ring"], height: int, width: int,
             num_cameras: int = 6) -> CameraRig:
    """Build a rig with roughly the nuScenes mounting, square pixels and centred principal points.

    Args:
        preset: "nuscenes" (6 surround cameras), "front3" (the three front ones, NavSim), "front", or
            "ring" (``num_cameras`` cameras evenly spaced in yaw, any count).
        height: image height H in pixels, >= 16.
        width: image width W in pixels, >= 16.
        num_cameras: how many cameras the "ring" preset has (ignored by the others).
    Returns:
        The rig; in the nuScenes layout CAM_BACK has a 110 degree horizontal FOV, the others 70 degrees.
    """
    if preset not in (*PRESETS, "ring"):
        raise ValueError(f"unknown camera preset {preset!r}; valid presets: {', '.join((*PRESETS, 'ring'))}")
    if height < 16 or width < 16:
        raise ValueError(f"image size must be at least 16x16, got {height}x{width}")
    if preset == "ring" and num_cameras < 1:
        raise ValueError(f"num_cameras must be >= 1, got {num_cameras}")
    mounts = ring_mounts(num_cameras) if preset == "ring" else _MOUNTS
    names = tuple(mounts) if preset == "ring" else PRESETS[preset]
    intrinsics = np.zeros((len(names), 3, 3), np.float32)
    extrinsics = np.zeros((len(names), 4, 4), np.float32)
    for view, name in enumerate(names):
        position, yaw_deg, fov_deg = mounts[name]
        focal = (width / 2) / np.tan(np.radians(fov_deg) / 2)
        intrinsics[view] = [[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]]
        extrinsics[view] = level_camera_to_ego(position, np.radians(yaw_deg))
    return CameraRig(names, intrinsics, extrinsics, height, width)


def scale_rig(rig: CameraRig, factor: int) -> CameraRig:
    """The same cameras at ``factor`` times the resolution (each pixel split into factor x factor).

    Args:
        rig: the rig at the output resolution.
        factor: integer scale >= 1.
    Returns:
        A rig of size (factor * H, factor * W) whose focal lengths and principal points are scaled too
        (exact under the continuous pixel convention).
    """
    scale = np.diag([factor, factor, 1.0]).astype(np.float32)
    intrinsics = (scale @ rig.intrinsics).astype(np.float32)
    return dataclasses.replace(
        rig, intrinsics=intrinsics, height=rig.height * factor, width=rig.width * factor
    )


def project_points(rig: CameraRig, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project ego-frame points into every camera.

    Args:
        rig: the camera rig.
        points_ego: (N, 3) points in the ego frame, metres.
    Returns:
        uv: (V, N, 2) continuous pixel coordinates (column, row); NaN where depth <= 0.
        depth: (V, N) metres along each optical axis.
        visible: (V, N) bool, depth > NEAR_PLANE and 0 <= u < W and 0 <= v < H.
    """
    points_ego = np.asarray(points_ego, np.float64)
    if points_ego.ndim != 2 or points_ego.shape[1] != 3:
        raise ValueError(f"points_ego must be (N, 3), got {points_ego.shape}")
    rotation = rig.extrinsics[:, :3, :3].astype(np.float64)  # (V, 3, 3) camera-to-ego
    origin = rig.extrinsics[:, :3, 3].astype(np.float64)  # (V, 3)
    # ego-to-camera: R^T (p - t), written as (p - t) R for row vectors
    points_cam = np.einsum("vnk,vkc->vnc", points_ego[None] - origin[:, None], rotation)  # (V, N, 3)
    pixels = np.einsum("vij,vnj->vni", rig.intrinsics.astype(np.float64), points_cam)  # (V, N, 3)
    depth = points_cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.where(depth[..., None] > 0, pixels[..., :2] / pixels[..., 2:], np.nan)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] < rig.width) & (uv[..., 1] >= 0) & (uv[..., 1] < rig.height)
    visible = (depth > NEAR_PLANE) & inside
    return uv, depth, visible


def back_project(rig: CameraRig, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rays through continuous pixel coordinates, in the ego frame.

    Args:
        rig: the camera rig.
        uv: (V, N, 2) pixel coordinates (column, row) per camera.
    Returns:
        origins: (V, 3) optical centres in the ego frame.
        directions: (V, N, 3) ego-frame directions scaled to unit depth, so the point at ray parameter
            t is ``origin + t * direction`` and lies t metres along the optical axis.
    """
    uv = np.asarray(uv, np.float64)
    if uv.ndim != 3 or uv.shape[0] != len(rig.names) or uv.shape[2] != 2:
        raise ValueError(f"uv must be (V={len(rig.names)}, N, 2), got {uv.shape}")
    homogeneous = np.concatenate([uv, np.ones_like(uv[..., :1])], axis=-1)  # (V, N, 3)
    inverse = np.linalg.inv(rig.intrinsics.astype(np.float64))  # (V, 3, 3)
    rays_cam = np.einsum("vij,vnj->vni", inverse, homogeneous)
    rays_cam = rays_cam / rays_cam[..., 2:]  # unit depth also for intrinsics with skew or scale
    directions = np.einsum("vij,vnj->vni", rig.extrinsics[:, :3, :3].astype(np.float64), rays_cam)
    return rig.extrinsics[:, :3, 3].astype(np.float64), directions


def pixel_rays(rig: CameraRig) -> tuple[np.ndarray, np.ndarray]:
    """Rays through every pixel centre (i + 0.5, j + 0.5), in the ego frame.

    Args:
        rig: the camera rig.
    Returns:
        origins: (V, 3) optical centres in the ego frame.
        directions: (V, H, W, 3) ego-frame directions scaled to unit depth (see ``back_project``).
    """
    cols, rows = np.meshgrid(np.arange(rig.width) + 0.5, np.arange(rig.height) + 0.5)  # (H, W)
    uv = np.stack([cols, rows], axis=-1).reshape(1, -1, 2)  # (1, H*W, 2)
    origins, directions = back_project(rig, np.repeat(uv, len(rig.names), axis=0))
    return origins, directions.reshape(len(rig.names), rig.height, rig.width, 3)


_TILES = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))


def tile_views(images: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """One picture of all views: front cameras on top (left to right), rear ones below.

    Args:
        images: (V, 3, H, W) uint8 RGB.
        names: (V,) camera names; views with other names go in one row in the given order.
    Returns:
        (rows * H, columns * W, 3) uint8 RGB, black where a layout slot has no camera.
    """
    if images.ndim != 4 or images.shape[:2] != (len(names), 3):
        raise ValueError(f"images must be (V={len(names)}, 3, H, W), got {images.shape}")
    layout = [row for row in _TILES if set(row) & set(names)]
    if not set(names) <= {name for row in _TILES for name in row}:
        layout = [tuple(names)]
    height, width = images.shape[2:]
    tiled = np.zeros((len(layout) * height, len(layout[0]) * width, 3), np.uint8)
    for r, row in enumerate(layout):
        for c, name in enumerate(row):
            if name in names:
                view = images[names.index(name)].transpose(1, 2, 0)
                tiled[r * height : (r + 1) * height, c * width : (c + 1) * width] = view
    return tiled
