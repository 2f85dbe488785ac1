"""What a world model is to training and to the diagnostics: one interface, what it reads and what it returns.

A world model (``static``, ``flow``, or a new one: docs/extending.md) is a :class:`WorldModel`, an ``nn.Module``
that

- builds itself from a run's config (:meth:`WorldModel.from_config`);
- turns a batch's :class:`WorldInputs` (z_w(t), z_w(t + delta), the planner's modes and the teacher-forced
  trajectories) into its :class:`WorldTerms` (L_rec,n per mode, and whatever else it gives: L_flow, S_n);
- prepares what it needs before training (:meth:`WorldModel.prepare`: the stored latents and counterfactual
  futures of the world features, for the flow also the warped cameras);
- declares what it gives as class attributes (``gives_stability``, ``gives_flow_loss``, ``warps_ego_motion``),
  which the config's checks (``model/world_models.py``), the logged terms (``train/module.py``) and the
  diagnostics (``evaluation/flow_world.py``) read instead of its name.

``train/world_terms.py`` forms the inputs once (:func:`world_inputs`) and calls :meth:`WorldModel.terms`; it
knows no world model by name.

Dimensions: B batch, M modes, T waypoints, A counterfactual alternatives, Ns latent tokens, D width.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor, nn

from dynflowdrive.config import Config, WorldModelConfig
from dynflowdrive.data.sample import Batch
from dynflowdrive.errors import UserError
from dynflowdrive.flow.euler import FlowRollout
from dynflowdrive.geometry.cameras import camera_count
from dynflowdrive.model.ego_warp import PixelSource
from dynflowdrive.model.planner import PlannerOutput
from dynflowdrive.model.world_features import (
    FrozenVaeLatents,
    SceneEncoderFn,
    latent_change,
    sample_keys,
    world_latent_tokens,
    world_latents,
)


@dataclass
class WorldTerms:
    """The world model's per-mode quantities of a batch.

    Attributes:
        reconstruction: (B, M) L_rec,n, differentiable.
        z_t: (B, Ns, D) the world latent at t.
        z_next: (B, Ns, D) its target at t + delta (mask it with ``batch.next_valid``).
        flow: (B, M) L_flow per mode (``gives_flow_loss``, and only when asked for), differentiable.
        stability: (B, M) S_n in radians (``gives_stability``), no gradient.
        rollout: the K-step rollout per mode (``gives_stability``: S_n is read from its velocities).
        change: () how far the world latent moves from t to t + delta (``world_features.latent_change``).
        gt_reconstruction: (B, 1) L_rec of the prediction conditioned on the GT trajectory (``loss_modes: gt``).
        gt_flow: (B, 1) L_flow conditioned on the GT trajectory (``loss_modes: gt``, when asked for).
        counterfactual_reconstruction: (B, A) L_rec of each counterfactual alternative against its own future
            (``counterfactuals``, training samples that have them).
        counterfactual_flow: (B, A) L_flow of each alternative toward its own future (when asked for).
        counterfactual_valid: (B,) the samples that have counterfactual futures.
        source: what the flow's ego-motion warp moves: (B, V, h, w, D) the finer grid (``warp_source: latent``),
            the cameras at t (``pixels``), else None; pass it to every rollout of z_t.
    """

    reconstruction: Tensor
    z_t: Tensor
    z_next: Tensor
    flow: Tensor | None = None
    stability: Tensor | None = None
    rollout: FlowRollout | None = None
    change: Tensor | None = None
    gt_reconstruction: Tensor | None = None
    gt_flow: Tensor | None = None
    counterfactual_reconstruction: Tensor | None = None
    counterfactual_flow: Tensor | None = None
    counterfactual_valid: Tensor | None = None
    source: Tensor | PixelSource | None = None

    def set_teacher(self, reconstruction: Tensor, flow: Tensor | None,
                    alternatives: tuple[Tensor, Tensor, Tensor] | None) -> None:
        """Split the teacher-forced terms (B, 1 [+ A]) into the GT's and the counterfactual alternatives'.

        Args:
            reconstruction: (B, 1 [+ A]) L_rec under :attr:`WorldInputs.conditions` against its targets.
            flow: (B, 1 [+ A]) L_flow the same way, or None.
            alternatives: :attr:`WorldInputs.alternatives`.
        """
        self.gt_reconstruction = reconstruction[:, :1]
        self.gt_flow = None if flow is None else flow[:, :1]
        if alternatives is not None:
            self.counterfactual_reconstruction = reconstruction[:, 1:]
            self.counterfactual_flow = None if flow is None else flow[:, 1:]
            self.counterfactual_valid = alternatives[2]


@dataclass
class WorldInputs:
    """What every world model reads of a batch, formed once by :func:`world_inputs`.

    Attributes:
        batch: the batch (images, sample tokens, next_valid).
        features: the world features (None: z_w is the planner's scene queries, ``features: scene``).
        z_t: (B, Ns, D) the world latent at t.
        z_next: (B, Ns, D) its target at t + delta.
        change: () how far the world latent moves from t to t + delta.
        trajectories: (B, M, T, 3) the planner's modes (detached with ``planner_gradient: false``).
        conditions: (B, 1 [+ A], T, 3) the teacher-forced trajectories (``loss_modes: gt``): the GT, then each
            counterfactual alternative where the features hold them; None otherwise.
        targets: what each of ``conditions`` leads to: z_next (B, Ns, D) for the GT alone, else
            (B, 1 + A, Ns, D) with each alternative's own future; None without ``conditions``.
        alternatives: the features' counterfactuals (paths (B, A, T, 3), futures (B, A, Ns, D), valid (B,)), or None.
    """

    batch: Batch
    features: FrozenVaeLatents | None
    z_t: Tensor
    z_next: Tensor
    change: Tensor
    trajectories: Tensor
    conditions: Tensor | None = None
    targets: Tensor | None = None
    alternatives: tuple[Tensor, Tensor, Tensor] | None = None


def world_inputs(features: FrozenVaeLatents | None, config: WorldModelConfig, batch: Batch, output: PlannerOutput,
                 encode_scene: SceneEncoderFn) -> WorldInputs:
    """z_w(t), z_w(t + delta), the modes and the teacher-forced trajectories of a batch.

    Args:
        features: the world features (None: the planner's scene queries).
        config: the world_model section (planner_gradient, target_queries, stop_gradient_target, loss_modes,
            counterfactuals).
        batch: the batch (images, next_images, next_valid, gt_trajectory).
        output: the planner's output of ``batch``.
        encode_scene: the planner's scene encoder (the target of ``features: scene``, and of ``target_queries:
            next``).
    """
    scene, trajectories = output.scene, output.trajectories  # (B, Ns, D), (B, M, T, 3)
    if not config.planner_gradient:  # "MS only": the world model must not shape the planner
        scene, trajectories = scene.detach(), trajectories.detach()
    next_scene = None
    if config.target_queries == "next" and features is not None:
        with torch.no_grad():  # "the same procedure" on the frame at t + delta
            next_scene = encode_scene(batch.next_images, batch.intrinsics, batch.extrinsics)
    z_t, z_next = world_latents(features, batch, scene, encode_scene, config.stop_gradient_target,
                                next_scene)  # (B, Ns, D) each
    inputs = WorldInputs(batch, features, z_t, z_next, latent_change(z_t, z_next, batch.next_valid), trajectories)
    if config.loss_modes != "gt":
        return inputs
    # teacher-forced conditions: the GT toward the logged future, then each counterfactual toward its own
    inputs.conditions = batch.gt_trajectory[:, None].to(trajectories.dtype)  # (B, 1, T, 3): what the log followed
    inputs.targets = z_next
    if config.counterfactuals and features is not None:
        inputs.alternatives = features.counterfactuals(sample_keys(batch), scene)
        if inputs.alternatives is not None:
            paths, futures, _ = inputs.alternatives
            inputs.conditions = torch.cat([inputs.conditions, paths.to(trajectories.dtype)], dim=1)  # (B, 1+A, T, 3)
            inputs.targets = torch.cat([z_next[:, None], futures.to(z_next.dtype)], dim=1)  # (B, 1+A, Ns, D)
    return inputs


def latent_tokens(config: Config) -> int:
    """Ns of z_w for a run: the planner's scene queries, or the latent grid's cells of every camera
    (``world_model.features: grid``)."""
    return world_latent_tokens(config.world_model, config.model.scene_queries, camera_count(config.world))


class WorldModel(nn.Module, ABC):
    """A latent world model of the planner's modes, training only; ``model/world_models.py`` maps a name to it.

    Class attributes declare what its terms give (all False unless a subclass says otherwise):

    - ``gives_stability``: :attr:`WorldTerms.stability` and the rollout it comes from; ``selection.criterion:
      l2_rec_stability`` needs it, and so do the flow diagnostics (``evaluation/flow_world.py``), which also
      call the model's ``condition`` and ``rollout`` as :class:`~dynflowdrive.model.flow_world_model.FlowWorldModel`
      defines them;
    - ``gives_flow_loss``: :attr:`WorldTerms.flow`, weighted by ``world_model.flow_weight`` and logged as ``flow``;
    - ``warps_ego_motion``: it honours ``world_model.ego_warp``.

    A subclass keeps its world_model section as ``self.config``.
    """

    gives_stability: ClassVar[bool] = False
    gives_flow_loss: ClassVar[bool] = False
    warps_ego_motion: ClassVar[bool] = False
    config: WorldModelConfig

    @classmethod
    @abstractmethod
    def from_config(cls, config: Config) -> WorldModel:
        """The world model of a run: z_w is ``model.width`` wide with :func:`latent_tokens` tokens, and a
        trajectory has ``data.num_future`` waypoints."""

    @abstractmethod
    def terms(self, inputs: WorldInputs, with_flow_loss: bool = True,
              generator: torch.Generator | None = None) -> WorldTerms:
        """The world terms of every mode of a batch.

        Args:
            inputs: from :func:`world_inputs`.
            with_flow_loss: also compute L_flow (training); the diagnostics skip it.
            generator: for the world model's noise; None uses the global RNG.
        Returns:
            At least ``reconstruction``, ``z_t``, ``z_next`` and ``change`` (``inputs.change``); with
            ``inputs.conditions`` also the teacher-forced terms (:meth:`WorldTerms.set_teacher`).
        """

    def prepare(self, features: FrozenVaeLatents | None, dataset, progress: bool = True) -> None:
        """Build once, before training, what the terms read from disk: with ``cache_latents`` and a
        ``latent_cache_dir``, the stored VAE latents of the training key frames, and with ``counterfactuals``
        the rendered and encoded counterfactual futures (model/latent_store.py). Subclasses that store more
        call this first.

        Args:
            features: the run's world features (None: nothing is stored).
            dataset: the training split.
            progress: show progress bars.
        Raises:
            UserError: counterfactuals asked for without a stored synthetic world or without a cache folder.
        """
        if self.latent_store(features, dataset) is None:
            return
        from dynflowdrive.model.latent_store import prepare_counterfactuals, prepare_latents

        config = self.config
        prepare_latents(features, dataset, config.latent_cache_dir, progress=progress)
        if config.counterfactuals:
            prepare_counterfactuals(features, dataset, config.latent_cache_dir, config.counterfactuals,
                                    progress=progress)

    def latent_store(self, features: FrozenVaeLatents | None, dataset) -> str | None:
        """The folder :meth:`prepare` stores into (``latent_cache_dir``), or None when it stores nothing.

        Raises:
            UserError: counterfactuals asked for without a stored synthetic world or without a cache folder.
        """
        config = self.config
        synthetic = hasattr(dataset, "token")  # only stored synthetic worlds know their key frames
        if config.counterfactuals and not (synthetic and config.latent_cache_dir):
            raise UserError("world_model.counterfactuals: needs the synthetic world (it renders the futures) and a "
                            f"world_model.latent_cache_dir; got {type(dataset).__name__} and "
                            f"{config.latent_cache_dir!r} (set counterfactuals: 0)")
        if features is None or not config.cache_latents or not config.latent_cache_dir or not synthetic:
            return None
        return config.latent_cache_dir
