"""The velocity field F_theta(x_s, s, h_n) of the flow world model (docs/design.md section 3.4, paper eq. 9).

Two networks on rows of (B*M) sample-modes, both taking the condition h_n projected once per rollout
(:class:`FlowCondition`):

- :class:`VelocityNetwork`, the paper's: a small transformer over the Ns tokens of x_s, modulated by an embedding
  of s (adaptive LayerNorm), with cross-attention to h_n; with ``world_model.trajectory_modulation`` the
  trajectory embedding also shifts and scales every block;
- :class:`ConvVelocityNetwork` (``world_model.field: conv``, beyond the paper, for ``features: grid``): a
  convolution over each camera's latent grid, x_s and lambda_z z_w(t) stacked as channels, and the trajectory
  embedding, the flow time and the camera shifting and scaling every layer (FiLM), so every cell reads the
  trajectory at every layer (docs/world_model.md, the probes).

:class:`~dynflowdrive.model.flow_world_model.FlowWorldModel` owns one of them as ``network``.

Dimensions: B batch, M modes, R = B*M rows, Ns latent tokens, D latent width, W the network's width,
L = Ns + 1 condition tokens, H heads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from dynflowdrive.config import WorldModelConfig


def time_embedding(s: Tensor, dim: int) -> Tensor:
    """Sinusoidal embedding of the flow time s in [0, 1] (scaled by 1000, the diffusion-model recipe).

    Args:
        s: (R,) flow times.
        dim: W, even.
    Returns:
        (R, W).
    """
    half = dim // 2
    frequencies = torch.exp(-math.log(10000.0) * torch.arange(half, device=s.device, dtype=torch.float32) / half)
    angle = 1000.0 * s.float()[:, None] * frequencies  # (R, W/2)
    return torch.cat([angle.sin(), angle.cos()], dim=1)


@dataclass
class FlowCondition:
    """The condition tokens h projected for every cross-attention layer, computed once per rollout.

    Attributes:
        keys_values: per layer, keys and values (B*M, H, L, W/H).
        batch: B.
        modes: M.
        modulation: (B*M, W) the trajectory's share of every block's modulation
            (``world_model.trajectory_modulation``, and always with ``field: conv``), else None.
        context: (B*M, Ns, D) lambda_z z_w(t) per sample-mode for ``field: conv`` (stacked with x_s), else None.
        start: (B, M, Ns, D) where each sample-mode's path begins before the anchor noise
            (``FlowWorldModel.start``), shared by L_flow and the rollout.
    """

    keys_values: list[tuple[Tensor, Tensor]]
    batch: int
    modes: int
    modulation: Tensor | None = None
    context: Tensor | None = None
    start: Tensor | None = None


def _split_heads(x: Tensor, heads: int) -> Tensor:
    """(R, L, W) -> (R, H, L, W/H)."""
    return x.unflatten(-1, (heads, -1)).transpose(1, 2)


def _merge_heads(x: Tensor) -> Tensor:
    """(R, H, L, W/H) -> (R, L, W)."""
    return x.transpose(1, 2).flatten(2)


class ConditionProjection(nn.Module):
    """h (R, L, D) -> the keys and values of every block's cross-attention; called once per rollout."""

    def __init__(self, latent_width: int, width: int, heads: int, layers: int) -> None:
        super().__init__()
        self.heads = heads
        self.input = nn.Linear(latent_width, width)
        self.trajectory_position = nn.Parameter(torch.randn(1, width))  # (1, W) marks the trajectory token
        self.keys_values = nn.ModuleList(nn.Linear(width, 2 * width) for _ in range(layers))

    def forward(self, h: Tensor, latent_position: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Per layer, keys and values (R, H, L, W/H) of the condition tokens h (R, L, D).

        Args:
            h: (R, Ns+1, D) the Ns latent tokens, then the trajectory token.
            latent_position: (Ns, W) the token embedding that x_s tokens share, so token i of x_s finds
                token i of z_w(t) easily.
        Returns:
            Per layer, keys and values (R, H, Ns+1, W/H).
        """
        position = torch.cat([latent_position, self.trajectory_position])  # (Ns+1, W)
        memory = self.input(h) + position  # (R, L, W); no LayerNorm, so lambda_z / lambda_T keep their effect
        projected = []
        for layer in self.keys_values:
            keys, values = layer(memory).chunk(2, dim=-1)  # (R, L, W) each
            projected.append((_split_heads(keys, self.heads), _split_heads(values, self.heads)))
        return projected


class FlowBlock(nn.Module):
    """Self-attention over x_s tokens and an MLP, both modulated by s; cross-attention to projected h."""

    def __init__(self, width: int, heads: int, feedforward: int) -> None:
        super().__init__()
        self.heads = heads
        self.norm_self = nn.LayerNorm(width, elementwise_affine=False)
        self.qkv = nn.Linear(width, 3 * width)
        self.self_out = nn.Linear(width, width)
        self.norm_cross = nn.LayerNorm(width)
        self.cross_query = nn.Linear(width, width)
        self.cross_out = nn.Linear(width, width)
        self.norm_mlp = nn.LayerNorm(width, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(width, feedforward), nn.GELU(), nn.Linear(feedforward, width))
        self.modulation = nn.Linear(width, 4 * width)  # shift and scale of the two modulated norms
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, x: Tensor, time: Tensor, keys_values: tuple[Tensor, Tensor]) -> Tensor:
        """One block.

        Args:
            x: (R, Ns, W) tokens of x_s.
            time: (R, W) embedding of s.
            keys_values: the block's projected condition, (R, H, L, W/H) each.
        Returns:
            (R, Ns, W).
        """
        shift_self, scale_self, shift_mlp, scale_mlp = self.modulation(F.silu(time))[:, None].chunk(4, dim=-1)
        h = self.norm_self(x) * (1 + scale_self) + shift_self
        q, k, v = (_split_heads(t, self.heads) for t in self.qkv(h).chunk(3, dim=-1))  # (R, H, Ns, W/H)
        x = x + self.self_out(_merge_heads(F.scaled_dot_product_attention(q, k, v)))
        query = _split_heads(self.cross_query(self.norm_cross(x)), self.heads)  # (R, H, Ns, W/H)
        x = x + self.cross_out(_merge_heads(F.scaled_dot_product_attention(query, *keys_values)))
        h = self.norm_mlp(x) * (1 + scale_mlp) + shift_mlp
        return x + self.mlp(h)


class VelocityNetwork(nn.Module):
    """F_theta(x_s, s, h) on rows of (B*M) sample-modes, with h already projected."""

    def __init__(self, config: WorldModelConfig, latent_width: int, num_tokens: int) -> None:
        super().__init__()
        width = config.width
        self.input = nn.Linear(latent_width, width)
        self.position = nn.Parameter(torch.randn(num_tokens, width))  # (Ns, W), shared with the condition's z tokens
        self.time = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.condition = ConditionProjection(latent_width, width, config.heads, config.layers)
        self.blocks = nn.ModuleList(FlowBlock(width, config.heads, config.feedforward)
                                    for _ in range(config.layers))
        self.output_norm = nn.LayerNorm(width)
        self.output = nn.Linear(width, latent_width)
        # the trajectory embedding (D) into the modulation of every block, beside the flow time (W)
        self.trajectory_modulation = nn.Linear(latent_width, width) if config.trajectory_modulation else None

    def project(self, h: Tensor, trajectory: Tensor, batch: int, modes: int) -> FlowCondition:
        """The condition of R = batch * modes sample-modes: h (R, Ns+1, D) projected, and the trajectory
        embedding (R, D) into the blocks' modulation with ``trajectory_modulation``."""
        modulation = self.trajectory_modulation(trajectory) if self.trajectory_modulation is not None else None
        return FlowCondition(self.condition(h, self.position), batch, modes, modulation)

    def forward(self, x: Tensor, s: Tensor, condition: FlowCondition) -> Tensor:
        """The network output (displacement or velocity, as trained).

        Args:
            x: (R, Ns, D) x_s.
            s: (R,) flow times.
            condition: from :meth:`project`; its modulation (R, W), when there is one, is added to the time
                embedding that shifts and scales every block.
        Returns:
            (R, Ns, D).
        """
        time = self.time(time_embedding(s, self.position.shape[1]))  # (R, W)
        if condition.modulation is not None:
            time = time + condition.modulation
        tokens = self.input(x) + self.position  # (R, Ns, W)
        for block, keys_values in zip(self.blocks, condition.keys_values, strict=True):
            tokens = block(tokens, time, keys_values)
        return self.output(self.output_norm(tokens))


def _groups(width: int) -> int:
    """GroupNorm groups for ``width`` channels: 8, or the largest divisor of ``width`` below it."""
    return math.gcd(width, 8)


class ConvBlock(nn.Module):
    """A residual block of two 3x3 convolutions over one camera's grid, each after a norm shifted and scaled
    by the block's modulation (FiLM) of the condition vector (flow time, trajectory, camera)."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm_first = nn.GroupNorm(_groups(width), width, affine=False)
        self.first = nn.Conv2d(width, width, 3, padding=1)
        self.norm_second = nn.GroupNorm(_groups(width), width, affine=False)
        self.second = nn.Conv2d(width, width, 3, padding=1)
        self.modulation = nn.Linear(width, 4 * width)

    def forward(self, x: Tensor, condition: Tensor) -> Tensor:
        """x (R*V, W, rows, columns), condition (R*V, W) -> (R*V, W, rows, columns)."""
        shift_first, scale_first, shift_second, scale_second = (
            self.modulation(F.silu(condition))[:, :, None, None].chunk(4, dim=1))  # (R*V, W, 1, 1) each
        h = self.first(F.silu(self.norm_first(x) * (1 + scale_first) + shift_first))
        h = self.second(F.silu(self.norm_second(h) * (1 + scale_second) + shift_second))
        return x + h


class ConvVelocityNetwork(nn.Module):
    """``field: conv``: F_theta(x_s, s, z_w(t), T) as a convolution over each camera's latent grid, rows of
    (B*M) sample-modes; ``layers`` residual blocks of ``width`` channels, FiLM-modulated by the flow time, the
    trajectory embedding and the camera."""

    def __init__(self, config: WorldModelConfig, latent_width: int, num_tokens: int) -> None:
        super().__init__()
        rows, columns = config.grid
        if num_tokens % (rows * columns):
            raise ValueError(f"world_model.field conv needs Ns = cameras x grid cells, got Ns={num_tokens} for "
                             f"grid {list(config.grid)}")
        width = config.width
        self.views, self.grid = num_tokens // (rows * columns), (rows, columns)
        self.input = nn.Conv2d(2 * latent_width, width, 1)  # x_s and lambda_z z_w(t), stacked per cell
        self.time = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.trajectory = nn.Linear(latent_width, width)
        self.view = nn.Parameter(0.02 * torch.randn(self.views, width))  # (V, W)
        self.blocks = nn.ModuleList(ConvBlock(width) for _ in range(config.layers))
        self.output_norm = nn.GroupNorm(_groups(width), width)
        self.output = nn.Conv2d(width, latent_width, 3, padding=1)

    def _images(self, tokens: Tensor) -> Tensor:
        """(R, V*rows*columns, D) view-major, row-major -> (R*V, D, rows, columns)."""
        return tokens.unflatten(1, (self.views, *self.grid)).flatten(0, 1).permute(0, 3, 1, 2)

    def project(self, h: Tensor, trajectory: Tensor, batch: int, modes: int) -> FlowCondition:
        """The condition of R = batch * modes sample-modes: the latent tokens of h (R, Ns+1, D) as the context
        stacked with x_s, the trajectory embedding (R, D) into every block's modulation."""
        return FlowCondition([], batch, modes, self.trajectory(trajectory), h[:, :-1])

    def forward(self, x: Tensor, s: Tensor, condition: FlowCondition) -> Tensor:
        """The network output (displacement or velocity, as trained).

        Args:
            x: (R, Ns, D) x_s.
            s: (R,) flow times.
            condition: from :meth:`project`.
        Returns:
            (R, Ns, D).
        """
        rows = x.shape[0]
        vector = self.time(time_embedding(s, self.view.shape[1])) + condition.modulation  # (R, W)
        vector = (vector[:, None] + self.view).flatten(0, 1)  # (R*V, W)
        h = self.input(torch.cat([self._images(x), self._images(condition.context)], dim=1))  # (R*V, W, r, c)
        for block in self.blocks:
            h = block(h, vector)
        out = self.output(F.silu(self.output_norm(h)))  # (R*V, D, rows, columns)
        return out.permute(0, 2, 3, 1).reshape(rows, -1, out.shape[1])
