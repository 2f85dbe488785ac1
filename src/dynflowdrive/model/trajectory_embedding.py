"""TrajEmb: an MLP over a candidate trajectory's waypoints, the world models' trajectory condition.

Both latent world models (flow and static) read each mode's trajectory through it (docs/design.md section 3.4,
paper eq. 8). The (x, y) waypoints are divided by ``trajectory_scale`` metres first, yaw stays in radians,
so the MLP sees values of order one.

Dimensions: B batch, M modes, T waypoints, D the latent width.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def check_trajectories(trajectories: Tensor, batch: int, num_future: int) -> None:
    """Raise a ValueError unless ``trajectories`` is (B, M, T, 3) with the given B and T."""
    if trajectories.ndim != 4 or trajectories.shape[0] != batch or trajectories.shape[2:] != (num_future, 3):
        raise ValueError(f"trajectories must be (B, M, T, 3) with B={batch}, T={num_future}, "
                         f"got {tuple(trajectories.shape)}")


class TrajectoryEmbedding(nn.Module):
    """(B, M, T, 3) poses -> (B, M, D) one token per mode."""

    def __init__(self, num_future: int, hidden: int, out_width: int, trajectory_scale: float) -> None:
        """Build the MLP.

        Args:
            num_future: T waypoints.
            hidden: hidden width.
            out_width: D of the output token.
            trajectory_scale: metres per unit of x and y.
        """
        super().__init__()
        self.num_future = num_future
        self.register_buffer("unit", torch.tensor([trajectory_scale, trajectory_scale, 1.0]), persistent=False)
        self.mlp = nn.Sequential(nn.Linear(num_future * 3, hidden), nn.GELU(), nn.Linear(hidden, hidden),
                                 nn.GELU(), nn.Linear(hidden, out_width))

    def forward(self, trajectories: Tensor) -> Tensor:
        """Embed each mode.

        Args:
            trajectories: (B, M, T, 3) poses (x, y, yaw), metres / radians, ego frame at t.
        Returns:
            (B, M, D).
        """
        check_trajectories(trajectories, trajectories.shape[0], self.num_future)
        scaled = trajectories.float() / self.unit  # (B, M, T, 3)
        return self.mlp(scaled.flatten(2))  # (B, M, T*3) -> (B, M, D)
