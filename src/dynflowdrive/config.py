"""Typed configs: frozen dataclasses with defaults in code, YAML files hold only what differs.

YAML is read with a safe loader that refuses a key written twice in one mapping (:class:`UniqueKeyLoader`;
YAML itself keeps the last and drops the first in silence) and mapped field by field onto the dataclasses.
Unknown keys, wrong types and out-of-range values raise :class:`ConfigError` naming the file and the dotted
field, e.g. ``my.yaml: world.image_height must be >= 16, got 8``, or the command-line word that brought the
value: ``override train.lr=abc: train.lr must be a number, got 'abc'``. A config cannot run code. The YAML
groups shipped in ``dynflowdrive/configs`` are composed onto these dataclasses by :mod:`dynflowdrive.compose`.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from dynflowdrive.errors import UserError

# the option lists other modules check against: one definition each, here (world_model.kind: model/world_models.py)
Solver = Literal["euler", "midpoint", "rk4", "dopri5"]  # all but euler through torchdiffeq
Criterion = Literal["none", "l2", "l2_rec", "l2_rec_stability"]
SOLVERS: tuple[str, ...] = typing.get_args(Solver)
CRITERIA: tuple[str, ...] = typing.get_args(Criterion)


class ConfigError(UserError):
    """A config value is missing, unknown, of the wrong type or out of range."""


def _check(ok: bool, name: str, message: str) -> None:
    """Raise a ConfigError for field ``name`` unless ``ok``; the loader prefixes the section and file."""
    if not ok:
        raise ConfigError(f"{name} {message}")


def _at_least(value: float, low: float, name: str) -> None:
    _check(value >= low, name, f"must be >= {low}, got {value}")


def _between(value: float, low: float, high: float, name: str) -> None:
    _check(low <= value <= high, name, f"must be in [{low}, {high}], got {value}")


@dataclass(frozen=True)
class WorldConfig:
    """The procedural driving world (`dynflowdrive generate`)."""

    train_scenes: int = 100
    val_scenes: int = 20
    test_scenes: int = 0  # a held-out split for final tables (configs/world/synthetic.yaml sets 20); 0 writes none
    scene_seconds: float = 20.0  # key frames are kept over this span; the log runs on for the futures
    future_seconds: float = 4.0  # extra log after the last key frame (8 waypoints for the NavSim setting)
    sim_hz: int = 10
    keyframe_hz: int = 2
    image_height: int = 64
    image_width: int = 112
    supersample: int = 2  # render at supersample x the size, then average down (anti-aliasing)
    cameras: Literal["nuscenes", "front3", "front", "ring"] = "nuscenes"
    num_cameras: int = 6  # for cameras: ring (evenly spaced in yaw, any count)
    lanes_per_direction: tuple[int, ...] = (1, 2)
    vehicle_density: float = 0.6  # vehicles per 30 m of lane, roughly
    pedestrians_per_crosswalk: float = 1.0
    parked_car_probability: float = 0.35  # per road, whether it has parked cars on its shoulders
    lidar: bool = False  # NavSim-style LiDAR BEV raster
    lidar_bev_size: int = 128  # cells per side over +-32 m
    max_agents: int = 96  # road users kept per frame (nearest first)
    workers: int = 2  # processes that generate scenes in parallel

    def __post_init__(self) -> None:
        _at_least(self.train_scenes, 0, "train_scenes")
        _at_least(self.val_scenes, 0, "val_scenes")
        _at_least(self.test_scenes, 0, "test_scenes")
        _between(self.scene_seconds, 1.0, 3600.0, "scene_seconds")
        _between(self.future_seconds, 0.0, 60.0, "future_seconds")
        _at_least(self.keyframe_hz, 1, "keyframe_hz")
        _at_least(self.sim_hz, 1, "sim_hz")
        _check(self.sim_hz % self.keyframe_hz == 0, "sim_hz", f"must be a multiple of keyframe_hz, got {self.sim_hz}")
        _at_least(self.image_height, 16, "image_height")
        _at_least(self.image_width, 16, "image_width")
        _between(self.supersample, 1, 4, "supersample")
        _check(len(self.lanes_per_direction) > 0 and all(n in (1, 2) for n in self.lanes_per_direction),
               "lanes_per_direction", f"must list values in (1, 2), got {list(self.lanes_per_direction)}")
        _between(self.vehicle_density, 0.0, 5.0, "vehicle_density")
        _between(self.pedestrians_per_crosswalk, 0.0, 10.0, "pedestrians_per_crosswalk")
        _between(self.parked_car_probability, 0.0, 1.0, "parked_car_probability")
        _at_least(self.lidar_bev_size, 8, "lidar_bev_size")
        _between(self.num_cameras, 1, 12, "num_cameras")
        _at_least(self.max_agents, 1, "max_agents")
        _at_least(self.workers, 1, "workers")

    @property
    def keyframe_every(self) -> int:
        """Simulation steps between two key frames."""
        return self.sim_hz // self.keyframe_hz

    @property
    def num_keyframes(self) -> int:
        """Key frames kept per scene."""
        return int(round(self.scene_seconds * self.keyframe_hz))


@dataclass(frozen=True)
class DataConfig:
    """How canonical samples are composed from stored scenes."""

    path: str = "data/synthetic"  # where `generate` writes and training reads, relative to the working dir
    num_future: int = 6  # T waypoints at 0.5 s (6 = 3 s nuScenes, 8 = 4 s NavSim)
    delta: int = 3  # key frames between images and next_images (3 = 1.5 s as LAW/SSR pair them)
    max_agents: int = 48  # A, agents per sample (nearest first), padded with a mask
    route_points: int = 32  # P, points of the route centreline ahead, 2 m apart
    drivable_cells: int = 64  # side of the ego-centred drivable-area raster
    drivable_resolution: float = 1.0  # metres per raster cell
    workers: int = 2  # DataLoader worker processes
    history: bool = False  # samples carry prev_images, the cameras one key frame (0.5 s) earlier; a scene's
    # first key frame has none and is left out

    def __post_init__(self) -> None:
        _between(self.num_future, 1, 16, "num_future")
        _between(self.delta, 1, 10, "delta")
        _at_least(self.max_agents, 1, "max_agents")
        _at_least(self.route_points, 2, "route_points")
        _at_least(self.drivable_cells, 8, "drivable_cells")
        _check(self.drivable_resolution > 0, "drivable_resolution", f"must be > 0, got {self.drivable_resolution}")
        _at_least(self.workers, 0, "workers")


@dataclass(frozen=True)
class ModelConfig:
    """The planner: scene encoder and multi-mode trajectory decoder (docs/design.md section 3.1-3.2)."""

    backbone: Literal["small_cnn", "resnet18", "resnet34", "resnet50", "swin_t"] = "small_cnn"
    backbone_weights: str = "none"  # "none" or a local .pth / .safetensors state dict; never downloaded
    width: int = 128  # D
    scene_queries: int = 16  # Ns
    encoder_layers: int = 2  # scene queries <- views cross-attention layers
    decoder_layers: int = 2  # trajectory queries <- scene queries cross-attention layers
    heads: int = 4
    feedforward: int = 256  # hidden width of the attention layers' MLP
    dropout: float = 0.0
    num_modes: int = 6  # N per command
    anchors: Literal["learned", "kmeans"] = "learned"
    anchors_path: str = ""  # the `dynflowdrive anchors` file, required for anchors: kmeans
    trajectory_scale: float = 10.0  # metres per unit of the residual head's x, y (yaw is in radians)
    positional: Literal["sine", "rays"] = "sine"  # per-camera embedding + 2D sine, or ray directions
    max_views: int = 8  # rows of the per-camera embedding; V must not exceed it
    ego_status: bool = False  # the ◇ variant: ego status enters the trajectory queries
    ego_prior: bool = False  # with ego_status: every command's modes sit on a trajectory an MLP reads from the
    # ego status alone (as the ego-status MLP row does), so the queries learn only what the scene changes
    # with ego_prior: the weights of an ego-status MLP (`dynflowdrive train-ego-mlp`, its tuned recipe's width),
    # frozen; every command's prior is then that MLP's plan for the command plus the learned prior, which starts at
    # zero, so the planner starts as the MLP and its queries learn what the scene adds. "" learns the prior alone
    ego_prior_mlp: str = ""
    score_reads_trajectory: bool = False  # the score head also reads its mode's refined trajectory (detached)
    # > 0 (with ego_status): the planner predicts the route's first P points from its scene queries and the command
    # (model/route_head.py, trained by loss.route_weight) and reads them beside the ego status: the road ahead as
    # an explicit input, as a map-reading planner would
    route_input: int = 0
    # a second stage: a head reads the highest-scoring mode's query and poses and adds a residual to its poses;
    # the plan is the refined mode. It is fitted after the steps (train.refine_epochs) by the L1 of the plan, on
    # the frozen planner. The choice among the modes still decides which mode is refined
    refine: bool = False
    # a head that predicts the PDM score of each of the command's modes from its query and poses; the plan is the
    # mode with the largest log softmax(score) + pdm_weight * log(predicted PDMS) (refined with model.refine). It is
    # fitted after the steps (train.pdm_epochs), before the refine stage, on the frozen planner's train-split modes
    # scored by the PDM simulator, so it needs the synthetic world's scene logs (docs/design.md 3.2)
    pdm_head: bool = False
    # 8 and 16 were measured on val (results/README.md "A choice that reads the PDM score"); with model.refine
    # neither raised the refined plan's val PDMS
    pdm_weight: float = 8.0
    # what the PDM head learns of each mode (model/trajectory_decoder.PdmHead): pdms, its PDM score; best, which
    # mode the simulator rates best (one target); subscores, NC, DAC, TTC, EP and C (soft multi-target labels)
    pdm_target: Literal["pdms", "best", "subscores"] = "pdms"
    # what it reads: mode, each mode's query and poses (and, with route_input, their distance to the route);
    # scene, the same and a cross-attention from each mode to the scene queries
    pdm_reads: Literal["mode", "scene"] = "mode"
    # with ego_status: the PDM head also reads where the ego would drive each mode from its state at t (the PDM
    # score's LQR tracker and bicycle, model/bev_world_model.tracked_poses), where the simulator finds the danger
    pdm_tracked: bool = False
    # with refine and pdm_head: the refined poses are the plan only where the PDM head rates them at least as safe
    # as the chosen mode's own (subscores: predicted NC x DAC); elsewhere the plan is the chosen mode unrefined
    refine_guard: bool = False
    # a flow world model over the BEV world state (model/bev_world_model.py), fitted after the steps on the frozen
    # planner (train.bev_epochs); it rates the candidates at inference with selection.at_inference: world_model
    bev_world: bool = False
    bev_pool: int = 2  # BEV cells pooled per side (1 m cells: 2 m)
    bev_flow_steps: int = 5  # K Euler steps of its rollout
    ego_status_dim: int = 5  # E, see data.sample.EGO_STATUS_FIELDS
    history: bool = False  # the backbone also sees the change since prev_images (needs data.history: true)
    lidar: bool = False  # LiDAR BEV tokens beside the camera tokens (NavSim setting; data with world.lidar: true)
    lidar_channels: int = 1  # C of the lidar_bev raster
    # a planner checkpoint (its .safetensors) whose backbone and 1x1 projection the planner takes over frozen: its
    # features are then computed once per sample and read from a cache (model/trunk_store.py), so a step trains
    # only the attention and the heads; "" trains the trunk. The exported planner holds the trunk and reads images
    trunk: str = ""
    # with trunk: the folder where the features of each split stay, shared by every run with that trunk and data;
    # "" computes them in memory at the start of each run
    trunk_cache_dir: str = ""

    def __post_init__(self) -> None:
        _at_least(self.width, 8, "width")
        _check(self.width % 4 == 0, "width", f"must be a multiple of 4 (2D sine embedding), got {self.width}")
        _at_least(self.heads, 1, "heads")
        _check(self.width % self.heads == 0, "heads", f"must divide width={self.width}, got {self.heads}")
        _at_least(self.scene_queries, 1, "scene_queries")
        _at_least(self.encoder_layers, 1, "encoder_layers")
        _at_least(self.decoder_layers, 1, "decoder_layers")
        _at_least(self.feedforward, 1, "feedforward")
        _between(self.dropout, 0.0, 0.9, "dropout")
        _at_least(self.num_modes, 1, "num_modes")
        _check(self.anchors != "kmeans" or bool(self.anchors_path), "anchors_path",
               "must name the k-means anchor file when anchors is 'kmeans', got ''")
        _check(self.trajectory_scale > 0, "trajectory_scale", f"must be > 0, got {self.trajectory_scale}")
        _at_least(self.max_views, 1, "max_views")
        _at_least(self.ego_status_dim, 1, "ego_status_dim")
        _at_least(self.lidar_channels, 1, "lidar_channels")
        _check(self.ego_status or not self.ego_prior, "ego_prior", "needs ego_status: true (the prior reads it)")
        _check(self.ego_prior or not self.ego_prior_mlp, "ego_prior_mlp",
               f"needs ego_prior: true (the MLP's plan is the prior's start), got {self.ego_prior_mlp!r}")
        _at_least(self.route_input, 0, "route_input")
        _at_least(self.pdm_weight, 0.0, "pdm_weight")
        _check(not self.pdm_tracked or (self.pdm_head and self.ego_status), "pdm_tracked",
               "needs pdm_head: true and ego_status: true (the ego's state at t starts the tracker)")
        _at_least(self.bev_pool, 1, "bev_pool")
        _at_least(self.bev_flow_steps, 1, "bev_flow_steps")
        _check(not self.refine_guard or (self.refine and self.pdm_head), "refine_guard",
               "needs refine: true and pdm_head: true (the PDM head rates the refined poses)")
        _check(self.ego_status or not self.route_input, "route_input",
               "needs ego_status: true (the route is read beside it)")
        _check(bool(self.trunk) or not self.trunk_cache_dir, "trunk_cache_dir",
               f"needs model.trunk (the checkpoint whose features it keeps), got {self.trunk_cache_dir!r}")


@dataclass(frozen=True)
class LossConfig:
    """Weights of the training objective (docs/design.md section 4); the vanilla planner uses the first."""

    score_weight: float = 0.5  # lambda_score
    # what the score head learns: "winner", the cross-entropy against n* (the paper's eq. 14); "criterion",
    # each mode's selection criterion C_n (the ADE for the vanilla rule) regressed as -score, so that the
    # highest score is the mode with the least expected C_n rather than the one most often exactly n*
    score_target: Literal["winner", "criterion"] = "winner"
    # with score_target winner and a temperature > 0 the cross-entropy's target is soft: softmax(-(C_n - min C) / T)
    # over each sample's modes (C_n in the criterion's units, metres of ADE for the vanilla rule); 0 is the hard n*
    score_temperature: float = 0.0
    # > 0: a training-only head reads the pooled scene queries and the command and predicts the route ahead
    # (data.route_points, L1 in metres) with this weight, so that the scene queries carry the road's geometry;
    # the exported planner does not hold it (docs/design.md 4)
    route_weight: float = 0.0

    def __post_init__(self) -> None:
        _at_least(self.score_weight, 0.0, "score_weight")
        _at_least(self.score_temperature, 0.0, "score_temperature")
        _at_least(self.route_weight, 0.0, "route_weight")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation and the Lightning Trainer (`dynflowdrive train`)."""

    lr: float = 1e-4  # AdamW, as in the paper
    weight_decay: float = 0.01
    warmup_steps: int = 100  # linear warmup, then cosine decay to min_lr_ratio * lr
    min_lr_ratio: float = 0.01
    max_epochs: int = 12
    max_steps: int = -1  # -1: stop after max_epochs only
    batch_size: int = 8  # samples per optimiser step over all processes; each takes batch_size / world_size
    grad_clip: float = 35.0  # max L2 norm of the gradients; 0 turns clipping off
    precision: Literal["auto", "32-true", "bf16-mixed"] = "auto"  # auto: bf16-mixed on a GPU, else 32-true
    accelerator: Literal["auto", "cpu", "gpu"] = "auto"
    log_every: int = 10  # optimiser steps between two logged training points
    val_every: int = 1  # epochs between two validations
    resume_every: int = 100  # optimiser steps between writes of checkpoints/resume.safetensors (also at every
    # epoch end); 0: at epoch ends only
    devices: int = 1  # processes per node (GPUs, or CPU processes with accelerator: cpu)
    num_nodes: int = 1
    strategy: Literal["auto", "ddp", "ddp_find_unused_parameters_true"] = "auto"  # Lightning's; auto is DDP
    # when devices * num_nodes > 1
    # with model.refine: once the steps are done, the refine head (frozen until then) is fitted this many epochs
    # on the frozen planner's train split (train/refine_stage.py); 60 chosen on val (results/README.md)
    refine_epochs: int = 60
    # with model.pdm_head: its fit after the steps, on every pdm_stride-th train key frame (train/pdm_stage.py)
    pdm_epochs: int = 60
    pdm_stride: int = 2
    # with model.bev_world: its fit after the steps, on every bev_stride-th train key frame (train/bev_stage.py)
    bev_epochs: int = 30
    bev_stride: int = 2

    @property
    def world_size(self) -> int:
        """Training processes in all: devices x num_nodes."""
        return self.devices * self.num_nodes

    def __post_init__(self) -> None:
        _check(self.lr > 0, "lr", f"must be > 0, got {self.lr}")
        _at_least(self.weight_decay, 0.0, "weight_decay")
        _at_least(self.warmup_steps, 0, "warmup_steps")
        _between(self.min_lr_ratio, 0.0, 1.0, "min_lr_ratio")
        _at_least(self.max_epochs, 1, "max_epochs")
        _check(self.max_steps == -1 or self.max_steps >= 1, "max_steps", f"must be -1 or >= 1, got {self.max_steps}")
        _at_least(self.batch_size, 1, "batch_size")
        _at_least(self.grad_clip, 0.0, "grad_clip")
        _at_least(self.log_every, 1, "log_every")
        _at_least(self.val_every, 1, "val_every")
        _at_least(self.refine_epochs, 0, "refine_epochs")
        _at_least(self.pdm_epochs, 0, "pdm_epochs")
        _at_least(self.pdm_stride, 1, "pdm_stride")
        _at_least(self.bev_epochs, 0, "bev_epochs")
        _at_least(self.bev_stride, 1, "bev_stride")
        _at_least(self.resume_every, 0, "resume_every")
        _at_least(self.devices, 1, "devices")
        _at_least(self.num_nodes, 1, "num_nodes")
        _check(self.batch_size % self.world_size == 0, "batch_size", f"must be a multiple of devices x num_nodes = "
               f"{self.world_size} (it is the global batch), got {self.batch_size}")


@dataclass(frozen=True)
class VaeConfig:
    """The small AutoencoderKL of the synthetic default and its pretraining (`dynflowdrive pretrain-vae`)."""

    block_out_channels: tuple[int, ...] = (32, 64)  # one encoder block each; the latent is 2^(n-1) x smaller
    layers_per_block: int = 1
    latent_channels: int = 4
    norm_num_groups: int = 32  # must divide every entry of block_out_channels
    mid_block_attention: bool = False  # self-attention in the mid blocks; off it encodes about 1.5x faster on CPU
    steps: int = 300  # AdamW steps of pretraining (a few CPU minutes)
    batch_size: int = 6  # camera images per step
    lr: float = 1e-3
    kl_weight: float = 1e-3  # KL per latent element, relative to the per-pixel reconstruction MSE
    preview_images: int = 6  # originals vs reconstructions in the PNG

    def __post_init__(self) -> None:
        _check(len(self.block_out_channels) > 0 and all(c >= 1 for c in self.block_out_channels),
               "block_out_channels", f"must list positive channel counts, got {list(self.block_out_channels)}")
        _at_least(self.layers_per_block, 1, "layers_per_block")
        _at_least(self.latent_channels, 1, "latent_channels")
        _at_least(self.norm_num_groups, 1, "norm_num_groups")
        _check(all(c % self.norm_num_groups == 0 for c in self.block_out_channels), "norm_num_groups",
               f"must divide every block_out_channels entry {list(self.block_out_channels)}, "
               f"got {self.norm_num_groups}")
        _at_least(self.steps, 1, "steps")
        _at_least(self.batch_size, 1, "batch_size")
        _check(self.lr > 0, "lr", f"must be > 0, got {self.lr}")
        _at_least(self.kl_weight, 0.0, "kl_weight")
        _at_least(self.preview_images, 1, "preview_images")


@dataclass(frozen=True)
class WorldModelConfig:
    """World features and the latent world model, training only (docs/design.md sections 3.3-3.5)."""

    # none: the vanilla planner; else a name of model/world_models.py's WORLD_MODELS, which checks it and what the
    # rest of the config asks of that world model (model code: this module cannot import it)
    kind: str = "none"
    # vae: frozen-VAE latents read by the scene queries (the paper); grid: the frozen-VAE latent grid itself,
    # each view pooled to grid cells (no learned part, so it cannot collapse); scene: the planner's own queries
    features: Literal["vae", "grid", "scene"] = "vae"
    alpha: float = 0.1  # anchor noise a = (1 - alpha) z_t + alpha eps; a rollout from z_w(t) degrades as it grows
    num_steps: int = 5  # K integration steps
    target: Literal["displacement", "velocity"] = "displacement"  # (1-s)(z1-a) as in the paper, or z1-a
    rollout_start: Literal["current", "anchor"] = "current"  # z_w(t), as in the paper, or the noised anchor
    # the share of L_flow's samples drawn at flow time s = 0, where the rollout starts: on the straight path every
    # x_s with s > 0 already points at the target, so the field reads the trajectory only near s = 0
    # (docs/world_model.md); 0: s ~ U(0, 1) for every sample, the paper
    zero_time_share: float = 0.0
    solver: Solver = "euler"
    min_remaining: float = 0.01  # lower clip of 1 - s when the displacement output is turned into a velocity
    lambda_z: float = 1.0  # weight of the current latent in the condition tokens
    lambda_T: float = 1.0  # weight of the trajectory embedding in the condition tokens
    # the trajectory embedding also shifts and scales every flow block (added to the flow-time embedding, as a
    # class label in DiT), so that every token reads it; false: it is one condition token among Ns (eq. 8's Concat)
    trajectory_modulation: bool = False
    # the velocity field: a transformer over the latent tokens (the paper's eq. 9), or, for features grid, a
    # convolution over each camera's latent grid with the trajectory, the flow time and the camera as FiLM in
    # every layer (beyond the paper: every cell reads the trajectory at every layer; docs/world_model.md)
    field: Literal["transformer", "conv"] = "transformer"
    width: int = 128  # width of the world model's transformer (channels of the conv field)
    layers: int = 2
    heads: int = 4
    feedforward: int = 256
    trajectory_scale: float = 10.0  # metres per unit of x, y in the trajectory embedding
    rec_weight: float = 0.2  # lambda_rec of the loss (paper, nuScenes)
    flow_weight: float = 0.1  # lambda_flow of the loss (paper, nuScenes)
    # which trajectory conditions the L_rec and L_flow losses: every mode, averaged (mean, the paper's reading),
    # n* only (winner), the L2-closest mode only (closest), or the logged GT itself (gt: teacher-forced, the
    # logged future being the consequence of the executed trajectory); the selection always scores every mode
    loss_modes: Literal["mean", "winner", "closest", "gt"] = "mean"
    # the scene queries z_w(t+delta) is read with: those of t (current, the paper's reading) or the planner's
    # scene encoder on the next frame, without gradient (next: "the same procedure" on the frame at t+delta)
    target_queries: Literal["current", "next"] = "current"
    # counterfactual futures (synthetic world only): this many alternatives per key frame of a fixed kinematic
    # family, rendered at t+delta from the pose each reaches and cached as latents; each alternative's rollout is
    # trained toward its own future next to the GT's (data/synthetic/counterfactual.py); 0: logged futures only
    # (the paper)
    counterfactuals: int = 0
    # the flow's path and rollout start, per trajectory, from z_w(t) as the cameras would see it from the pose the
    # trajectory reaches at t + delta (features grid; model/ego_warp.py), so the field learns only what that
    # geometry misses; false: every trajectory starts from z_w(t) itself (the paper)
    ego_warp: bool = False
    # what the warp moves: the grid's cells (grid), the VAE latent at its cached resolution, pooled to the grid
    # afterwards (latent: keeps what moves within a cell), or the camera images at t, pixel by pixel, encoded by the
    # frozen VAE and read again (pixels: the latent of what the cameras would see, not a warp of the latent; one VAE
    # encoding per trajectory and camera; docs/world_model.md "A warp of the pixels")
    warp_source: Literal["grid", "latent", "pixels"] = "grid"
    # where the warp's rays end: on the flat world (ground: the ground plane, else at infinity) or there corrected
    # by an inverse depth that a linear head reads in each cell and learns with the flow (learned: meant for what
    # stands above the ground; at scale trunk it learns a near-constant offset, results/README.md)
    warp_depth: Literal["ground", "learned"] = "ground"
    warp_subpoints: int = 1  # the warp traces warp_subpoints^2 rays per cell and averages them (1: the centre)
    query_residual: bool = True  # vae features: z_w keeps the scene queries' residual stream (the paper's eq. 5)
    stop_gradient_target: bool = True  # z_w(t+delta) without gradient; otherwise the latent can collapse
    # true (Dyn-WM): L_rec and L_flow also train the planner through its scene queries and trajectories;
    # false (the paper's "MS only"): the world model reads them detached and only serves the selection of n*
    planner_gradient: bool = True
    vae_path: str = ""  # a local save_pretrained folder; "" builds the small VAE of the vae section, untrained
    latent_pool: int = 2  # average-pool the VAE latent by this factor before the MLP (fewer tokens)
    feature_layers: int = 1  # scene queries <- VAE latent cross-attention layers
    # learned (the paper): the world-feature MLP and cross-attention train with L_rec and L_flow, which they
    # can drive to 0 by ignoring the frame (z_w(t) = z_w(t+delta)); frozen: they keep their seeded initial
    # weights, a fixed projection of the frame that cannot learn to drop it
    feature_training: Literal["learned", "frozen"] = "learned"
    grid: tuple[int, int] = (2, 4)  # features grid: latent cells per view (rows, columns); V x rows x columns tokens
    cache_latents: bool = False  # keep VAE latents per sample token (the VAE is frozen)
    latent_cache_dir: str = "runs/latent_cache"  # with cache_latents: encode each stored key frame once into a
    # file here, shared by every run on the same data and VAE (model/latent_store.py); "" encodes lazily in memory

    def __post_init__(self) -> None:
        _between(self.alpha, 0.0, 1.0, "alpha")
        _between(self.zero_time_share, 0.0, 1.0, "zero_time_share")
        _at_least(self.num_steps, 1, "num_steps")
        _check(0.0 < self.min_remaining < 1.0, "min_remaining", f"must be in (0, 1), got {self.min_remaining}")
        _at_least(self.lambda_z, 0.0, "lambda_z")
        _at_least(self.lambda_T, 0.0, "lambda_T")
        _at_least(self.width, 8, "width")
        _at_least(self.layers, 1, "layers")
        _at_least(self.heads, 1, "heads")
        _check(self.width % self.heads == 0, "heads", f"must divide width={self.width}, got {self.heads}")
        _at_least(self.feedforward, 1, "feedforward")
        _check(self.trajectory_scale > 0, "trajectory_scale", f"must be > 0, got {self.trajectory_scale}")
        _at_least(self.rec_weight, 0.0, "rec_weight")
        _at_least(self.flow_weight, 0.0, "flow_weight")
        _at_least(self.latent_pool, 1, "latent_pool")
        _at_least(self.feature_layers, 1, "feature_layers")
        _between(self.counterfactuals, 0, 9, "counterfactuals")
        _check(self.counterfactuals == 0 or self.loss_modes == "gt", "counterfactuals",
               f"needs loss_modes: gt (each trajectory toward its own future), got loss_modes {self.loss_modes!r}")
        _check(self.counterfactuals == 0 or (self.features != "scene" and self.cache_latents), "counterfactuals",
               "needs features vae or grid with cache_latents: true (the futures are cached VAE latents)")
        _check(len(self.grid) == 2 and min(self.grid) >= 1, "grid",
               f"must be [rows, columns] >= 1, got {list(self.grid)}")
        _check(self.field == "transformer" or self.features == "grid", "field",
               f"conv needs features: grid (it convolves each camera's latent grid), got features {self.features!r}")
        _check(not self.ego_warp or self.features == "grid", "ego_warp",
               f"needs features: grid (it moves the cells of the latent grid), got features {self.features!r}")
        _check(self.warp_source == "grid" or self.ego_warp, "warp_source",
               f"{self.warp_source!r} needs ego_warp: true (it is what the warp moves)")
        _at_least(self.warp_subpoints, 1, "warp_subpoints")
        _check(self.warp_depth == "ground" or self.ego_warp, "warp_depth",
               f"{self.warp_depth!r} needs ego_warp: true (it is the depth of the warp's rays)")
        _check(self.warp_depth == "ground" or self.warp_source != "pixels", "warp_depth",
               f"{self.warp_depth!r} reads latent cells; warp_source: pixels warps the images: use warp_depth: ground")


@dataclass(frozen=True)
class SelectionConfig:
    """Stability-aware multi-mode selection: which mode n* supervises the score head (docs/design.md section 4)."""

    # none: the vanilla rule (closest mode by mean L2); l2: C = traj_weight L_traj; l2_rec: + rec_weight L_rec;
    # l2_rec_stability: + stability_weight S (the paper's full criterion)
    criterion: Criterion = "none"
    traj_weight: float = 1.0  # lambda_traj
    rec_weight: float = 1.0  # lambda_rec of the criterion (not of the loss)
    stability_weight: float = 0.1  # lambda_theta, radians
    trajectory_metric: Literal["l2", "l1"] = "l2"  # L_traj,n: mean L2 of (x, y), or mean L1 of (x, y, yaw)
    trajectory_winner: Literal["closest", "selected"] = "closest"  # the mode L_traj trains: closest or n*
    # none: the terms as they are (the paper); spread: per sample, L_rec and S are centred across the modes and
    # divided by their std there, then multiplied by L_traj's std, so rec_weight and stability_weight count in
    # units of the sample's typical mode gap
    normalise: Literal["none", "spread"] = "none"
    # how the plan is chosen at inference: score_head, the paper's (the world model is dropped); world_model, the
    # BEV world model (model.bev_world) rates each candidate online and the plan is the mode with the largest
    # log softmax(score) - safe_weight * Safe_n (as WoTE evaluates its candidates with its world model)
    at_inference: Literal["score_head", "world_model"] = "score_head"
    safe_weight: float = 4.0  # lambda_safe at inference

    def __post_init__(self) -> None:
        _at_least(self.safe_weight, 0.0, "safe_weight")
        _at_least(self.traj_weight, 0.0, "traj_weight")
        _at_least(self.rec_weight, 0.0, "rec_weight")
        _at_least(self.stability_weight, 0.0, "stability_weight")


@dataclass(frozen=True)
class NuScenesConfig:
    """The nuScenes data source (docs/nuscenes.md): the devkit's tables, or the cache of `prepare-nuscenes`."""

    dataroot: str = "data/nuscenes"  # holds <version>/, samples/, sweeps/, maps/ (and can_bus/)
    version: str = "v1.0-trainval"  # v1.0-trainval, v1.0-mini or v1.0-test; splits from nuscenes.utils.splits
    cache: str = "data/nuscenes_cache"  # the `prepare-nuscenes --out` folder; "" reads the devkit tables directly
    image_height: int = 360  # resized camera images; 0 and 0 keep the native size (900 x 1600)
    image_width: int = 640
    origin: Literal["lidar", "rear_axle"] = "lidar"  # lidar: the VAD protocol's current LIDAR_TOP; axes x fwd, y left
    categories: Literal["by_name", "vad_compat"] = "by_name"  # vad_compat: VAD's category-list-position sets
    box_filter: Literal["vad", "none"] = "vad"  # vad: |x| < 30, |y| < 15 m (LIDAR_TOP), detection classes, points
    min_lidar_points: int = 1  # annotations with fewer LiDAR points are dropped by box_filter "vad"
    can_bus: bool = False  # ego status and route from the CAN bus expansion instead of poses and the logged path
    jpeg_quality: int = 95  # of the images the cache stores

    def __post_init__(self) -> None:
        _check(self.version.startswith("v1.0-"), "version", f"must be v1.0-trainval, v1.0-mini or v1.0-test, "
               f"got {self.version!r}")
        _check((self.image_height == 0) == (self.image_width == 0), "image_height",
               f"and image_width must both be 0 (native size) or both >= 16, got {self.image_height}x"
               f"{self.image_width}")
        if self.image_height:
            _at_least(self.image_height, 16, "image_height")
            _at_least(self.image_width, 16, "image_width")
        _at_least(self.min_lidar_points, 0, "min_lidar_points")
        _between(self.jpeg_quality, 50, 100, "jpeg_quality")


@dataclass(frozen=True)
class PdmConfig:
    """How the PDM score simulates a plan (docs/metrics.md, "The velocity fit")."""

    # The LQR tracker's velocity fit penalises, in NavSim's code, the accelerations themselves plus one last
    # difference (navsim, the default: the published scores' behaviour), in its description their differences
    # (jerk: the fit as described).
    velocity_regulariser: Literal["navsim", "jerk"] = "navsim"


@dataclass(frozen=True)
class Config:
    """The whole resolved configuration of a run."""

    seed: int = 0
    world: WorldConfig = field(default_factory=WorldConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    vae: VaeConfig = field(default_factory=VaeConfig)
    data_source: Literal["synthetic", "nuscenes"] = "synthetic"  # what train and evaluate read
    nuscenes: NuScenesConfig = field(default_factory=NuScenesConfig)
    pdm: PdmConfig = field(default_factory=PdmConfig)
    # real data (nuScenes, NavSim's agent) refuses model.backbone_weights "none" and an empty world_model.vae_path
    # (random weights) unless this is true (data/sources.py check_pretrained); the synthetic world never asks
    allow_untrained: bool = False

    def __post_init__(self) -> None:
        _at_least(self.seed, 0, "seed")
        # The reconstruction term of the criterion needs a world model; the stability term one that gives it,
        # which model/world_models.py checks against what the world model declares.
        kind, criterion = self.world_model.kind, self.selection.criterion
        _check(kind != "none" or criterion in ("none", "l2"), "selection.criterion",
               f"{criterion!r} needs a world model (a world_model.kind other than 'none'), got world_model.kind "
               "'none'")
        _check(self.data.history or not self.model.history, "model.history",
               "needs data.history: true (the samples must carry prev_images), got data.history false")
        _check(not (self.model.history and kind != "none" and self.world_model.features == "scene"),
               "world_model.features", "'scene' encodes next_images with the planner's encoder, which with "
               "model.history would need the frame before them too: use 'vae' or model.history false")
        _check(not (self.model.lidar and kind != "none" and self.world_model.features == "scene"),
               "world_model.features", "'scene' encodes next_images with the planner's encoder, which with "
               "model.lidar would need the LiDAR at t + delta too: use 'vae' or model.lidar false")
        next_queries = kind != "none" and self.world_model.target_queries == "next"
        _check(not (next_queries and (self.model.lidar or self.model.history)), "world_model.target_queries",
               "'next' encodes next_images with the planner's encoder, which needs only cameras: use 'current' "
               "or model.lidar and model.history false")
        _check(not (self.model.lidar and self.data_source == "synthetic" and not self.world.lidar), "model.lidar",
               "needs world.lidar: true (the synthetic world writes lidar_bev only then), got world.lidar false")
        _check(not self.model.refine or self.train.refine_epochs >= 1, "train.refine_epochs",
               f"must be >= 1 with model.refine (the refine stage alone fits the head), got {self.train.refine_epochs}")
        _check(self.selection.at_inference != "world_model" or self.model.bev_world, "selection.at_inference",
               "world_model needs model.bev_world: true (the world model that rates the candidates, fitted after "
               "the steps)")
        _check(not (self.selection.at_inference == "world_model" and self.model.pdm_head), "selection.at_inference",
               "world_model and model.pdm_head both choose the mode; keep one")
        _check(not self.model.bev_world or self.train.bev_epochs >= 1, "train.bev_epochs",
               f"must be >= 1 with model.bev_world (its stage alone fits it), got {self.train.bev_epochs}")
        _check(not self.model.bev_world or self.data_source == "synthetic", "model.bev_world",
               "its BEV world state is built from the synthetic world's scene logs and maps (data_source synthetic)")
        _check(not self.model.pdm_head or self.train.pdm_epochs >= 1, "train.pdm_epochs",
               f"must be >= 1 with model.pdm_head (its stage alone fits the head), got {self.train.pdm_epochs}")
        _check(not self.model.pdm_head or self.data_source == "synthetic", "model.pdm_head",
               f"needs the PDM scenes of the train split (data_source synthetic), got data_source {self.data_source}")
        route_input = self.model.route_input
        _check(not route_input or self.loss.route_weight > 0, "loss.route_weight",
               f"must be > 0 with model.route_input {route_input} (the route head learns the route from it), got 0")
        _check(route_input <= self.data.route_points, "model.route_input",
               f"must be <= data.route_points={self.data.route_points} (the points it learns), got {route_input}")


# --------------------------------------------------------------------------------------------------
# Mapping plain data onto the dataclasses


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, name: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and convert it (lists to tuples, ints to floats)."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{name} must be a mapping, got {type(value).__name__}")
        return _from_dict(tp, value, name)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, name)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0] if errors else f"{name} has an invalid value {value!r}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{name} must be a list, got {type(value).__name__}")
        args = typing.get_args(tp)
        item = args[0] if args else Any
        return tuple(_convert(v, item, f"{name}[{i}]") for i, v in enumerate(value))
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                raise ConfigError(f"{name} must be a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{name} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{name} must be a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{name}: unsupported field type {_type_name(tp)}")


def _from_dict(cls: type, data: dict, prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - known)
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(f"unknown key {where}{unknown[0]!s} (valid keys of {prefix or 'the top level'}: "
                          f"{', '.join(sorted(known))})")
    kwargs = {}
    for key, value in data.items():
        dotted = f"{prefix}.{key}" if prefix else key
        kwargs[key] = _convert(value, hints[key], dotted)
    try:
        return cls(**kwargs)
    except ConfigError as error:
        raise ConfigError(f"{prefix}.{error}" if prefix else str(error)) from None


def config_from_dict(data: dict, cls: type = Config) -> Any:
    """Build a config dataclass from plain data, validating every field."""
    return _from_dict(cls, data)


def config_to_dict(config: Any) -> dict:
    """Plain nested dict of a config (tuples become lists), ready for YAML or JSON."""

    def plain(value: Any) -> Any:
        if isinstance(value, tuple | list):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(dataclasses.asdict(config))


def _parse_override(text: str) -> tuple[list[str], Any]:
    if "=" not in text:
        raise ConfigError("must look like section.key=value")
    key, raw = text.split("=", 1)
    value = load_yaml(raw, "the value", lines=False) if raw.strip() else ""
    return key.strip().split("."), value


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Set ``section.key=value`` overrides (values parsed as YAML scalars or lists) on plain data.

    Raises:
        ConfigError: ``override WORD: ...`` for a word that is not ``section.key=value`` or whose value is not
            YAML, or that sets a key below a value.
    """
    data = _deep_copy(data)
    for text in overrides:
        try:
            path, value = _parse_override(text)
            node = data
            for part in path[:-1]:
                node = node.setdefault(part, {})
                if not isinstance(node, dict):
                    raise ConfigError(f"{part} is not a section")
        except ConfigError as error:
            raise ConfigError(f"override {text}: {error}") from None
        node[path[-1]] = value
    return data


def with_overrides(base: dict, overrides: list[str], where: str, build: Callable[[dict], Any]) -> Any:
    """``build(base with overrides)``; an error names what brought the wrong value: the override word whose
    value it is (``override train.lr=abc: ...``), else ``where`` (the file or the group words of ``base``).

    The words are tried one at a time only once the whole fails: the first whose addition gives the same error
    is named; when ``base`` alone gives it, ``where`` is.
    """
    try:
        return build(apply_overrides(base, overrides))
    except ConfigError as error:
        message = str(error)
    if message.startswith("override "):  # a word that cannot be applied names itself
        raise ConfigError(message)
    for count in range(len(overrides) + 1):
        try:
            build(apply_overrides(base, overrides[:count]))
        except ConfigError as error:
            if str(error) == message:
                raise ConfigError(f"override {overrides[count - 1]}: {message}" if count else
                                  f"{where}: {message}") from None
    raise ConfigError(f"{where}: {message}")


def _deep_copy(data: dict) -> dict:
    return {k: _deep_copy(v) if isinstance(v, dict) else v for k, v in data.items()}


class DuplicateKeyError(yaml.constructor.ConstructorError):
    """A mapping of a YAML document holds one key twice; ``key`` is its dotted name, ``first`` and ``again``
    the marks (line, column) of the two."""

    def __init__(self, key: str, first: yaml.Mark, again: yaml.Mark) -> None:
        super().__init__(None, None, f"duplicate key {key} (first at line {first.line + 1})", again)
        self.key, self.first, self.again = key, first, again


class UniqueKeyLoader(yaml.SafeLoader):
    """The safe loader, refusing a key written twice in one mapping at any depth (``train:`` twice, or ``lr:``
    twice in one section): plain YAML keeps the last value and drops the first without a word.

    Raises:
        DuplicateKeyError: naming the dotted key and both lines.
    """

    def construct_document(self, node: yaml.Node) -> Any:
        """Check ``node`` for a key written twice, then construct it as the safe loader does."""
        _refuse_duplicate_keys(node, "", set())
        return super().construct_document(node)


def _refuse_duplicate_keys(node: yaml.Node, prefix: str, seen: set[int]) -> None:
    if id(node) in seen:  # an alias: already checked
        return
    seen.add(id(node))
    if isinstance(node, yaml.MappingNode):
        first: dict[str, yaml.Mark] = {}
        for key_node, value_node in node.value:
            name = prefix
            if isinstance(key_node, yaml.ScalarNode) and key_node.tag != "tag:yaml.org,2002:merge":
                name = f"{prefix}.{key_node.value}" if prefix else str(key_node.value)
                if key_node.value in first:
                    raise DuplicateKeyError(name, first[key_node.value], key_node.start_mark)
                first[key_node.value] = key_node.start_mark
            _refuse_duplicate_keys(value_node, name, seen)
    elif isinstance(node, yaml.SequenceNode):
        for index, item in enumerate(node.value):
            _refuse_duplicate_keys(item, f"{prefix}[{index}]", seen)


def load_yaml(text: str, where: str, lines: bool = True) -> Any:
    """The data of one YAML document, read by :class:`UniqueKeyLoader`.

    Args:
        text: the document.
        where: what the errors name (a file's path, ``the value``).
        lines: name places as ``where:LINE`` (a file), else by column only (a command-line value).
    Raises:
        ConfigError: one line: a key written twice (naming both lines), a syntax error, a tag that would run code.
    """
    try:
        return yaml.load(text, Loader=UniqueKeyLoader)  # a safe loader: no tag runs code
    except DuplicateKeyError as error:
        if lines:
            raise ConfigError(f"{where}:{error.again.line + 1}: {error.key} is written twice, first at "
                              f"{where}:{error.first.line + 1}; YAML would keep only the last: write it once") from None
        raise ConfigError(f"{where} writes {error.key} twice (columns {error.first.column + 1} and "
                          f"{error.again.column + 1}); write it once") from None
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        problem = getattr(error, "problem", None) or str(error).splitlines()[0]
        if lines:
            at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
            raise ConfigError(f"{where}: YAML syntax error{at}: {problem}") from None
        at = f" at column {mark.column + 1}" if mark else ""
        raise ConfigError(f"YAML syntax error in {where}{at}: {problem}") from None


def read_yaml(path: str | Path) -> dict:
    """Read a YAML mapping with :class:`UniqueKeyLoader`; errors name the file (and its lines).

    Raises:
        ConfigError: one line: no such file, a folder, unreadable, a key written twice, a syntax error, not a
            mapping.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder; a YAML config file was expected") from None
    except PermissionError:
        raise ConfigError(f"{path}: cannot be read (permission denied); a readable YAML config file was "
                          "expected") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: is not a text file; a YAML config file was expected") from None
    data = load_yaml(text, str(path))
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: must hold a mapping of sections, got {type(data).__name__}")
    return data


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Load a YAML config (or the defaults when ``path`` is None) and apply dotted overrides.

    Raises:
        ConfigError: one line naming the file and the dotted field that is wrong.
    """
    data = read_yaml(path) if path is not None else {}
    return with_overrides(data, list(overrides), str(path) if path is not None else "defaults", config_from_dict)


# --------------------------------------------------------------------------------------------------
# Experimental switches: measured on the synthetic world and not adopted. They stay selectable for studies, and
# a composed config that moves one off its default gets a one-line note (dynflowdrive.compose) naming what was
# measured; docs/configs.md "Experimental switches" lists the same.
EXPERIMENTAL: dict[str, str] = {
    "model.pdm_head": "a head that reads only each mode's query reaches a val BCE of 0.63 against the modes' PDM "
                      "scores, and the refine stage undoes its choice (results/pdm_choice)",
    "model.score_reads_trajectory": "val L2 0.361 against 0.357 without it at 3,000 steps (results/planner_budget)",
    "loss.score_target": "criterion (the score regresses each mode's ADE): val L2 0.451 against 0.357 for winner "
                         "(results/planner_budget)",
    "loss.score_temperature": "soft score targets: val L2 0.397 / 0.373 at T 0.3 / 1.0 m against 0.357 "
                              "(results/planner_budget)",
    "world_model.trajectory_modulation": "no better rollout skill in 600 flow-only steps (results/ranking_probes)",
    "world_model.warp_depth": "learned: a global offset, not a depth map; it moves neither the ranking nor the "
                              "safety reading (results/live_trunk)",
}


def experimental_notes(config: Config) -> list[str]:
    """One line per experimental switch the config moves off its default."""
    notes = []
    for dotted, why in EXPERIMENTAL.items():
        section, key = dotted.split(".")
        value, default = getattr(getattr(config, section), key), getattr(getattr(Config(), section), key)
        if value != default:
            notes.append(f"{dotted}={value} is experimental: {why}")
    return notes
