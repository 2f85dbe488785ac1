"""The static latent world model, the LAW-style baseline (docs/design.md section 3.5).

One-shot regression of the next world latent under each candidate trajectory:
z_hat(t+1) = z_w(t) + Transformer([z_w(t) tokens, TrajEmb(T_n)]), trained with L_rec only. The residual
form is our choice: an untrained model predicts "nothing changes", the same start as the flow's rollout
from z_w(t). Batched over modes: every sample-mode is one row of a (B*M)-batch. It gives L_rec,n only: no L_flow,
no stability (model/world_interface.py).

Dimensions: B batch, M modes, T waypoints, Ns latent tokens, D latent width, W the transformer's width.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dynflowdrive.config import Config, WorldModelConfig
from dynflowdrive.model.trajectory_embedding import TrajectoryEmbedding, check_trajectories
from dynflowdrive.model.world_interface import WorldInputs, WorldModel, WorldTerms, latent_tokens
from dynflowdrive.selection import reconstruction_error


class StaticWorldModel(WorldModel):
    """z_w(t) and a trajectory -> z_hat(t+1) in one transformer pass."""

    def __init__(self, config: WorldModelConfig, latent_width: int, num_tokens: int, num_future: int) -> None:
        """Build the model.

        Args:
            config: the world_model section (width, layers, heads, feedforward, trajectory_scale).
            latent_width: D of the world latent.
            num_tokens: Ns tokens of the world latent.
            num_future: T waypoints.
        """
        super().__init__()
        self.config = config
        width = config.width
        self.latent_width, self.num_tokens, self.num_future = latent_width, num_tokens, num_future
        self.trajectory_embedding = TrajectoryEmbedding(num_future, width, width, config.trajectory_scale)
        self.input = nn.Linear(latent_width, width)
        self.position = nn.Parameter(torch.randn(num_tokens + 1, width) * 0.02)  # (Ns+1, W): z tokens, T token
        layer = nn.TransformerEncoderLayer(width, config.heads, dim_feedforward=config.feedforward, dropout=0.0,
                                           batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, config.layers, norm=nn.LayerNorm(width),
                                                 enable_nested_tensor=False)
        self.output = nn.Linear(width, latent_width)
        nn.init.zeros_(self.output.weight)  # start from z_hat = z_w(t)
        nn.init.zeros_(self.output.bias)

    def forward(self, z_t: Tensor, trajectories: Tensor) -> Tensor:
        """Predict the next world latent per mode.

        Args:
            z_t: (B, Ns, D) current world latent.
            trajectories: (B, M, T, 3) candidate trajectories, metres / radians.
        Returns:
            (B, M, Ns, D) z_hat(t+1); compare with z_w(t+1) by ``selection.reconstruction_error``.
        """
        if z_t.ndim != 3 or z_t.shape[1:] != (self.num_tokens, self.latent_width):
            raise ValueError(f"z_t must be (B, Ns, D) = (B, {self.num_tokens}, {self.latent_width}), "
                             f"got {tuple(z_t.shape)}")
        check_trajectories(trajectories, z_t.shape[0], self.num_future)
        batch, modes = trajectories.shape[:2]
        latent = self.input(z_t)[:, None].expand(-1, modes, -1, -1)  # (B, M, Ns, W)
        trajectory = self.trajectory_embedding(trajectories)[:, :, None].to(latent.dtype)  # (B, M, 1, W)
        tokens = torch.cat([latent, trajectory], dim=2) + self.position  # (B, M, Ns+1, W)
        encoded = self.transformer(tokens.flatten(0, 1))  # (B*M, Ns+1, W)
        change = self.output(encoded[:, : self.num_tokens]).reshape(batch, modes, self.num_tokens, -1)
        return z_t[:, None] + change  # (B, M, Ns, D)

    @classmethod
    def from_config(cls, config: Config) -> StaticWorldModel:
        """The static world model of a run (:meth:`WorldModel.from_config`)."""
        return cls(config.world_model, config.model.width, latent_tokens(config), config.data.num_future)

    def terms(self, inputs: WorldInputs, with_flow_loss: bool = True,
              generator: torch.Generator | None = None) -> WorldTerms:
        """L_rec,n of every mode, and with teacher-forced conditions theirs (no noise: ``generator`` is unused)."""
        predicted = self(inputs.z_t, inputs.trajectories)  # (B, M, Ns, D)
        terms = WorldTerms(reconstruction_error(predicted, inputs.z_next), inputs.z_t, inputs.z_next,
                           change=inputs.change)
        if inputs.conditions is not None:
            teacher = reconstruction_error(self(inputs.z_t, inputs.conditions), inputs.targets)  # (B, 1 [+ A])
            terms.set_teacher(teacher, None, inputs.alternatives)
        return terms
