"""The planner: images -> scene queries -> multi-mode trajectories and scores (docs/design.md sections 3.1-3.2).

Inference reads only the current images (with ``model.history`` also those one key frame earlier), their
calibration, the command, (in the ◇ variant) the ego status and (with ``model.lidar``) the LiDAR raster:
:meth:`Planner.forward` takes exactly those tensors, so ``next_images`` and every other future quantity
cannot reach it. The output picks the command's N modes; training also reads every command's.

Dimensions: B batch, V views, Nm commands, N modes, T waypoints, Ns scene queries, D width, E ego status.
Trajectories are (x, y, yaw) in the ego frame at t (x forward, y left), metres and radians.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from dynflowdrive.config import ModelConfig, SelectionConfig
from dynflowdrive.data.sample import Batch
from dynflowdrive.errors import UserError
from dynflowdrive.model.anchors import anchor_tensor
from dynflowdrive.model.route_head import RouteHead
from dynflowdrive.model.scene_encoder import SceneEncoder
from dynflowdrive.model.trajectory_decoder import NUM_COMMANDS, PdmHead, RefineHead, TrajectoryDecoder, select_command


@dataclass
class PlannerOutput:
    """What the planner produces for a batch.

    Attributes:
        trajectories: (B, N, T, 3) the command's modes.
        scores: (B, N) their score logits.
        all_trajectories: (B, Nm, N, T, 3) every command's modes.
        all_scores: (B, Nm, N).
        scene: (B, Ns, D) scene queries, the latent the world models read.
        route: (B, P, 2) the route ahead the planner predicted and read (``model.route_input``), else None.
        refined: (B, T, 3) the chosen mode after the second stage (``model.refine``), else None.
        refine_inputs: what that stage read (``RefineHead.inputs``: features (B, D + 3T), base poses (B, T, 3)).
        chosen: (B,) the mode the PDM head or the world model chose (``model.pdm_head``,
            ``selection.at_inference: world_model``), else None: the highest-scoring one.
        pdm_inputs: (B, N, D + 3T) what the PDM head read of every mode (``PdmHead.inputs``), else None.
        world_safety: (B, N) Safe_n of every mode by the BEV world model, when it chose the mode, else None.
    """

    trajectories: Tensor
    scores: Tensor
    all_trajectories: Tensor
    all_scores: Tensor
    scene: Tensor
    route: Tensor | None = None
    refined: Tensor | None = None
    refine_inputs: tuple[Tensor, Tensor] | None = None
    chosen: Tensor | None = None
    pdm_inputs: Tensor | None = None
    world_safety: Tensor | None = None

    @property
    def best_mode(self) -> Tensor:
        """(B,) index of the planned mode of the command: the highest-scoring one, or the PDM head's choice."""
        return self.scores.argmax(dim=1) if self.chosen is None else self.chosen

    @property
    def best_trajectory(self) -> Tensor:
        """(B, T, 3) the planned trajectory: the command's planned mode (refined with ``model.refine``)."""
        if self.refined is not None:
            return self.refined
        return self.trajectories[torch.arange(len(self.scores), device=self.scores.device), self.best_mode]


class Planner(nn.Module):
    """Scene encoder + multi-modal trajectory decoder."""

    def __init__(self, config: ModelConfig, num_future: int, anchors: Tensor | None = None,
                 selection: SelectionConfig | None = None) -> None:
        """Build the planner.

        Args:
            config: the model section.
            num_future: T waypoints (data.num_future).
            anchors: (Nm, N, T, 3) fixed k-means anchors, or None for learned ones.
            selection: the selection section, read for how the plan is chosen at inference (default: the score
                head's choice).
        """
        super().__init__()
        self.config = config
        self.num_future = num_future
        self.encoder = SceneEncoder(config)
        self.decoder = TrajectoryDecoder(config, num_future, anchors)
        self.route_head = None  # with model.route_input: the route ahead, read by the decoder beside the ego status
        if config.route_input:
            self.route_head = RouteHead(config.width, config.route_input, scale=config.trajectory_scale)
        # built last, so that every other part starts as without it
        self.refine_head = RefineHead(config.width, num_future, config.trajectory_scale) if config.refine else None
        self.pdm_head = None
        if config.pdm_head:
            self.pdm_head = PdmHead(config.width, num_future, config.trajectory_scale, config.pdm_weight,
                                    config.pdm_target, config.pdm_reads, bool(config.route_input), config.heads,
                                    config.pdm_tracked)
        self.bev_world = None
        if config.bev_world:
            from dynflowdrive.data.bev import BevSpec
            from dynflowdrive.model.bev_world_model import BevWorldModel

            self.bev_world = BevWorldModel(config.width, config.scene_queries, BevSpec(), config.bev_pool,
                                           flow_steps=config.bev_flow_steps)
        selection = selection or SelectionConfig()
        self.world_at_inference = selection.at_inference == "world_model"
        self.safe_weight = selection.safe_weight

    def forward(self, images: Tensor, intrinsics: Tensor, extrinsics: Tensor, command: Tensor,
                ego_status: Tensor | None = None, prev_images: Tensor | None = None,
                lidar_bev: Tensor | None = None, trunk_features: Tensor | None = None) -> PlannerOutput:
        """Plan from the current frame.

        Args:
            images: (B, V, 3, H, W) uint8 cameras at t.
            intrinsics: (B, V, 3, 3) pixels.
            extrinsics: (B, V, 4, 4) camera-to-ego.
            command: (B,) int64, 0 right, 1 left, 2 straight.
            ego_status: (B, E), given exactly when model.ego_status is true.
            prev_images: (B, V, 3, H, W) uint8 cameras one key frame before t, exactly when model.history.
            lidar_bev: (B, C, Hb, Wb) LiDAR raster at t, exactly when model.lidar.
            trunk_features: (B, V, D, h, w) the frozen trunk's features of ``images`` (``model.trunk``'s cache),
                or None to compute them from the images.
        Returns:
            The command's and every command's trajectories and scores.
        """
        if command.shape != images.shape[:1]:
            raise ValueError(f"command must be (B,) with B={images.shape[0]}, got {tuple(command.shape)}")
        scene = self.encoder(images, intrinsics, extrinsics, prev_images, lidar_bev, trunk_features)  # (B, Ns, D)
        route = None
        if self.route_head is not None and ego_status is not None:
            route = self.route_head(scene, command)  # (B, P, 2) metres
            ego_status = torch.cat([ego_status, route.flatten(1) / self.config.trajectory_scale], dim=1)
        all_trajectories, all_scores, queries = self.decoder(scene, ego_status)  # (B, Nm, N, T, 3), (B, Nm, N), ...
        trajectories, scores = select_command(all_trajectories, command), select_command(all_scores, command)
        refined = refine_inputs = chosen = pdm_inputs = None
        if self.pdm_head is not None or self.refine_head is not None:
            command_queries = select_command(queries, command)  # (B, N, D)
        head_route = route if self.pdm_head is not None and self.pdm_head.route else None
        status = None if ego_status is None else ego_status[:, :self.config.ego_status_dim]  # without the route
        if self.pdm_head is not None:
            tracked = self._tracked(trajectories, status)
            pdm_inputs = self.pdm_head.inputs(command_queries, trajectories, head_route, tracked)
            chosen = self.pdm_head.choose(scores, pdm_inputs, scene)
        world_safety = None
        if self.bev_world is not None and self.world_at_inference and not self.training:  # at inference only
            world_safety = self.bev_world.rate(scene, trajectories, status)["safe"]  # (B, N)
            chosen = (torch.log_softmax(scores.float(), dim=1) - self.safe_weight * world_safety).argmax(dim=1)
        if self.refine_head is not None:
            mode = scores.argmax(dim=1) if chosen is None else chosen
            refine_inputs = self.refine_head.inputs(command_queries, trajectories, mode)
            refined = self.refine_head.refine(*refine_inputs)
            if self.config.refine_guard:
                refined = self._guarded(refined, command_queries, trajectories, mode, head_route, scene, status)
        return PlannerOutput(
            trajectories=trajectories,
            scores=scores,
            all_trajectories=all_trajectories,
            all_scores=all_scores,
            scene=scene,
            route=route,
            refined=refined,
            refine_inputs=refine_inputs,
            chosen=chosen,
            pdm_inputs=pdm_inputs,
            world_safety=world_safety,
        )

    def _tracked(self, trajectories: Tensor, status: Tensor | None) -> Tensor | None:
        """``model.pdm_tracked``: (B, N, T, 3) where the ego would drive each of trajectories (B, N, T, 3) from its
        status (B, E); else None."""
        if not self.config.pdm_tracked:
            return None
        from dynflowdrive.model.bev_world_model import tracked_poses

        return tracked_poses(trajectories, status, trajectories.shape[-2])

    def _guarded(self, refined: Tensor, queries: Tensor, trajectories: Tensor, mode: Tensor, route: Tensor | None,
                 scene: Tensor, status: Tensor | None) -> Tensor:
        """``model.refine_guard``: the refined poses (B, T, 3) where the PDM head rates them at least as safe as
        the chosen mode's (B,) own poses, else those poses; queries (B, N, D), trajectories (B, N, T, 3)."""
        rows = torch.arange(len(mode), device=mode.device)
        pair = torch.stack([trajectories[rows, mode], refined], dim=1)  # (B, 2, T, 3): the mode, then refined
        pair_queries = queries[rows, mode][:, None].expand(-1, 2, -1)
        features = self.pdm_head.inputs(pair_queries, pair, route, self._tracked(pair, status))
        safety = self.pdm_head.safety(self.pdm_head.logits(features, scene))
        keep = safety[:, 1] >= safety[:, 0]  # (B,)
        return torch.where(keep[:, None, None], refined, pair[:, 0])

    def forward_batch(self, batch: Batch) -> PlannerOutput:
        """:meth:`forward` on the inputs of a Batch; ego status, past frames, LiDAR only when the model uses them,
        and the trunk's features from the encoder's cache when it holds every sample of the batch."""
        ego_status = batch.ego_status if self.config.ego_status else None
        trunk_features = self.encoder.cached_trunk([meta.get("token", "") for meta in batch.meta])
        if trunk_features is not None:
            trunk_features = trunk_features.to(batch.images.device, non_blocking=True)
        prev_images = _input(batch, "prev_images", self.config.history, "model.history",
                             "load the data with data.history: true")
        lidar_bev = _input(batch, "lidar_bev", self.config.lidar, "model.lidar",
                           "use data generated with world.lidar: true")
        return self(batch.images, batch.intrinsics, batch.extrinsics, batch.command, ego_status, prev_images,
                    lidar_bev, trunk_features)

    def plan(self, batch: Batch) -> Tensor:
        """The planned trajectories (B, T, 3) of a Batch on the planner's device (``evaluate.PlannerFn``)."""
        device = next(self.parameters()).device
        return self.forward_batch(batch.to(device)).best_trajectory


def _input(batch: Batch, name: str, used: bool, switch: str, remedy: str) -> Tensor | None:
    """The optional Batch field ``name`` when the planner reads it (``used``), with a clear error if it is absent."""
    if not used:
        return None
    value = getattr(batch, name)
    if value is None:
        raise UserError(f"this planner reads {name} ({switch}) but the batch has none: {remedy}")
    return value


def build_planner(config: ModelConfig, num_future: int, selection: SelectionConfig | None = None) -> Planner:
    """A freshly initialised planner; with ``anchors: kmeans`` the anchors are read from ``anchors_path``."""
    anchors = None
    if config.anchors == "kmeans":
        anchors = anchor_tensor(config.anchors_path, config.num_modes, num_future)
    planner = Planner(config, num_future, anchors, selection)
    if config.ego_prior_mlp:
        load_prior_mlp(planner.decoder.prior_mlp, config.ego_prior_mlp)
    return planner


def load_prior_mlp(target: nn.Module, path: str | Path) -> None:
    """Copy the ego-status MLP of ``path`` (``model.ego_prior_mlp``) into the decoder's frozen ``prior_mlp``."""
    from dynflowdrive.model.ego_mlp import load_ego_mlp

    source = load_ego_mlp(path)
    wanted = (target.status_dim, target.num_future, target.hidden)
    if (source.status_dim, source.num_future, source.hidden) != wanted:
        raise UserError(f"model.ego_prior_mlp: {path} maps {source.status_dim} ego-status values to "
                        f"{source.num_future} poses through {source.hidden} units; the planner's prior needs "
                        f"{wanted[0]}, {wanted[1]} and {wanted[2]} (`dynflowdrive train-ego-mlp`, recipe tuned)")
    target.load_state_dict(source.state_dict())


def empty_anchors(config: ModelConfig, num_future: int) -> Tensor | None:
    """Placeholder anchors of the right shape (their values come from a checkpoint), or None if learned."""
    if config.anchors == "learned":
        return None
    return torch.zeros(NUM_COMMANDS, config.num_modes, num_future, 3)


