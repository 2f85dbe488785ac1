"""Scene encoder: surround images -> learnable scene queries (docs/design.md section 3.1, paper eq. 1).

Each view goes through the backbone and a 1x1 projection to D, gets its camera-aware positional
embedding, and the Ns learnable scene queries cross-attend to the cells of all views together:
Q_scene = CrossAttn(Q_scene, F_pv), a few layers (each also with self-attention and an MLP). With
``model.lidar`` the memory also holds the LiDAR BEV tokens (``model/lidar_encoder.py``, NavSim setting).

Dimensions: B batch, V views, H x W pixels, h x w feature cells, Ns scene queries, D width.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dynflowdrive.config import ModelConfig
from dynflowdrive.model.backbone import IMAGE_MEAN, IMAGE_STD, build_backbone
from dynflowdrive.model.lidar_encoder import LidarEncoder
from dynflowdrive.model.positional import build_positional


def attention_stack(config: ModelConfig, num_layers: int) -> nn.TransformerDecoder:
    """Pre-norm layers of self-attention, cross-attention to a memory, and an MLP, with a final LayerNorm."""
    layer = nn.TransformerDecoderLayer(config.width, config.heads, dim_feedforward=config.feedforward,
                                       dropout=config.dropout, batch_first=True, norm_first=True)
    return nn.TransformerDecoder(layer, num_layers, norm=nn.LayerNorm(config.width))


def normalise_images(images: Tensor) -> Tensor:
    """uint8 images (..., 3, H, W) -> float, scaled to [0, 1] and standardised with the ImageNet statistics."""
    # non_blocking: a blocking host-to-GPU copy would wait for all queued work (a sync in every forward)
    mean = torch.tensor(IMAGE_MEAN).view(3, 1, 1).to(images.device, non_blocking=True)
    std = torch.tensor(IMAGE_STD).view(3, 1, 1).to(images.device, non_blocking=True)
    return (images.float() / 255.0 - mean) / std


class SceneEncoder(nn.Module):
    """Backbone per view, positional embedding, Ns scene queries cross-attending to all views."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.history = config.history
        self.backbone = build_backbone(config.backbone, config.backbone_weights, 6 if config.history else 3)
        self.projection = nn.Conv2d(self.backbone.out_channels, config.width, kernel_size=1)
        # Unit-scale content next to the unit-scale positional embedding, so that attention can find a
        # view's salient cells by what they show, not only by where they are.
        self.token_norm = nn.LayerNorm(config.width)
        self.positional = build_positional(config.positional, config.width, config.max_views)
        self.scene_queries = nn.Parameter(torch.randn(config.scene_queries, config.width) * 0.02)  # (Ns, D)
        self.layers = attention_stack(config, config.encoder_layers)
        self.lidar = LidarEncoder(config) if config.lidar else None
        self.frozen_trunk = bool(config.trunk)  # model.trunk: backbone and projection fixed (model/trunk_store.py)
        if self.frozen_trunk:
            self.backbone.requires_grad_(False)
            self.projection.requires_grad_(False)
        # sample token -> (V, D, h, w) trunk features, filled by model/trunk_store.py for training; not state
        self.feature_cache: dict[str, Tensor] = {}

    def train(self, mode: bool = True) -> SceneEncoder:
        """Train or eval mode; a frozen trunk stays in eval mode (a ResNet's batch statistics stay fixed)."""
        super().train(mode)
        if self.frozen_trunk:
            self.backbone.eval()
        return self

    def trunk(self, images: Tensor, prev_images: Tensor | None = None) -> Tensor:
        """Backbone and projection of each view, (B, V, D, h, w) (see :meth:`view_features` for the inputs)."""
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, V, 3, H, W), got {tuple(images.shape)}")
        if (prev_images is not None) != self.history:
            raise ValueError("prev_images must be given exactly when model.history is true "
                             f"(model.history={self.history})")
        flat = normalise_images(images.flatten(0, 1))  # (B*V, 3, H, W)
        if prev_images is not None:
            if prev_images.shape != images.shape:
                raise ValueError(f"prev_images must be {tuple(images.shape)} like images, got "
                                 f"{tuple(prev_images.shape)}")
            flat = torch.cat([flat, flat - normalise_images(prev_images.flatten(0, 1))], dim=1)  # (B*V, 6, H, W)
        features = self.projection(self.backbone(flat))  # (B*V, D, h, w)
        return features.unflatten(0, images.shape[:2])

    def cached_trunk(self, tokens: list[str]) -> Tensor | None:
        """(B, V, D, h, w) trunk features of the samples ``tokens`` from :attr:`feature_cache`, or None unless it
        holds every one of them."""
        if not tokens or not all(token in self.feature_cache for token in tokens):
            return None
        return torch.stack([self.feature_cache[token] for token in tokens])

    def view_features(self, images: Tensor, intrinsics: Tensor, extrinsics: Tensor,
                      prev_images: Tensor | None = None, trunk_features: Tensor | None = None) -> Tensor:
        """Per-view features with their positional embedding, F_pv.

        Args:
            images: (B, V, 3, H, W) uint8.
            intrinsics: (B, V, 3, 3).
            extrinsics: (B, V, 4, 4) camera-to-ego.
            prev_images: (B, V, 3, H, W) uint8 one key frame earlier, given exactly when model.history is
                true; the backbone then sees each view and its change since then (early fusion: motion
                shows up at full resolution, and the ego speed becomes observable).
            trunk_features: (B, V, D, h, w) what :meth:`trunk` gives for these images (the frozen trunk's cache),
                used in its place.
        Returns:
            (B, V * h * w, D) tokens, view-major.
        """
        if trunk_features is None:
            trunk_features = self.trunk(images, prev_images)  # (B, V, D, h, w); checks the images
        elif trunk_features.ndim != 5 or trunk_features.shape[:2] != images.shape[:2]:
            raise ValueError(f"trunk_features must be (B, V, D, h, w) with the images' B, V = "
                             f"{tuple(images.shape[:2])}, got {tuple(trunk_features.shape)}")
        batch, views, _, height, width = images.shape
        features = trunk_features.flatten(0, 1)  # (B*V, D, h, w)
        grid = tuple(features.shape[-2:])
        tokens = self.token_norm(features.flatten(2).transpose(1, 2))  # (B*V, h*w, D)
        tokens = tokens.reshape(batch, views, -1, tokens.shape[-1])  # (B, V, h*w, D)
        tokens = tokens + self.positional(intrinsics, extrinsics, grid, (height, width))
        return tokens.flatten(1, 2)  # (B, V*h*w, D)

    def forward(self, images: Tensor, intrinsics: Tensor, extrinsics: Tensor,
                prev_images: Tensor | None = None, lidar_bev: Tensor | None = None,
                trunk_features: Tensor | None = None) -> Tensor:
        """Scene queries Q_scene (B, Ns, D).

        Args:
            images: (B, V, 3, H, W) uint8.
            intrinsics: (B, V, 3, 3).
            extrinsics: (B, V, 4, 4) camera-to-ego.
            prev_images: (B, V, 3, H, W) uint8, exactly when model.history is true.
            lidar_bev: (B, C, Hb, Wb) LiDAR raster, exactly when model.lidar is true.
            trunk_features: (B, V, D, h, w) the trunk's features of these images, or None to compute them.
        """
        if (lidar_bev is not None) != (self.lidar is not None):
            raise ValueError("lidar_bev must be given exactly when model.lidar is true "
                             f"(model.lidar={self.lidar is not None})")
        memory = self.view_features(images, intrinsics, extrinsics, prev_images, trunk_features)  # (B, V*h*w, D)
        if self.lidar is not None:
            memory = torch.cat([memory, self.lidar(lidar_bev)], dim=1)  # (B, V*h*w + hb*wb, D)
        queries = self.scene_queries.expand(memory.shape[0], -1, -1)  # (B, Ns, D)
        return self.layers(queries, memory)
