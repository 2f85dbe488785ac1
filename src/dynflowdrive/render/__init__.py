"""Cameras, the ray-casting image renderer and the LiDAR BEV of the synthetic world."""

from dynflowdrive.render.cameras import (
    NEAR_PLANE,
    PRESETS,
    CameraRig,
    back_project,
    make_rig,
    pixel_rays,
    project_points,
    scale_rig,
    tile_views,
)
from dynflowdrive.render.lidar import LidarSensor, lidar_bev, lidar_points
from dynflowdrive.render.renderer import GROUND_CLASSES, PALETTE, GroundRaster, Renderer

__all__ = [
    "GROUND_CLASSES",
    "NEAR_PLANE",
    "PALETTE",
    "PRESETS",
    "CameraRig",
    "GroundRaster",
    "LidarSensor",
    "Renderer",
    "back_project",
    "lidar_bev",
    "lidar_points",
    "make_rig",
    "pixel_rays",
    "project_points",
    "scale_rig",
    "tile_views",
]
