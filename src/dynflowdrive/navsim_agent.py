"""A NavSim (v1.1 devkit) agent around the planner: ``DynFlowDriveAgent`` (README "NavSim").

The devkit is not on the package index, so it is imported guardedly: without navsim this module still
imports and its plain functions work (they do the feature and target builders' work, and the tests run
them on our canonical Samples); ``DynFlowDriveAgent`` and the builder classes then raise a
ModuleNotFoundError naming the missing package.

What the agent reads of NavSim's AgentInput (the current frame, and with ``model.history`` the one before):
- cameras: for ``world.cameras: front3`` NavSim's cam_f0, cam_r0, cam_l0 (the order of our rig's V axis),
  each resized to world.image_height x world.image_width with its intrinsics scaled; the extrinsics are
  NavSim's sensor2lidar rotation and translation, the LiDAR frame taken as the ego frame (NavSim's
  TransFuser does the same);
- LiDAR (``model.lidar``): the merged point cloud's x, y, z rows as the raster the synthetic world
  renders (``render.lidar.bev_histogram``: +-32 m, points above 0.2 m, counts clipped at 5);
- ego status (vx, vy, ax, ay, yaw rate), the yaw rate from the last two ego poses (0 with one frame);
- the command: NavSim's one-hot [left, straight, right, unknown] mapped to ours, unknown as straight
  (the index order follows NavSim's documentation; reference/navsim_pdms.md marks it unverified).
Targets from the Scene: the 8 future poses; with a world model also ``next_images``, the cameras
``data.delta`` frames (0.5 s each) ahead, which the sensor config then asks NavSim to load.

Feature dict (one sample; NavSim adds the batch dimension B): images (V, 3, H, W) uint8, intrinsics
(V, 3, 3), extrinsics (V, 4, 4), ego_status (5,), command () int64, lidar_bev (1, S, S) and prev_images
(V, 3, H, W) when the model reads them. Targets: trajectory (8, 3), trajectory_mask (8,), and with a
world model next_images (V, 3, H, W) and next_valid (). Poses (x, y, yaw) in the rear-axle frame at t.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from dynflowdrive.config import Config, load_config
from dynflowdrive.data.sample import GO_STRAIGHT, TURN_LEFT, TURN_RIGHT, Batch, Sample
from dynflowdrive.model.planner import Planner, PlannerOutput, build_planner
from dynflowdrive.render.lidar import bev_histogram
from dynflowdrive.train.schedule import adamw

try:  # the devkit is optional: github.com/autonomousvision/navsim, installed from source
    from navsim.agents.abstract_agent import AbstractAgent
    from navsim.common.dataclasses import SensorConfig
    from navsim.planning.training.abstract_feature_target_builder import AbstractFeatureBuilder, AbstractTargetBuilder
except ImportError as _error:
    NAVSIM_IMPORT_ERROR: ImportError | None = _error
else:
    NAVSIM_IMPORT_ERROR = None

# NavSim camera names in the order of our rigs' V axis (render/cameras.py PRESETS)
NAVSIM_RIGS = {"front3": ("cam_f0", "cam_r0", "cam_l0"), "front": ("cam_f0",),
               "nuscenes": ("cam_f0", "cam_r0", "cam_l0", "cam_b0", "cam_l2", "cam_r2")}
ALL_CAMERAS = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")
NAVSIM_COMMANDS = (TURN_LEFT, GO_STRAIGHT, TURN_RIGHT, GO_STRAIGHT)  # one-hot index -> ours; 3 is "unknown"
FRAME_INTERVAL = 0.5  # seconds between NavSim frames
NUM_POSES = 8  # NavSim's trajectory: 4 s at 0.5 s


def missing_navsim() -> ModuleNotFoundError:
    """The error raised when a navsim class is used without the devkit."""
    return ModuleNotFoundError(f"DynFlowDriveAgent needs the NavSim devkit (package 'navsim', installed from "
                               f"https://github.com/autonomousvision/navsim), which failed to import: "
                               f"{NAVSIM_IMPORT_ERROR}")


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


# ---------------------------------------------------------------------------------------- the agent
class AgentCore(nn.Module):
    """Everything of the NavSim agent that needs no navsim import; ``DynFlowDriveAgent`` adds the base class.

    Args:
        config: our YAML config file (e.g. configs/navsim_dynflowdrive.yaml) or a Config; None takes the
            checkpoint's.
        checkpoint_path: weights loaded by :meth:`initialize`: our ``.safetensors`` checkpoint, or the
            ``.ckpt`` of a NavSim training run of this agent.
        training: build the world model and its features for ``compute_loss`` (NavSim training).
        current_frame: index of the frame at t in NavSim's scenes.
    """

    def __init__(self, config: str | Config | None = None, checkpoint_path: str | None = None,
                 training: bool = False, current_frame: int = 3) -> None:
        super().__init__()
        self.requires_scene = False
        self.checkpoint_path = checkpoint_path
        self.config = self._load_config(config, checkpoint_path)
        self.settings = agent_settings(self.config, training and self.config.world_model.kind != "none",
                                       current_frame)
        self.module = None
        if training:
            from dynflowdrive.train.module import PlannerModule

            self.module = PlannerModule(self.config)
            self.planner: Planner = self.module.planner
        elif checkpoint_path is not None and str(checkpoint_path).endswith(".safetensors"):
            from dynflowdrive.model.planner import empty_anchors

            num_future = self.config.data.num_future
            self.planner = Planner(self.config.model, num_future, empty_anchors(self.config.model, num_future))
        else:
            self.planner = build_planner(self.config.model, self.config.data.num_future)

    @staticmethod
    def _load_config(config: str | Config | None, checkpoint_path: str | None) -> Config:
        if isinstance(config, Config):
            return config
        if config is not None:
            return load_config(config)
        if checkpoint_path is None or not str(checkpoint_path).endswith(".safetensors"):
            raise ValueError("the agent needs a config, or a .safetensors checkpoint_path whose sidecar has it")
        from dynflowdrive.config import config_from_dict
        from dynflowdrive.train.checkpoint import read_checkpoint

        return config_from_dict(read_checkpoint(checkpoint_path)[1]["config"])

    def name(self) -> str:
        """The agent's name (NavSim names its result files after it)."""
        return "DynFlowDriveAgent"

    def initialize(self) -> None:
        """Load the checkpoint's weights (NavSim calls this once per worker before planning)."""
        if self.checkpoint_path is None:
            return
        path = Path(self.checkpoint_path)
        if path.suffix == ".safetensors":
            from dynflowdrive.train.checkpoint import read_checkpoint

            self.planner.load_state_dict(read_checkpoint(path)[0], strict=True)
            return
        state = torch.load(path, map_location="cpu", weights_only=True)["state_dict"]  # NavSim's Lightning .ckpt
        state = {key.removeprefix("agent."): value for key, value in state.items()}
        own = self.state_dict()
        missing = sorted(set(own) - set(state))
        if missing:
            raise ValueError(f"{path}: not a checkpoint of this agent; missing {missing[:3]}")
        self.load_state_dict({key: state[key] for key in own}, strict=True)

    def get_sensor_config(self):
        """NavSim's SensorConfig: the rig's cameras at t (and t - 0.5 s, t + delta), the LiDAR at t."""
        if NAVSIM_IMPORT_ERROR is not None:
            raise missing_navsim()
        now = self.settings.current_frame
        frames = [now - 1, now] if self.settings.history else [now]
        if self.settings.delta:
            frames.append(now + self.settings.delta)
        cameras = {name: frames if name in self.settings.cameras else False for name in ALL_CAMERAS}
        return SensorConfig(**cameras, lidar_pc=[now] if self.settings.lidar_size else False)

    def get_feature_builders(self) -> list:
        """One builder: :func:`features_from_agent_input`."""
        if NAVSIM_IMPORT_ERROR is not None:
            raise missing_navsim()
        return [DynFlowDriveFeatureBuilder(self.settings)]

    def get_target_builders(self) -> list:
        """One builder: :func:`targets_from_scene`."""
        if NAVSIM_IMPORT_ERROR is not None:
            raise missing_navsim()
        return [DynFlowDriveTargetBuilder(self.settings)]

    def forward(self, features: dict[str, Tensor]) -> dict[str, Tensor]:
        """The plan of batched features: "trajectory" (B, 8, 3), and the planner's outputs for the loss.

        Returns:
            trajectory (B, 8, 3) on the features' device; trajectories (B, N, 8, 3), scores (B, N),
            all_trajectories (B, Nm, N, 8, 3), all_scores (B, Nm, N), scene (B, Ns, D).
        """
        model = self.config.model
        device = next(self.planner.parameters()).device
        inputs = {key: value.to(device) for key, value in features.items()}
        output = self.planner(inputs["images"], inputs["intrinsics"], inputs["extrinsics"], inputs["command"],
                              ego_status=inputs["ego_status"] if model.ego_status else None,
                              prev_images=inputs.get("prev_images"), lidar_bev=inputs.get("lidar_bev"))
        return {"trajectory": output.best_trajectory.to(features["images"].device),
                "trajectories": output.trajectories, "scores": output.scores,
                "all_trajectories": output.all_trajectories, "all_scores": output.all_scores, "scene": output.scene}

    def compute_loss(self, features: dict[str, Tensor], targets: dict[str, Tensor],
                     predictions: dict[str, Tensor]) -> Tensor:
        """Our training loss (``train/module.py``, world model included) of a batch and its predictions."""
        if self.module is None:
            raise ValueError("the agent was built with training=False: it has no loss")
        output = PlannerOutput(predictions["trajectories"], predictions["scores"], predictions["all_trajectories"],
                               predictions["all_scores"], predictions["scene"])
        return self.module._losses(batch_from_features(features, targets), output)[1]["loss"]

    def get_optimizers(self) -> torch.optim.Optimizer:
        """AdamW at train.lr and train.weight_decay (configs/navsim*.yaml: 1e-4 and 0, i.e. Adam 1e-4); not fused,
        since the devkit's trainer may clip gradients under mixed precision, which refuses a fused optimiser."""
        return adamw(self.parameters(), self.config.train.lr, self.config.train.weight_decay, fused=False)


if NAVSIM_IMPORT_ERROR is None:

    class DynFlowDriveFeatureBuilder(AbstractFeatureBuilder):
        """NavSim feature builder: :func:`features_from_agent_input`."""

        def __init__(self, settings: AgentSettings) -> None:
            self.settings = settings

        def get_unique_name(self) -> str:
            """The cache key of these features."""
            return "dynflowdrive_feature"

        def compute_features(self, agent_input) -> dict[str, Tensor]:
            """The features of one AgentInput."""
            return features_from_agent_input(agent_input, self.settings)

    class DynFlowDriveTargetBuilder(AbstractTargetBuilder):
        """NavSim target builder: :func:`targets_from_scene`."""

        def __init__(self, settings: AgentSettings) -> None:
            self.settings = settings

        def get_unique_name(self) -> str:
            """The cache key of these targets."""
            return "dynflowdrive_target"

        def compute_targets(self, scene) -> dict[str, Tensor]:
            """The targets of one Scene."""
            return targets_from_scene(scene, self.settings)

    class DynFlowDriveAgent(AgentCore, AbstractAgent):
        """The NavSim agent (see :class:`AgentCore` for the arguments)."""

else:

    class _Missing:
        """Stands in for a navsim-based class when the devkit is not installed."""

        def __init__(self, *args, **kwargs) -> None:
            raise missing_navsim()

    class DynFlowDriveFeatureBuilder(_Missing):
        """Needs navsim."""

    class DynFlowDriveTargetBuilder(_Missing):
        """Needs navsim."""

    class DynFlowDriveAgent(_Missing):
        """Needs navsim."""
