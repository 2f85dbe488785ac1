"""Camera-aware positional embeddings of the per-view feature cells (docs/design.md section 3.1).

Two readings, switched by ``model.positional``:

- ``sine``: a learned embedding per camera plus a fixed 2D sine embedding of the cell's place in the image;
- ``rays``: the cell's viewing ray in the ego frame (direction from the intrinsics and the extrinsic
  rotation, origin from the extrinsic translation), Fourier-encoded and mapped to D by an MLP, in the
  spirit of PETR's 3D position embedding; it knows the rig's geometry, not just the camera index.

Dimensions: B batch, V views, h x w feature cells per view, D width. Frames: camera x right, y down,
z forward; ego x forward, y left, z up; metres.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def sine_embedding_2d(height: int, width: int, dim: int, temperature: float = 10000.0,
                      device: torch.device | str | None = None) -> Tensor:
    """Fixed 2D sine embedding of an h x w grid (the DETR recipe).

    The cell centres' normalised coordinates (row + 0.5) / h and (col + 0.5) / w, scaled by 2 pi, each get
    dim / 4 frequencies of sine and cosine: [sin(y f), cos(y f), sin(x f), cos(x f)].

    Args:
        height: h cells.
        width: w cells.
        dim: D, a multiple of 4.
        temperature: the longest wavelength's base.
        device: where to compute it (on a GPU: made there, no host copy and no sync).
    Returns:
        (h * w, D), row-major over the grid.
    """
    if dim % 4 != 0:
        raise ValueError(f"dim must be a multiple of 4, got {dim}")
    quarter = dim // 4
    frequencies = temperature ** (-torch.arange(quarter, dtype=torch.float32, device=device) / quarter)  # (D/4,)
    ys = (torch.arange(height, dtype=torch.float32, device=device) + 0.5) / height * 2 * math.pi
    xs = (torch.arange(width, dtype=torch.float32, device=device) + 0.5) / width * 2 * math.pi
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")  # (h, w) each
    angle_y = grid_y.reshape(-1, 1) * frequencies  # (h*w, D/4)
    angle_x = grid_x.reshape(-1, 1) * frequencies
    return torch.cat([angle_y.sin(), angle_y.cos(), angle_x.sin(), angle_x.cos()], dim=1)  # (h*w, D)


def _check_calibration(intrinsics: Tensor, extrinsics: Tensor) -> None:
    if intrinsics.ndim != 4 or intrinsics.shape[-2:] != (3, 3):
        raise ValueError(f"intrinsics must be (B, V, 3, 3), got {tuple(intrinsics.shape)}")
    if extrinsics.shape != (*intrinsics.shape[:2], 4, 4):
        raise ValueError(f"extrinsics must be (B, V, 4, 4) like intrinsics, got {tuple(extrinsics.shape)}")


def ray_directions(intrinsics: Tensor, extrinsics: Tensor, grid: tuple[int, int],
                   image_size: tuple[int, int]) -> Tensor:
    """Unit viewing rays, in the ego frame, through the centres of an h x w grid of feature cells.

    Cell (i, j) covers pixels around u = (j + 0.5) W / w, v = (i + 0.5) H / h; its ray is
    R K^-1 [u, v, 1] normalised, with R the camera-to-ego rotation.

    Args:
        intrinsics: (B, V, 3, 3) pinhole matrices in pixels of the H x W image.
        extrinsics: (B, V, 4, 4) camera-to-ego transforms.
        grid: (h, w) feature cells.
        image_size: (H, W) pixels.
    Returns:
        (B, V, h * w, 3) unit directions, row-major over the grid.
    """
    _check_calibration(intrinsics, extrinsics)
    (h, w), (height, width) = grid, image_size
    device, dtype = intrinsics.device, intrinsics.dtype
    v = (torch.arange(h, device=device, dtype=dtype) + 0.5) * (height / h)
    u = (torch.arange(w, device=device, dtype=dtype) + 0.5) * (width / w)
    grid_v, grid_u = torch.meshgrid(v, u, indexing="ij")  # (h, w) each
    pixels = torch.stack([grid_u, grid_v, torch.ones_like(grid_u)], dim=-1).reshape(-1, 3)  # (h*w, 3)
    rays_camera = torch.einsum("bvij,nj->bvni", torch.linalg.inv(intrinsics), pixels)  # (B, V, h*w, 3)
    rays_ego = torch.einsum("bvij,bvnj->bvni", extrinsics[..., :3, :3], rays_camera)
    return rays_ego / rays_ego.norm(dim=-1, keepdim=True)


def fourier_features(x: Tensor, num_frequencies: int) -> Tensor:
    """[x, sin(2^k pi x), cos(2^k pi x)] for k < num_frequencies, on the last axis.

    Args:
        x: (..., F) values of order one.
        num_frequencies: K octaves.
    Returns:
        (..., F * (1 + 2K)).
    """
    scales = math.pi * 2.0 ** torch.arange(num_frequencies, device=x.device, dtype=x.dtype)  # (K,)
    angles = (x.unsqueeze(-1) * scales).flatten(-2)  # (..., F*K)
    return torch.cat([x, angles.sin(), angles.cos()], dim=-1)


class CameraSineEmbedding(nn.Module):
    """A learned vector per camera index plus the fixed 2D sine embedding of the cell."""

    def __init__(self, width: int, max_views: int) -> None:
        super().__init__()
        self.width = width
        self.camera = nn.Embedding(max_views, width)

    def forward(self, intrinsics: Tensor, extrinsics: Tensor, grid: tuple[int, int],
                image_size: tuple[int, int]) -> Tensor:
        """Embeddings (B, V, h * w, D) of every cell of every view; the calibration only sets B and V."""
        _check_calibration(intrinsics, extrinsics)
        batch, views = intrinsics.shape[:2]
        if views > self.camera.num_embeddings:
            raise ValueError(f"{views} views exceed model.max_views={self.camera.num_embeddings}")
        sine = sine_embedding_2d(*grid, self.width, device=self.camera.weight.device)  # (h*w, D)
        camera = self.camera.weight[:views]  # (V, D)
        embedding = camera[:, None, :] + sine[None, :, :]  # (V, h*w, D)
        return embedding.expand(batch, -1, -1, -1)  # (B, V, h*w, D)


class RayEmbedding(nn.Module):
    """MLP over Fourier features of each cell's ray direction and the camera's position in the ego frame."""

    NUM_FREQUENCIES = 4
    POSITION_SCALE = 2.0  # metres; camera offsets on a car are a few metres

    def __init__(self, width: int) -> None:
        super().__init__()
        inputs = 6 * (1 + 2 * self.NUM_FREQUENCIES)
        self.mlp = nn.Sequential(nn.Linear(inputs, width), nn.ReLU(), nn.Linear(width, width))

    def forward(self, intrinsics: Tensor, extrinsics: Tensor, grid: tuple[int, int],
                image_size: tuple[int, int]) -> Tensor:
        """Embeddings (B, V, h * w, D) from the calibration (B, V, 3, 3) and (B, V, 4, 4)."""
        directions = ray_directions(intrinsics, extrinsics, grid, image_size)  # (B, V, h*w, 3)
        origins = extrinsics[..., :3, 3] / self.POSITION_SCALE  # (B, V, 3)
        origins = origins[:, :, None, :].expand_as(directions)  # (B, V, h*w, 3)
        rays = torch.cat([directions, origins], dim=-1)  # (B, V, h*w, 6)
        return self.mlp(fourier_features(rays, self.NUM_FREQUENCIES))


def build_positional(kind: str, width: int, max_views: int) -> CameraSineEmbedding | RayEmbedding:
    """The positional embedding for ``model.positional``: "sine" or "rays"."""
    if kind == "sine":
        return CameraSineEmbedding(width, max_views)
    if kind == "rays":
        return RayEmbedding(width)
    raise ValueError(f"unknown positional embedding {kind!r}; valid: 'sine', 'rays'")
