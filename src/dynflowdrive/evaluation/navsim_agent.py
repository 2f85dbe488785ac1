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
  renders (``data.synthetic.lidar.bev_histogram``: +-32 m, points above 0.2 m, counts clipped at 5);
- ego status (vx, vy, ax, ay, yaw rate), the yaw rate from the last two ego poses (0 with one frame);
- the command: NavSim's one-hot [left, straight, right, unknown] mapped to ours, unknown as straight
  (the index order follows NavSim's documentation; it is not checked against NavSim's code).
Targets from the Scene: the 8 future poses; with a world model also ``next_images``, the cameras
``data.delta`` frames (0.5 s each) ahead, which the sensor config then asks NavSim to load.

Feature dict (one sample; NavSim adds the batch dimension B): images (V, 3, H, W) uint8, intrinsics
(V, 3, 3), extrinsics (V, 4, 4), ego_status (5,), command () int64, lidar_bev (1, S, S) and prev_images
(V, 3, H, W) when the model reads them. Targets: trajectory (8, 3), trajectory_mask (8,), and with a
world model next_images (V, 3, H, W) and next_valid (). Poses (x, y, yaw) in the rear-axle frame at t.

On real NavSim data (``DynFlowDriveAgent``; ``AgentCore(real_data=True)``) the config names what was made for it:
``model.backbone_weights`` a local ImageNet state dict and, where the world model trains, ``world_model.vae_path`` a
pretrained AutoencoderKL, unless ``allow_untrained=true`` says that random weights are meant
(``data.sources.check_pretrained``); and neither the VAE nor the k-means anchors may be the synthetic world's (a
``dynflowdrive pretrain-vae`` folder, a ``dynflowdrive anchors`` file made from a generated dataset), which the
``experiment=navsim*`` configs point at (:func:`check_real_navsim`).

Weights: our ``.safetensors`` checkpoint is read as every checkpoint of the package is (no pickle). A NavSim
training run's Lightning ``.ckpt`` is a pickle; it is read with ``torch.load(weights_only=True)``, PyTorch's
restricted unpickler, which builds only tensors and plain containers (dict, list, tuple, str, numbers) and refuses
any other object without running it (one line naming the file); of what it holds only ``state_dict``'s
``agent.*`` tensors are kept (``model.backbone.read_state_dict``).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from dynflowdrive.compose import compose_config
from dynflowdrive.config import Config
from dynflowdrive.data.navsim import (
    ALL_CAMERAS,
    AgentSettings,
    agent_settings,
    batch_from_features,
    features_from_agent_input,
    targets_from_scene,
)
from dynflowdrive.data.sources import check_pretrained, uses_vae
from dynflowdrive.errors import CheckpointError, UserError
from dynflowdrive.model.planner import Planner, PlannerOutput, build_planner
from dynflowdrive.train.schedule import adamw

try:  # the devkit is optional: github.com/autonomousvision/navsim, installed from source
    from navsim.agents.abstract_agent import AbstractAgent
    from navsim.common.dataclasses import SensorConfig
    from navsim.planning.training.abstract_feature_target_builder import AbstractFeatureBuilder, AbstractTargetBuilder
except ImportError as _error:
    NAVSIM_IMPORT_ERROR: ImportError | None = _error
else:
    NAVSIM_IMPORT_ERROR = None


def missing_navsim() -> ModuleNotFoundError:
    """The error raised when a navsim class is used without the devkit."""
    return ModuleNotFoundError(f"DynFlowDriveAgent needs the NavSim devkit (package 'navsim', installed from "
                               f"https://github.com/autonomousvision/navsim), which failed to import: "
                               f"{NAVSIM_IMPORT_ERROR}")


# ---------------------------------------------------------------------------------------- real data
def check_real_navsim(config: Config, training: bool) -> None:
    """Refuse a config for real NavSim data that starts from random weights or reads the synthetic world's VAE or
    anchors (the ``experiment=navsim*`` configs point at both).

    Args:
        config: the agent's config.
        training: the agent trains (the world model, and so its VAE, is built only then).
    Raises:
        ConfigError: one line naming the field and what to give instead.
    """
    from dynflowdrive.config import ConfigError
    from dynflowdrive.io.files import read_json
    from dynflowdrive.model.anchors import load_anchors
    from dynflowdrive.train.pretrain_vae import METRICS_NAME

    check_pretrained(config, "real NavSim data", world_model=training)
    vae = Path(config.world_model.vae_path)
    if training and uses_vae(config) and config.world_model.vae_path and (vae / METRICS_NAME).is_file():
        raise ConfigError(f"world_model.vae_path {vae}: a VAE that `dynflowdrive pretrain-vae` trained on the "
                          f"synthetic world ({read_json(vae / METRICS_NAME).get('data', '?')}); on real NavSim data "
                          "name a pretrained AutoencoderKL (e.g. an SD VAE)")
    anchors = Path(config.model.anchors_path)
    metadata = load_anchors(anchors)[1] if config.model.anchors == "kmeans" and anchors.is_file() else {}
    if metadata.get("source") == "synthetic":
        raise ConfigError(f"model.anchors_path {anchors}: k-means anchors of the synthetic world "
                          f"({metadata.get('data', '?')}); on real NavSim data cluster NavSim's own train "
                          "trajectories (dynflowdrive.model.anchors.compute_anchors, save_anchors) or set "
                          "model.anchors=learned")


# ---------------------------------------------------------------------------------------- the agent
class AgentCore(nn.Module):
    """Everything of the NavSim agent that needs no navsim import; ``DynFlowDriveAgent`` adds the base class.

    Args:
        config: a YAML file merged over the package's groups, the words of a command line
            (``"experiment=navsim_dynflowdrive"``), or a Config; None takes the checkpoint's. With a
            ``.safetensors`` checkpoint the agent plans under the config of its sidecar, and a given config that
            differs from it is refused (one line naming the fields).
        checkpoint_path: weights loaded by :meth:`initialize`: our ``.safetensors`` checkpoint, or the
            ``.ckpt`` of a NavSim training run of this agent.
        training: build the world model and its features for ``compute_loss`` (NavSim training).
        current_frame: index of the frame at t in NavSim's scenes.
        real_data: the agent plans on real NavSim data (``DynFlowDriveAgent``): the config is checked by
            :func:`check_real_navsim`.
    """

    def __init__(self, config: str | Config | None = None, checkpoint_path: str | None = None,
                 training: bool = False, current_frame: int = 3, real_data: bool = False) -> None:
        super().__init__()
        self.requires_scene = False
        self.checkpoint_path = checkpoint_path
        self.config = self._bound_files(self._load_config(config, checkpoint_path), checkpoint_path, training,
                                        real_data)
        if real_data:
            check_real_navsim(self.config, training)
        self.settings = agent_settings(self.config, training and self.config.world_model.kind != "none",
                                       current_frame)
        self.module = None
        for switch, head, epochs in (("refine", "the refine head", "refine_epochs"),
                                     ("pdm_head", "the PDM head", "pdm_epochs")):
            if training and getattr(self.config.model, switch):
                raise UserError(f"model.{switch}: {head} is fitted by `dynflowdrive train` after its steps "
                                f"(train.{epochs}), which the NavSim devkit's trainer does not run; train with "
                                f"model.{switch}: false here")
        if training:
            from dynflowdrive.train.module import PlannerModule

            self.module = PlannerModule(self.config)
            self.planner: Planner = self.module.planner
        elif checkpoint_path is not None and str(checkpoint_path).endswith(".safetensors"):
            from dynflowdrive.model.planner import empty_anchors

            num_future = self.config.data.num_future
            self.planner = Planner(self.config.model, num_future, empty_anchors(self.config.model, num_future))
        else:
            self.planner = build_planner(self.config.model, self.config.data.num_future, self.config.selection)

    @staticmethod
    def _load_config(config: str | Config | None, checkpoint_path: str | None) -> Config:
        """The agent's config: the sidecar's of a ``.safetensors`` checkpoint, which a given ``config`` must equal
        (but for :data:`~dynflowdrive.train.bound_files.UNBOUND_FIELDS`); else ``config``."""
        given = config
        if config is not None and not isinstance(config, Config):  # a YAML file of one's own, or command words
            words = str(config).split()
            given = compose_config(words) if all("=" in word for word in words) and not Path(str(config)).is_file() \
                else compose_config(config_file=config)
        if checkpoint_path is None or not str(checkpoint_path).endswith(".safetensors"):
            if given is None:
                raise UserError("the agent needs a config, or a .safetensors checkpoint_path whose sidecar has it")
            return given
        from dynflowdrive.train.bound_files import config_differences
        from dynflowdrive.train.checkpoint import checkpoint_config, checkpoint_paths

        stored = checkpoint_config(checkpoint_path)
        differences = [] if given is None else config_differences(stored, given)
        if differences:
            raise CheckpointError(f"{checkpoint_paths(checkpoint_path)[1]}: the checkpoint was trained under another "
                                  f"config than the agent's (differs in {', '.join(differences[:6])}); give "
                                  "config=None to take the checkpoint's")
        return stored

    @staticmethod
    def _bound_files(config: Config, checkpoint_path: str | None, training: bool, real_data: bool) -> Config:
        """With one of our ``.safetensors`` checkpoints, ``config`` naming the files the agent reads as its sidecar
        binds them (``train/bound_files.py``), checked, never from the working directory: training builds the
        planner and its world model from every file the run read (VAE, anchors, prior MLP, trunk, backbone
        weights); on real data :func:`check_real_navsim` reads the anchors' record (where the file still is)."""
        if checkpoint_path is None or not str(checkpoint_path).endswith(".safetensors"):
            return config
        from dynflowdrive.train.bound_files import FIELDS, bound_config
        from dynflowdrive.train.checkpoint import checkpoint_paths, checkpoint_record

        roles = tuple(FIELDS) if training else ("anchors",) if real_data else ()
        return bound_config(checkpoint_record(checkpoint_path), config, checkpoint_paths(checkpoint_path)[1], roles,
                            missing_ok=not training)

    def name(self) -> str:
        """The agent's name (NavSim names its result files after it)."""
        return "DynFlowDriveAgent"

    def initialize(self) -> None:
        """Load the checkpoint's weights (NavSim calls this once per worker before planning)."""
        if self.checkpoint_path is None:
            return
        from dynflowdrive.train.checkpoint import load_weights, read_checkpoint

        path = Path(self.checkpoint_path)
        if path.suffix == ".safetensors":
            load_weights(self.planner, read_checkpoint(path)[0], path, "the agent's config (its sidecar's)")
            return
        from dynflowdrive.model.backbone import read_state_dict

        state = read_state_dict(path)  # NavSim's Lightning .ckpt: torch.load(weights_only=True), its "state_dict"
        state = {key.removeprefix("agent."): value for key, value in state.items()}
        own = self.state_dict()
        missing = sorted(set(own) - set(state))
        if missing:
            raise CheckpointError(f"{path}: not a checkpoint of this agent; missing {len(missing)} tensors "
                                  f"({', '.join(missing[:3])}, ...)")
        load_weights(self, {key: state[key] for key in own}, path, "the agent's config")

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
            all_trajectories (B, Nm, N, 8, 3), all_scores (B, Nm, N), scene (B, Ns, D). With ``model.refine``
            the trajectory is the chosen mode refined.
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
        """The NavSim agent on real NavSim data (see :class:`AgentCore` for the arguments)."""

        def __init__(self, config: str | Config | None = None, checkpoint_path: str | None = None,
                     training: bool = False, current_frame: int = 3) -> None:
            super().__init__(config, checkpoint_path, training, current_frame, real_data=True)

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
