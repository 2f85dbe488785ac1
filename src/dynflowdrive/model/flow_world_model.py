"""The flow-based latent world model (docs/design.md section 3.4, paper eqs. 6-12).

For every candidate trajectory T_n it learns a trajectory-conditioned velocity field F_theta(x_s, s, h_n)
carrying the current world latent z_w(t) towards z_w(t+1):

- condition tokens h_n = Concat(lambda_z z_w(t), lambda_T TrajEmb(T_n))      (eq. 8), Ns + 1 tokens;
- F_theta: a small transformer over the Ns tokens of x_s, modulated by an embedding of s (adaptive
  LayerNorm), with cross-attention to h_n                                       (eq. 9);
- training: L_flow = mean ||F_theta(x_s, s, h) - target||^2 on the straight path from the anchor
  a = (1 - alpha) z_w(t) + alpha eps to z_w(t+1), s ~ U(0, 1) per sample and mode (eq. 10);
- rollout: K steps from z_w(t) (or from the anchor) keeping every velocity      (eqs. 11-12).

``world_model.ego_warp`` (beyond the paper) starts each trajectory's path and rollout from z_w(t) as the cameras
would see it from the pose that trajectory reaches at t + delta (model/ego_warp.py) instead of z_w(t) itself.

``world_model.field: conv`` (beyond the paper, for ``features: grid``) replaces the transformer by a
convolutional field over each camera's latent grid: x_s and lambda_z z_w(t) stacked as channels, and the
trajectory embedding, the flow time and the camera shifting and scaling every layer (FiLM), so every cell
reads the trajectory at every layer (docs/world_model.md, the probes).

The field's networks are in model/velocity_field.py. Every mode of every sample is one row of a (B*M)-batch:
there is no loop over modes. The condition tokens are projected to each layer's cross-attention keys and values
once per rollout (:meth:`FlowWorldModel.condition`, module ``network.condition``); the K steps reuse them.

Dimensions: B batch, M modes, T waypoints, Ns latent tokens, D latent width, W the transformer's width,
L = Ns + 1 condition tokens, K steps, H heads.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor
from torch.nn import functional as F

from dynflowdrive.config import Config, WorldModelConfig
from dynflowdrive.flow.euler import FlowRollout, integrate
from dynflowdrive.flow.path import anchor, flow_target, interpolate, sampler_velocity
from dynflowdrive.geometry.cameras import make_rig
from dynflowdrive.model.ego_warp import EgoMotionWarp, PixelSource
from dynflowdrive.model.trajectory_embedding import TrajectoryEmbedding, check_trajectories
from dynflowdrive.model.velocity_field import ConvVelocityNetwork, FlowCondition, VelocityNetwork
from dynflowdrive.model.world_features import FrozenVaeLatents, sample_keys
from dynflowdrive.model.world_interface import WorldInputs, WorldModel, WorldTerms, latent_tokens
from dynflowdrive.selection import reconstruction_error


class FlowWorldModel(WorldModel):
    """Trajectory-conditioned velocity field with its training loss and its K-step rollout.

    Its terms (:meth:`terms`) give L_rec,n, L_flow and the stability S_n of every mode; with ``ego_warp`` it
    warps each rollout's start to the pose the trajectory reaches (model/world_interface.py).
    """

    gives_stability = True
    gives_flow_loss = True
    warps_ego_motion = True

    def __init__(self, config: WorldModelConfig, latent_width: int, num_tokens: int, num_future: int,
                 warp: EgoMotionWarp | None = None, delta: int = 1) -> None:
        """Build the model.

        Args:
            config: the world_model section (alpha, K, target, rollout start, solver, lambdas, sizes).
            latent_width: D of the world latent z_w.
            num_tokens: Ns tokens of z_w.
            num_future: T waypoints of a trajectory.
            warp: with ``ego_warp``, the warp of the latent grid to a trajectory's pose at t + delta.
            delta: waypoints between t and the target frame (``data.delta``); waypoint ``delta - 1`` is the pose
                the warp reads.
        """
        super().__init__()
        if config.ego_warp and warp is None:
            raise ValueError("world_model.ego_warp needs the camera rig's warp (FlowWorldModel.from_config builds it)")
        if config.ego_warp and not 1 <= delta <= num_future:
            raise ValueError(f"world_model.ego_warp reads the pose at t + delta: data.delta must be in "
                             f"[1, data.num_future={num_future}], got {delta}")
        self.warp = warp if config.ego_warp else None
        self.delta = delta
        if config.width % 2:
            raise ValueError(f"world_model.width must be even (sine time embedding), got {config.width}")
        self.config = config
        self.latent_width, self.num_tokens, self.num_future = latent_width, num_tokens, num_future
        self.trajectory_embedding = TrajectoryEmbedding(num_future, config.width, latent_width,
                                                        config.trajectory_scale)
        network = ConvVelocityNetwork if config.field == "conv" else VelocityNetwork
        self.network = network(config, latent_width, num_tokens)

    @classmethod
    def from_config(cls, config: Config) -> FlowWorldModel:
        """The flow world model of a run (:meth:`WorldModel.from_config`); ``ego_warp`` traces the world section's
        camera rig, and the warp reads the pose at ``data.delta``."""
        world = config.world_model
        tokens = latent_tokens(config)
        warp = None
        if world.ego_warp:
            rig = make_rig(config.world.cameras, config.world.image_height, config.world.image_width,
                           config.world.num_cameras)
            learned = world.warp_depth == "learned"
            warp = EgoMotionWarp(rig, world.warp_subpoints, config.model.width if learned else 0)
        return cls(world, config.model.width, tokens, config.data.num_future, warp, config.data.delta)

    def _check_latent(self, name: str, z: Tensor) -> None:
        if z.ndim != 3 or z.shape[1:] != (self.num_tokens, self.latent_width):
            raise ValueError(f"{name} must be (B, Ns, D) = (B, {self.num_tokens}, {self.latent_width}), "
                             f"got {tuple(z.shape)}")

    def start(self, z_t: Tensor, trajectories: Tensor, source: Tensor | PixelSource | None = None,
              inverse_depth: Tensor | None = None) -> Tensor:
        """Where each trajectory's path begins, before the anchor noise: z_w(t), or with ``ego_warp`` z_w(t) as
        seen from the pose the trajectory reaches at t + delta.

        Args:
            z_t: (B, Ns, D) current world latent.
            trajectories: (B, M, T, 3).
            source: with ``ego_warp``, (B, V, h, w, D) a finer grid whose pooling to ``config.grid`` is z_t
                (``warp_source: latent``): it is warped instead and pooled afterwards; the cameras at t
                (``warp_source: pixels``): they are warped and read again, without gradient; None warps z_t's cells.
            inverse_depth: (B, M, P) a given inverse depth of every cell of what is warped (EgoMotionWarp.forward)
                instead of the warp's own (a measurement with the world's true depth, ``research/depth_oracle.py``).
        Returns:
            (B, M, Ns, D).
        """
        batch, modes = trajectories.shape[:2]
        shape = (batch, modes, self.num_tokens, self.latent_width)
        if self.warp is None:
            return z_t[:, None].expand(shape)
        poses = trajectories[:, :, self.delta - 1].flatten(0, 1)  # (B*M, 3)
        depth = None if inverse_depth is None else inverse_depth.flatten(0, 1)  # (B*M, P)
        if isinstance(source, PixelSource):
            with torch.no_grad():
                frames = source.images[:, None].expand(-1, modes, *source.images.shape[1:]).flatten(0, 1)
                warped = self.warp.warp_images(frames, poses, depth)  # (B*M, V, 3, H, W) uint8
                return source.encode(warped).reshape(shape).to(z_t.dtype)
        if source is None:
            warped = self.warp(z_t[:, None].expand(shape).flatten(0, 1), poses, tuple(self.config.grid), depth)
            return warped.reshape(shape).to(z_t.dtype)
        views, height, width = source.shape[1:4]
        fine = source[:, None].expand(-1, modes, -1, -1, -1, -1).flatten(0, 1).flatten(1, 3)  # (B*M, V*h*w, D)
        warped = self.warp(fine, poses, (height, width), depth)
        warped = warped.unflatten(1, (views, height, width))  # (B*M, V, h, w, D)
        cells = F.adaptive_avg_pool2d(warped.flatten(0, 1).permute(0, 3, 1, 2), tuple(self.config.grid))
        return cells.flatten(2).transpose(1, 2).reshape(shape).to(z_t.dtype)  # view-major, row-major

    def condition(self, z_t: Tensor, trajectories: Tensor, source: Tensor | PixelSource | None = None,
                  start: Tensor | None = None) -> FlowCondition:
        """h_n = Concat(lambda_z z_w(t), lambda_T TrajEmb(T_n)) (eq. 8), projected for every layer, and each
        trajectory's start (:meth:`start`), once for the loss and the rollout.

        Args:
            z_t: (B, Ns, D) current world latent.
            trajectories: (B, M, T, 3) candidate trajectories, metres / radians.
            source: the finer grid the warp moves (:meth:`start`), or None.
            start: (B, M, Ns, D) the starts :meth:`start` would give, already at hand (the stored warped cameras
                of ``warp_source: pixels``, model/latent_store.py); None computes them.
        Returns:
            The projected condition of all B*M sample-modes.
        """
        self._check_latent("z_t", z_t)
        check_trajectories(trajectories, z_t.shape[0], self.num_future)
        batch, modes = trajectories.shape[:2]
        trajectory = self.config.lambda_T * self.trajectory_embedding(trajectories)  # (B, M, D)
        latent = (self.config.lambda_z * z_t)[:, None].expand(-1, modes, -1, -1)  # (B, M, Ns, D)
        h = torch.cat([latent, trajectory[:, :, None].to(latent.dtype)], dim=2)  # (B, M, Ns+1, D)
        projected = self.network.project(h.flatten(0, 1), trajectory.flatten(0, 1).to(latent.dtype), batch, modes)
        if start is None:
            start = self.start(z_t, trajectories, source)
        elif start.shape != (batch, modes, self.num_tokens, self.latent_width):
            raise ValueError(f"start must be (B, M, Ns, D) = ({batch}, {modes}, {self.num_tokens}, "
                             f"{self.latent_width}), got {tuple(start.shape)}")
        return dataclasses.replace(projected, start=start.to(z_t.dtype))

    def velocity_output(self, x: Tensor, s: Tensor, condition: FlowCondition) -> Tensor:
        """F_theta(x_s, s, h) per sample and mode (eq. 9).

        Args:
            x: (B, M, Ns, D) points of the path.
            s: (B, M) flow times.
            condition: from :meth:`condition`.
        Returns:
            (B, M, Ns, D) network output (a displacement or a velocity, per ``config.target``).
        """
        rows = condition.batch * condition.modes
        if x.shape != (condition.batch, condition.modes, self.num_tokens, self.latent_width) or s.shape != x.shape[:2]:
            raise ValueError(f"x must be (B, M, Ns, D) and s (B, M) with B={condition.batch}, M={condition.modes}, "
                             f"got {tuple(x.shape)} and {tuple(s.shape)}")
        output = self.network(x.reshape(rows, *x.shape[2:]), s.reshape(rows), condition)  # (B*M, Ns, D)
        return output.reshape(x.shape)

    def flow_loss(self, z_t: Tensor, z_next: Tensor, trajectories: Tensor, condition: FlowCondition | None = None,
                  generator: torch.Generator | None = None) -> Tensor:
        """L_flow per sample and mode (eq. 10): the mean squared error of F_theta against the flow target.

        Each sample-mode draws its own eps and s ~ U(0, 1); with ``zero_time_share`` that share of the samples
        is trained at s = 0 instead.

        Args:
            z_t: (B, Ns, D) current world latent (the anchor's centre and the condition).
            z_next: (B, Ns, D) target z_w(t+1), or (B, M, Ns, D) one per trajectory (counterfactual futures).
            trajectories: (B, M, T, 3).
            condition: a precomputed :meth:`condition` of (z_t, trajectories), or None to compute it.
            generator: for eps and s.
        Returns:
            (B, M) mean over tokens and channels; mask and average it over modes in the loss.
        """
        self._check_latent("z_t", z_t)
        self._check_latent("z_next", z_next if z_next.ndim == 3 else z_next.flatten(0, 1))
        condition = condition if condition is not None else self.condition(z_t, trajectories)
        batch, modes = condition.batch, condition.modes
        shape = (batch, modes, self.num_tokens, self.latent_width)
        if z_next.ndim == 4 and z_next.shape != shape:
            raise ValueError(f"per-trajectory z_next must be (B, M, Ns, D) = {shape}, got {tuple(z_next.shape)}")
        noise = torch.randn(shape, generator=generator, device=z_t.device, dtype=z_t.dtype)
        s = torch.rand((batch, modes), generator=generator, device=z_t.device, dtype=z_t.dtype)
        if self.config.zero_time_share > 0:  # drawn only then, so that the paper's reading keeps its noise stream
            later = torch.rand((batch, 1), generator=generator, device=z_t.device) >= self.config.zero_time_share
            s = s * later  # a sample's every mode at s = 0 together
        start = anchor(condition.start, noise, self.config.alpha)  # (B, M, Ns, D)
        end = z_next.expand(shape) if z_next.ndim == 4 else z_next[:, None].expand(shape)
        x_s = interpolate(start, end, s)
        target = flow_target(start, end, s, self.config.target)
        return (self.velocity_output(x_s, s, condition) - target).pow(2).mean(dim=(2, 3))

    def rollout(self, z_t: Tensor, trajectories: Tensor, condition: FlowCondition | None = None,
                generator: torch.Generator | None = None) -> FlowRollout:
        """Integrate the field over K steps from z_w(t) (or from the anchor), per sample and mode (eqs. 11-12).

        Args:
            z_t: (B, Ns, D) current world latent.
            trajectories: (B, M, T, 3).
            condition: a precomputed :meth:`condition`, or None to compute it here (once).
            generator: for the anchor's noise when ``rollout_start`` is ``anchor``.
        Returns:
            The final latents (B, M, Ns, D) and every velocity (K, B, M, Ns, D); differentiable.
        """
        config = self.config
        self._check_latent("z_t", z_t)
        condition = condition if condition is not None else self.condition(z_t, trajectories)
        batch, modes = condition.batch, condition.modes
        shape = (batch, modes, self.num_tokens, self.latent_width)
        start = condition.start  # (B, M, Ns, D)
        if config.rollout_start == "anchor":
            noise = torch.randn(shape, generator=generator, device=z_t.device, dtype=z_t.dtype)
            start = anchor(start, noise, config.alpha)

        def velocity(z: Tensor, s: Tensor) -> Tensor:  # z (B, M, Ns, D), s 0-d
            times = s.to(z.dtype).expand(batch, modes)  # (B, M)
            output = self.velocity_output(z, times, condition)
            return sampler_velocity(output, s, config.target, config.min_remaining)

        final, velocities = integrate(velocity, start, config.num_steps, config.solver)
        return FlowRollout(final=final, velocities=velocities)

    def warp_source(self, inputs: WorldInputs) -> Tensor | PixelSource | None:
        """What the ego-motion warp moves (:meth:`start`): the finer latent grid (``warp_source: latent``), the
        cameras at t (``pixels``), or None (z_t's own cells, or no warp)."""
        if self.warp is None or self.config.warp_source == "grid":
            return None
        batch = inputs.batch
        if self.config.warp_source == "latent":
            return inputs.features.fine_grid(batch.images, sample_keys(batch))  # (B, V, h, w, D)
        return PixelSource(batch.images, inputs.features.encode_frames)

    def terms(self, inputs: WorldInputs, with_flow_loss: bool = True,
              generator: torch.Generator | None = None) -> WorldTerms:
        """L_flow, the rollout's L_rec,n and S_n of every mode (eqs. 10-13), and with teacher-forced conditions
        their L_rec and L_flow instead of the modes' L_flow.

        Args:
            inputs: from :func:`~dynflowdrive.model.world_interface.world_inputs`.
            with_flow_loss: also compute L_flow (training); the diagnostics skip it.
            generator: for L_flow's eps and s and an anchor rollout's eps; None uses the global RNG.
        """
        z_t, z_next, trajectories = inputs.z_t, inputs.z_next, inputs.trajectories
        teacher = inputs.conditions is not None
        source = self.warp_source(inputs)
        condition = self.condition(z_t, trajectories, source)  # projected once, shared by loss and rollout
        flow = (self.flow_loss(z_t, z_next, trajectories, condition, generator)
                if with_flow_loss and not teacher else None)
        rollout = self.rollout(z_t, trajectories, condition, generator=generator)
        with torch.no_grad():
            stability = rollout.stability  # (B, M), eq. 13
        terms = WorldTerms(reconstruction_error(rollout.final, z_next), z_t, z_next, flow, stability, rollout,
                           inputs.change, source=source)
        if teacher:
            conditions, targets = inputs.conditions, inputs.targets
            stored = None  # the teacher-forced trajectories are the same at every visit: their pixel starts are stored
            if isinstance(source, PixelSource):
                stored = inputs.features.warped_starts(sample_keys(inputs.batch), conditions[:, :, self.delta - 1])
            teacher_condition = self.condition(z_t, conditions, source, stored)
            teacher_flow = (self.flow_loss(z_t, targets, conditions, teacher_condition, generator)
                            if with_flow_loss else None)
            teacher_rollout = self.rollout(z_t, conditions, teacher_condition, generator=generator)
            terms.set_teacher(reconstruction_error(teacher_rollout.final, targets), teacher_flow, inputs.alternatives)
        return terms

    def prepare(self, features: FrozenVaeLatents | None, dataset, progress: bool = True) -> None:
        """The stored latents and counterfactual futures (:meth:`WorldModel.prepare`), and with ``warp_source:
        pixels`` and ``loss_modes: gt`` the cameras warped to the teacher-forced trajectories' poses, encoded
        (model/latent_store.py)."""
        super().prepare(features, dataset, progress)
        config = self.config
        folder = self.latent_store(features, dataset)
        if folder is None or self.warp is None or config.warp_source != "pixels" or config.loss_modes != "gt":
            return
        from dynflowdrive.model.latent_store import prepare_warped_starts

        prepare_warped_starts(features, self.warp, dataset, folder, config.counterfactuals, progress=progress)
