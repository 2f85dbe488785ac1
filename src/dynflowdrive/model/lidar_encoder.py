"""LiDAR BEV branch of the NavSim setting: the raster becomes extra tokens for the scene queries.

TransFuser-like but small: four stride-2 convolutions turn the (C, Hb, Wb) histogram into an
(Hb/16) x (Wb/16) grid (128 x 128 cells over +-32 m give 8 x 8 tokens of 8 m, TransFuser's BEV grid), a
1x1 projection maps the cells to D, and each token gets its own positional embedding: the fixed 2D sine
embedding of its BEV cell plus a learned LiDAR vector, so that attention can tell LiDAR tokens from
camera tokens (whose sine embedding runs over image cells). The scene queries cross-attend to camera and
LiDAR tokens together (``scene_encoder.SceneEncoder``): fusion by attention, not TransFuser's
multi-scale feature exchange.

Dimensions: B batch, C raster channels, Hb x Wb raster cells, hb x wb token cells, D width. The raster's
row 0 is the front (+x), column 0 the left (+y), ego frame at t (``data.synthetic.lidar.lidar_bev``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dynflowdrive.config import ModelConfig
from dynflowdrive.model.backbone import _conv
from dynflowdrive.model.positional import sine_embedding_2d

LIDAR_STRIDE = 16  # raster cells per token side
LIDAR_WIDTHS = (32, 64, 128, 128)  # channels of the four stride-2 convolutions


class LidarEncoder(nn.Module):
    """Small CNN over ``lidar_bev`` -> (B, hb * wb, D) tokens with their positional embedding."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.in_channels = config.lidar_channels
        layers, channels = [], config.lidar_channels
        for width in LIDAR_WIDTHS:
            layers += _conv(channels, width, 2)
            channels = width
        self.body = nn.Sequential(*layers)
        self.projection = nn.Conv2d(channels, config.width, kernel_size=1)
        self.token_norm = nn.LayerNorm(config.width)
        self.modality = nn.Parameter(torch.randn(config.width) * 0.02)  # (D,) marks LiDAR tokens

    def forward(self, lidar_bev: Tensor) -> Tensor:
        """LiDAR tokens.

        Args:
            lidar_bev: (B, C, Hb, Wb) float raster, Hb and Wb multiples of 16.
        Returns:
            (B, hb * wb, D) tokens, row-major over the BEV grid.
        """
        if lidar_bev.ndim != 4 or lidar_bev.shape[1] != self.in_channels:
            raise ValueError(f"lidar_bev must be (B, {self.in_channels}, Hb, Wb) (model.lidar_channels="
                             f"{self.in_channels}), got {tuple(lidar_bev.shape)}")
        if lidar_bev.shape[2] % LIDAR_STRIDE or lidar_bev.shape[3] % LIDAR_STRIDE:
            raise ValueError(f"lidar_bev cells per side must be multiples of {LIDAR_STRIDE}, "
                             f"got {tuple(lidar_bev.shape[2:])}")
        features = self.projection(self.body(lidar_bev.float()))  # (B, D, hb, wb)
        grid = tuple(features.shape[-2:])
        tokens = self.token_norm(features.flatten(2).transpose(1, 2))  # (B, hb*wb, D)
        position = sine_embedding_2d(*grid, tokens.shape[-1]).to(tokens) + self.modality  # (hb*wb, D)
        return tokens + position
