"""NavSim's inputs and targets in the package's terms: the converters the NavSim agent is built from.

They turn NavSim's AgentInput and Scene (or one of our Samples) into the feature and target dicts the agent
reads, and a batch of those into our Batch. They need no NavSim devkit (evaluation/navsim_agent.py holds
the agent and its builders, which do). Shapes and frames: the agent module's docstring.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from dynflowdrive.config import Config
from dynflowdrive.data.sample import GO_STRAIGHT, TURN_LEFT, TURN_RIGHT, Batch, Sample
from dynflowdrive.data.synthetic.lidar import bev_histogram

# NavSim camera names in the order of our rigs' V axis (geometry/cameras.py PRESETS)
NAVSIM_RIGS = {"front3": ("cam_f0", "cam_r0", "cam_l0"), "front": ("cam_f0",),
               "nuscenes": ("cam_f0", "cam_r0", "cam_l0", "cam_b0", "cam_l2", "cam_r2")}


ALL_CAMERAS = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")


NAVSIM_COMMANDS = (TURN_LEFT, GO_STRAIGHT, TURN_RIGHT, GO_STRAIGHT)  # one-hot index -> ours; 3 is "unknown"


FRAME_INTERVAL = 0.5  # seconds between NavSim frames


NUM_POSES = 8  # NavSim's trajectory: 4 s at 0.5 s


@dataclass(frozen=True)
class AgentSettings:
    """What the agent's feature and target builders produce.

    Attributes:
        cameras: NavSim camera names in the order of the planner's V axis.
        image_size: (H, W) pixels of each view.
        lidar_size: S cells per side of the LiDAR raster; 0 without LiDAR.
        history: also the cameras one frame (0.5 s) earlier, as prev_images.
        delta: frames to the world model's target cameras (next_images); 0 without a world model.
        current_frame: index of the frame at t in NavSim's scene (4 history frames: 3).
    """

    cameras: tuple[str, ...]
    image_size: tuple[int, int]
    lidar_size: int = 0
    history: bool = False
    delta: int = 0
    current_frame: int = 3


def agent_settings(config: Config, world_model: bool = False, current_frame: int = 3) -> AgentSettings:
    """The builders' settings of a config; ``world_model`` adds the next_images target."""
    if config.world.cameras not in NAVSIM_RIGS:
        raise ValueError(f"world.cameras must be one of {', '.join(NAVSIM_RIGS)} for NavSim, "
                         f"got {config.world.cameras!r}")
    if config.data.num_future != NUM_POSES:
        raise ValueError(f"data.num_future must be {NUM_POSES} (NavSim's 4 s), got {config.data.num_future}")
    return AgentSettings(cameras=NAVSIM_RIGS[config.world.cameras],
                         image_size=(config.world.image_height, config.world.image_width),
                         lidar_size=config.world.lidar_bev_size if config.model.lidar else 0,
                         history=config.model.history, delta=config.data.delta if world_model else 0,
                         current_frame=current_frame)


# ---------------------------------------------------------------------------------------- features
def feature_dict(images: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray, ego_status: np.ndarray,
                 command: int, settings: AgentSettings, lidar_bev: np.ndarray | None = None,
                 prev_images: np.ndarray | None = None) -> dict[str, Tensor]:
    """The agent's features of one sample, checked against the settings (shapes in the module docstring)."""
    views, (height, width) = len(settings.cameras), settings.image_size
    if np.shape(images) != (views, 3, height, width):
        raise ValueError(f"images must be (V, 3, H, W) = {(views, 3, height, width)}, got {np.shape(images)}")
    def tensor(values, dtype) -> Tensor:  # a copy: memory-mapped sample arrays are read-only
        return torch.from_numpy(np.array(values, dtype=dtype))

    features = {"images": tensor(images, np.uint8), "intrinsics": tensor(intrinsics, np.float32),
                "extrinsics": tensor(extrinsics, np.float32), "ego_status": tensor(ego_status, np.float32),
                "command": torch.tensor(int(command), dtype=torch.int64)}
    if settings.lidar_size:
        expected = (1, settings.lidar_size, settings.lidar_size)
        if lidar_bev is None or np.shape(lidar_bev) != expected:
            raise ValueError(f"lidar_bev must be {expected}, got {None if lidar_bev is None else np.shape(lidar_bev)}")
        features["lidar_bev"] = tensor(lidar_bev, np.float32)
    if settings.history:
        if prev_images is None or np.shape(prev_images) != np.shape(images):
            raise ValueError(f"prev_images must be {np.shape(images)} like images (model.history)")
        features["prev_images"] = tensor(prev_images, np.uint8)
    return features


def features_from_sample(sample: Sample, settings: AgentSettings) -> dict[str, Tensor]:
    """The agent's features of one of our canonical samples."""
    return feature_dict(sample.images, sample.intrinsics, sample.extrinsics, sample.ego_status, sample.command,
                        settings, sample.lidar_bev, sample.prev_images)


def navsim_command(one_hot: np.ndarray) -> int:
    """Our command (0 right, 1 left, 2 straight) of NavSim's one-hot [left, straight, right, unknown]."""
    one_hot = np.asarray(one_hot)
    if one_hot.shape != (len(NAVSIM_COMMANDS),):
        raise ValueError(f"driving_command must be a one-hot ({len(NAVSIM_COMMANDS)},), got {one_hot.shape}")
    return NAVSIM_COMMANDS[int(np.argmax(one_hot))]


def navsim_views(cameras, settings: AgentSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Images (V, 3, H, W) uint8, intrinsics (V, 3, 3) and camera-to-ego extrinsics (V, 4, 4) of one frame.

    Args:
        cameras: NavSim's ``Cameras`` of the frame; each named camera needs its image (h, w, 3) uint8.
        settings: which cameras, and the (H, W) to resize to (intrinsics scaled alike).
    """
    height, width = settings.image_size
    images, intrinsics, extrinsics = [], [], []
    for name in settings.cameras:
        camera = getattr(cameras, name)
        if camera.image is None:
            raise ValueError(f"NavSim camera {name} has no image: the agent's sensor config must load it")
        image = torch.from_numpy(np.array(camera.image, np.uint8)).permute(2, 0, 1)[None].float()  # (1, 3, h, w)
        scale = np.diag([width / image.shape[-1], height / image.shape[-2], 1.0])
        if image.shape[-2:] != (height, width):
            image = nn.functional.interpolate(image, size=(height, width), mode="bilinear", antialias=True,
                                              align_corners=False)
        images.append(image[0].round().clamp(0, 255).to(torch.uint8).numpy())
        intrinsics.append(scale @ np.asarray(camera.intrinsics, np.float64))
        pose = np.eye(4)
        pose[:3, :3] = np.asarray(camera.sensor2lidar_rotation, np.float64)
        pose[:3, 3] = np.asarray(camera.sensor2lidar_translation, np.float64)
        extrinsics.append(pose)
    return np.stack(images), np.stack(intrinsics).astype(np.float32), np.stack(extrinsics).astype(np.float32)


def navsim_ego_status(ego_statuses) -> np.ndarray:
    """(5,) vx, vy, ax, ay, yaw rate at t from NavSim's ego statuses (oldest first, poses local to t)."""
    current = ego_statuses[-1]
    yaw_rate = 0.0
    if len(ego_statuses) > 1:
        turn = float(current.ego_pose[2]) - float(ego_statuses[-2].ego_pose[2])
        yaw_rate = float(np.arctan2(np.sin(turn), np.cos(turn))) / FRAME_INTERVAL
    velocity, acceleration = np.asarray(current.ego_velocity), np.asarray(current.ego_acceleration)
    return np.array([velocity[0], velocity[1], acceleration[0], acceleration[1], yaw_rate], np.float32)


def features_from_agent_input(agent_input, settings: AgentSettings) -> dict[str, Tensor]:
    """The agent's features of NavSim's AgentInput (the current frame is the last of its lists)."""
    images, intrinsics, extrinsics = navsim_views(agent_input.cameras[-1], settings)
    prev_images = navsim_views(agent_input.cameras[-2], settings)[0] if settings.history else None
    lidar_bev = None
    if settings.lidar_size:
        points = agent_input.lidars[-1].lidar_pc
        if points is None:
            raise ValueError("NavSim's lidar_pc is empty: the agent's sensor config must load it")
        lidar_bev = bev_histogram(np.asarray(points)[:3].T, settings.lidar_size)
    status = navsim_ego_status(agent_input.ego_statuses)
    command = navsim_command(agent_input.ego_statuses[-1].driving_command)
    return feature_dict(images, intrinsics, extrinsics, status, command, settings, lidar_bev, prev_images)


# ---------------------------------------------------------------------------------------- targets
def targets_from_sample(sample: Sample, settings: AgentSettings) -> dict[str, Tensor]:
    """The agent's targets of one of our canonical samples."""
    if sample.gt_trajectory.shape != (NUM_POSES, 3):
        raise ValueError(f"gt_trajectory must be ({NUM_POSES}, 3), got {sample.gt_trajectory.shape}")
    targets = {"trajectory": torch.from_numpy(np.array(sample.gt_trajectory, np.float32)),
               "trajectory_mask": torch.from_numpy(np.array(sample.gt_trajectory_mask, bool))}
    if settings.delta:
        targets["next_images"] = torch.from_numpy(np.array(sample.next_images))
        targets["next_valid"] = torch.tensor(bool(sample.next_valid))
    return targets


def targets_from_scene(scene, settings: AgentSettings) -> dict[str, Tensor]:
    """The agent's targets of NavSim's Scene: the human's 8 future poses (and the cameras delta frames ahead)."""
    poses = np.asarray(scene.get_future_trajectory(NUM_POSES).poses, np.float32)
    targets = {"trajectory": torch.as_tensor(poses), "trajectory_mask": torch.ones(NUM_POSES, dtype=torch.bool)}
    if settings.delta:
        frame = settings.current_frame + settings.delta
        valid = frame < len(scene.frames)
        valid = valid and getattr(scene.frames[frame].cameras, settings.cameras[0]).image is not None
        if valid:
            images = navsim_views(scene.frames[frame].cameras, settings)[0]
        else:
            height, width = settings.image_size
            images = np.zeros((len(settings.cameras), 3, height, width), np.uint8)
        targets["next_images"] = torch.as_tensor(images)
        targets["next_valid"] = torch.tensor(valid)
    return targets


def batch_from_features(features: dict[str, Tensor], targets: dict[str, Tensor]) -> Batch:
    """A training Batch of batched features and targets; the fields no loss reads (road users, map) are empty.

    Args:
        features: the feature dict with a leading B.
        targets: the target dict with a leading B.
    """
    images, trajectory = features["images"], targets["trajectory"]
    size, steps, device = images.shape[0], trajectory.shape[1], images.device
    next_images = targets.get("next_images")
    next_valid = targets.get("next_valid")
    return Batch(
        images=images, next_images=torch.zeros_like(images) if next_images is None else next_images,
        next_valid=torch.zeros(size, dtype=torch.bool, device=device) if next_valid is None else next_valid,
        intrinsics=features["intrinsics"], extrinsics=features["extrinsics"], command=features["command"],
        ego_status=features["ego_status"], gt_trajectory=trajectory.float(),
        gt_trajectory_mask=targets["trajectory_mask"],
        agent_boxes=torch.zeros(size, 1, 5, device=device), agent_types=torch.zeros(size, 1, dtype=torch.int64,
                                                                                    device=device),
        agent_mask=torch.zeros(size, 1, dtype=torch.bool, device=device),
        agent_boxes_future=torch.zeros(size, steps, 1, 5, device=device),
        agent_future_mask=torch.zeros(size, steps, 1, dtype=torch.bool, device=device),
        drivable_area=torch.zeros(size, 8, 8, dtype=torch.bool, device=device),
        route=torch.zeros(size, 2, 2, device=device), lidar_bev=features.get("lidar_bev"),
        prev_images=features.get("prev_images"), meta=[{} for _ in range(size)])
