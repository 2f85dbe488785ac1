"""Flow stability: the mean angle between successive velocity directions (docs/design.md section 4, paper eq. 13).

u_k = v_k / ||v_k|| with the norm over all of a sample's tokens and channels, and
S = 1/(K-1) sum_{k=2..K} arccos(clamp(u_k . u_{k-1}, -1, 1)), in radians; S = 0 when K = 1 (no angle).
A smaller S is a smoother, more consistent latent evolution. A zero velocity has no direction: its u is
the zero vector, so its angle to any neighbour is pi/2.
"""

from __future__ import annotations

import torch
from torch import Tensor

EPS = 1e-12  # below this norm a velocity counts as zero


def stability(velocities: Tensor, batch_dims: int = 1) -> Tensor:
    """Mean angle between successive velocities of each rollout.

    The selection reads it without gradient; arccos has an infinite slope at exactly parallel steps.

    Args:
        velocities: (K, *batch, ...) the K velocities of each rollout; the ``batch_dims`` dimensions after K
            index rollouts (e.g. (K, B, N, D) with batch_dims=1, or (K, B, M, N, D) with batch_dims=2), the
            rest (tokens and channels) are flattened into one direction vector.
        batch_dims: how many dimensions after K index rollouts, >= 0.
    Returns:
        (*batch) angles in radians, in [0, pi].
    """
    if batch_dims < 0 or velocities.ndim < batch_dims + 1:
        raise ValueError(f"velocities must be (K, *batch, ...) with {batch_dims} batch dimension(s), "
                         f"got {tuple(velocities.shape)}")
    steps, batch = velocities.shape[0], velocities.shape[1:1 + batch_dims]
    flat = velocities.reshape(steps, *batch, -1).float()  # (K, *batch, N*D)
    if steps == 1:
        return flat.new_zeros(batch)
    unit = flat / flat.norm(dim=-1, keepdim=True).clamp(min=EPS)  # (K, *batch, N*D)
    cosine = (unit[1:] * unit[:-1]).sum(dim=-1).clamp(-1.0, 1.0)  # (K-1, *batch)
    return torch.arccos(cosine).mean(dim=0)

