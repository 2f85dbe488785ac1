"""The training-time world model of a checkpoint, loaded for diagnostics, with its per-mode world terms.

:class:`FlowWorld` runs the same function training runs (``train.world_terms``), so the n* it reports is
training's n*; ``viz.figures`` draws it and ``evaluation.world_health`` measures it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from dynflowdrive.config import Config
from dynflowdrive.data.sample import Batch
from dynflowdrive.losses import trajectory_distance
from dynflowdrive.model.planner import Planner, PlannerOutput


@dataclass
class FlowModes:
    """The flow world model's view of one sample's M modes.

    Attributes:
        stability: (M,) S_n, radians.
        l2: (M,) mean L2 to the GT, metres.
        winner: n*, the mode the run's selection criterion picks (the score head's training target).
        path: (M, K+1, Ns*D) latent rollout per mode.
        target: (Ns*D,) z_w(t+delta), or None when the sample has no frame at t+delta.
        reconstruction: (M,) L_rec,n of the rollout against z_w(t+delta).
        change: ||z_w(t+delta) - z_w(t)||^2 over the spread of z_w(t) across its tokens, or None as for target.
    """

    stability: np.ndarray
    l2: np.ndarray
    winner: int
    path: np.ndarray
    target: np.ndarray | None
    reconstruction: np.ndarray | None = None
    change: float | None = None


@dataclass
class FlowWorld:
    """The world features and flow world model of a training run, rebuilt for diagnostics."""

    features: nn.Module | None
    world_model: nn.Module
    config: Config

    @torch.inference_mode()
    def modes(self, batch: Batch, output: PlannerOutput, planner: Planner) -> FlowModes:
        """Rollout, stability and criterion winner of every mode of a one-sample batch."""
        from dynflowdrive.train.world_terms import selected_modes, world_terms

        generator = torch.Generator().manual_seed(self.config.seed)  # anchor noise with rollout_start: anchor
        terms = world_terms(self.world_model, self.features, self.config, batch, output, planner.encoder,
                            with_flow_loss=False, generator=generator)
        winner, _ = selected_modes(self.config, batch, output, terms)
        gt, mask = batch.gt_trajectory, batch.gt_trajectory_mask
        path = rollout_path(terms.rollout.final, terms.rollout.velocities)[:, 0]  # (K+1, M, Ns, D)
        valid = bool(batch.next_valid[0])
        return FlowModes(stability=terms.stability[0].numpy(),
                         l2=trajectory_distance(output.trajectories, gt, mask)[0].numpy(),
                         winner=int(winner[0]), path=path.transpose(0, 1).flatten(2).numpy(),
                         target=terms.z_next[0].flatten().numpy() if valid else None,
                         reconstruction=terms.reconstruction[0].numpy(),
                         change=float(terms.change) if valid else None)


def check_world_files(checkpoint: str | Path) -> None:
    """Refuse, before anything is written, a checkpoint whose flow world :func:`load_flow_world` would read from
    other files than its sidecar binds: the ``NAME.world.safetensors`` beside it and, where both are there, the
    VAE (a missing one is :func:`load_flow_world`'s to name). Nothing is built.

    Raises:
        CheckpointError: one line naming the file and the sidecar.
    """
    from dynflowdrive.model.world_models import WORLD_MODELS
    from dynflowdrive.train.bound_files import bound_path, world_weights_of
    from dynflowdrive.train.checkpoint import checkpoint_config, checkpoint_paths, checkpoint_record, world_weights_path

    record, sidecar = checkpoint_record(checkpoint), checkpoint_paths(checkpoint)[1]
    if not getattr(WORLD_MODELS.get(checkpoint_config(checkpoint, record).world_model.kind), "gives_stability", False):
        return  # no flow world is read
    if world_weights_of(record, sidecar, world_weights_path(checkpoint)) is not None:
        bound_path(record, "vae", sidecar, missing_ok=True)


def load_flow_world(checkpoint: str | Path, config: Config) -> tuple[FlowWorld | None, str | None]:
    """The run's flow world model from ``NAME.world.safetensors``, or None and why not.

    The diagnostics read S_n and the rollout: a world model that declares ``gives_stability``
    (model/world_interface.py). The world weights and the frozen VAE are the files the checkpoint's sidecar
    binds (``train/bound_files.py``), the VAE read from where the run read it, wherever this runs.

    Raises:
        CheckpointError: the world weights or the VAE are not the files the sidecar records.
    """
    from dynflowdrive.model.world_features import build_world_features
    from dynflowdrive.model.world_models import WORLD_MODELS, world_model_of

    world, model = config.world_model, config.model
    if not getattr(WORLD_MODELS.get(world.kind), "gives_stability", False):
        return None, (f"no flow diagnostics: the checkpoint's world_model.kind is {world.kind!r}, which gives no "
                      "stability S_n (its terms hold no rollout)")
    from dynflowdrive.train.bound_files import bound_config
    from dynflowdrive.train.checkpoint import (
        FROZEN_VAE_PREFIX,
        checkpoint_paths,
        checkpoint_record,
        read_world_weights,
        world_weights_path,
    )

    path = world_weights_path(checkpoint)
    state = read_world_weights(checkpoint)
    if state is None:
        return None, (f"no flow diagnostics: {path} does not exist (the planner checkpoint holds only the "
                      "inference model; training with a world model writes its weights to that file)")
    try:  # the VAE the run read (a missing one is a note; another one is refused)
        config = bound_config(checkpoint_record(checkpoint), config, checkpoint_paths(checkpoint)[1], ("vae",))
        features = build_world_features(config.world_model, config.vae, model.width, model.max_views, config.seed)
    except (FileNotFoundError, OSError) as error:
        return None, f"no flow diagnostics: the frozen VAE cannot be rebuilt ({error})"
    world_model = world_model_of(config)
    parts = nn.ModuleDict({"world_model": world_model} | ({"world_features": features} if features else {}))
    missing, unexpected = parts.load_state_dict(state, strict=False)
    missing = [name for name in missing if not name.startswith(FROZEN_VAE_PREFIX)]
    if missing or unexpected:
        return None, (f"no flow diagnostics: {path} does not fit the checkpoint's config "
                      f"({len(missing)} missing, {len(unexpected)} unexpected weights)")
    return FlowWorld(features, world_model.eval(), config), None


def rollout_path(final: Tensor, velocities: Tensor) -> Tensor:
    """The latents z_0..z_K of a K-step rollout on the grid s_k = k/K, rebuilt from its end and its velocities.

    z_k = z_K - (1/K) sum_{j >= k} v_j: exact for Euler (eq. 12) and for the torchdiffeq solvers, whose kept
    velocity is the mean over each step (``flow/euler.py``).

    Args:
        final: (*batch, ...) z_K.
        velocities: (K, *batch, ...).
    Returns:
        (K+1, *batch, ...).
    """
    if velocities.shape[1:] != final.shape:
        raise ValueError(f"velocities must be (K, *final.shape) = (K, {', '.join(map(str, final.shape))}), "
                         f"got {tuple(velocities.shape)}")
    remaining = velocities.flip(0).cumsum(0).flip(0) / velocities.shape[0]  # (K, ...): sum over j >= k
    return torch.cat([final[None] - remaining, final[None]])
