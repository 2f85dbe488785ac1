"""World features z_w for the latent world models (docs/design.md section 3.3, paper eqs. 4-5).

``features: vae`` (the paper's design): a frozen diffusers ``AutoencoderKL`` encodes each view (the
posterior mean, scaled by the VAE's ``scaling_factor``, under ``no_grad``), the latent is average-pooled by
``latent_pool``, a light MLP maps its channels to D, a per-view embedding and a 2D sine embedding mark
where each cell comes from, and the planner's scene queries cross-attend to all views' cells:
z_w = CrossAttn(Q_scene, {MLP(E_vae(I_v))}), (B, Ns, D). The target z_w(t+delta) is the same procedure on
``next_images``, without gradient by default (``stop_gradient_target``), else the latent can collapse.
Latents can be cached per sample token (``cache_latents``) because the VAE is frozen.

``features: grid``: the same frozen, scaled latents, each view average-pooled to ``grid`` cells and lifted
from C to D channels by a fixed (seeded, never trained) orthonormal map, are z_w: (B, V * rows * columns,
D) with no learned part. The paper's extractor is trained only by the
world model's losses, which it can lower by ignoring the frame (and at initialisation it already averages
thousands of cells into nearly the same vector for t and t + delta); the grid keeps where things are and
cannot learn to drop them. The planner then shapes the world model only through its trajectories.

``features: scene`` (the ablation): the flow runs on the planner's own scene queries; the target is the
planner's scene encoder applied to ``next_images``.

The VAE is read only from a local ``save_pretrained`` folder (never downloaded), or, with an empty
``vae_path``, built small and untrained from the ``vae`` section with the run's seed (tests; real runs point
``vae_path`` at the output of ``pretrain_vae`` or at an SD VAE). diffusers is imported on first use.

Dimensions: B batch, V views, H x W pixels, C latent channels, h x w latent cells, Ns scene queries, D width.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from dynflowdrive.config import VaeConfig, WorldModelConfig
from dynflowdrive.data.sample import Batch
from dynflowdrive.errors import MissingInputError
from dynflowdrive.model.cell_attention import attend_cells
from dynflowdrive.model.positional import sine_embedding_2d

if TYPE_CHECKING:
    from diffusers import AutoencoderKL

SceneEncoderFn = Callable[[Tensor, Tensor, Tensor], Tensor]  # (images, intrinsics, extrinsics) -> (B, Ns, D)
NEXT_SUFFIX = "@next"  # cache key suffix of a sample's next_images
COUNTERFACTUAL_SUFFIX = "@counterfactual"  # cache key suffix of a sample's counterfactual futures (A, V, C, h, w)
# cache key suffix of a sample's warped cameras, encoded (1 + A, V, C, h, w): warp_source pixels' teacher starts
WARPED_SUFFIX = "@warped"


def build_small_vae(config: VaeConfig, seed: int = 0) -> AutoencoderKL:
    """A freshly initialised small AutoencoderKL (weights drawn from ``seed``, the global RNG untouched)."""
    from diffusers import AutoencoderKL

    blocks = len(config.block_out_channels)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return AutoencoderKL(in_channels=3, out_channels=3, down_block_types=("DownEncoderBlock2D",) * blocks,
                             up_block_types=("UpDecoderBlock2D",) * blocks,
                             block_out_channels=tuple(config.block_out_channels),
                             layers_per_block=config.layers_per_block, latent_channels=config.latent_channels,
                             norm_num_groups=config.norm_num_groups,
                             mid_block_add_attention=config.mid_block_attention)


def load_vae(path: str | Path) -> AutoencoderKL:
    """An AutoencoderKL from a local ``save_pretrained`` folder; never downloads.

    Raises:
        FileNotFoundError: the folder or its ``config.json`` is missing.
    """
    from diffusers import AutoencoderKL

    folder = Path(path)
    if not (folder / "config.json").is_file():
        raise MissingInputError(f"world_model.vae_path {folder}: not a save_pretrained folder (no config.json); "
                                f"write one with `dynflowdrive pretrain-vae --data DIR --out {folder}`")
    # low_cpu_mem_usage=False: the default would want `accelerate` and warn without it; the VAE is small
    return AutoencoderKL.from_pretrained(folder, local_files_only=True, low_cpu_mem_usage=False)


def vae_input(images: Tensor) -> Tensor:
    """uint8 images (..., 3, H, W) -> float in [-1, 1], the range AutoencoderKL is trained on."""
    return images.float() / 127.5 - 1.0


def encode_views(vae: AutoencoderKL, images: Tensor, pool: int = 1, batch_size: int | None = None) -> Tensor:
    """Scaled posterior means of every view, without gradient.

    Args:
        vae: the frozen autoencoder.
        images: (B, V, 3, H, W) uint8.
        pool: average-pooling factor of the latent cells.
        batch_size: encode this many samples at a time (None: all at once).
    Returns:
        (B, V, C, h, w) float32: (mean - shift_factor) * scaling_factor, pooled.
    """
    if images.ndim != 5 or images.shape[2] != 3:
        raise ValueError(f"images must be (B, V, 3, H, W), got {tuple(images.shape)}")
    if batch_size is not None and len(images) > batch_size:
        return torch.cat([encode_views(vae, images[first:first + batch_size], pool)
                          for first in range(0, len(images), batch_size)])
    batch, views = images.shape[:2]
    scale = float(vae.config.scaling_factor)
    shift = float(vae.config.shift_factor or 0.0)
    with torch.no_grad():
        mean = vae.encode(vae_input(images.flatten(0, 1))).latent_dist.mean  # (B*V, C, h, w)
        latent = (mean.float() - shift) * scale
        if pool > 1:
            latent = F.avg_pool2d(latent, pool, ceil_mode=True)
    return latent.contiguous().reshape(batch, views, *latent.shape[1:])  # row-major whatever the VAE's format


class FrozenVaeLatents(nn.Module):
    """A frozen VAE and its per-sample latent cache: what every VAE-based world feature shares."""

    def __init__(self, config: WorldModelConfig, vae: AutoencoderKL) -> None:
        super().__init__()
        self.config = config
        # channels_last: the CPU convolutions encode about 1.5x faster (bench/RESULTS.md), to float rounding
        self.vae = vae.requires_grad_(False).eval().to(memory_format=torch.channels_last)
        self.cache: dict[str, Tensor] = {}  # sample key -> (V, C, h, w) latents on the CPU
        # sample key -> (A, T, 3) the alternatives whose futures the cache holds (model/latent_store.py)
        self.counterfactual_trajectories: dict[str, Tensor] = {}
        # sample key -> (1 + A, 3) the poses its cameras were warped to, those latents under WARPED_SUFFIX
        self.warped_poses: dict[str, Tensor] = {}

    def train(self, mode: bool = True) -> FrozenVaeLatents:
        """Set the training mode of the trainable parts; the VAE stays in eval mode."""
        super().train(mode)
        self.vae.eval()
        return self

    def latents(self, images: Tensor, keys: list[str] | None = None) -> Tensor:
        """VAE latents of every view, from the cache where ``keys`` were seen before.

        Args:
            images: (B, V, 3, H, W) uint8.
            keys: B cache keys (sample tokens), or None to bypass the cache.
        Returns:
            (B, V, C, h, w), no gradient.
        """
        pool = self.config.latent_pool
        if not self.config.cache_latents or keys is None:
            return encode_views(self.vae, images, pool)
        if len(keys) != images.shape[0]:
            raise ValueError(f"keys must hold B={images.shape[0]} entries, got {len(keys)}")
        missing = [i for i, key in enumerate(keys) if key not in self.cache]
        if missing:
            fresh = encode_views(self.vae, images[missing], pool)  # (B', V, C, h, w)
            for i, latent in zip(missing, fresh, strict=True):
                self.cache[keys[i]] = latent.cpu()
        latents = torch.stack([self.cache[key] for key in keys])  # (B, V, C, h, w) on the CPU
        if images.device.type == "cuda":
            latents = latents.pin_memory()  # so that the copy is asynchronous: no wait for the queued work
        return latents.to(images.device, non_blocking=True)

    def read(self, latents: Tensor, queries: Tensor) -> Tensor:
        """z_w of VAE latents (B, V, C, h, w) already at hand (each feature kind says how)."""
        raise NotImplementedError

    def counterfactuals(self, keys: list[str] | None, queries: Tensor) -> tuple[Tensor, Tensor, Tensor] | None:
        """The counterfactual alternatives of a batch and their targets, without gradient; None when no sample
        of the batch has any (``world_model.counterfactuals``, filled by ``model/latent_store.py``).

        Args:
            keys: the B sample tokens.
            queries: (B, Ns, D) the scene queries of t (what ``vae`` features read the frames with).
        Returns:
            trajectories (B, A, T, 3), targets (B, A, Ns, D) z_w of each alternative's future, and valid (B,);
            a sample without alternatives holds zeros and valid False.
        """
        known = [key for key in keys or () if key in self.counterfactual_trajectories]
        if not known:
            return None
        no_path = torch.zeros_like(self.counterfactual_trajectories[known[0]])  # (A, T, 3)
        no_frame = torch.zeros_like(self.cache[known[0] + COUNTERFACTUAL_SUFFIX])  # (A, V, C, h, w)
        trajectories = torch.stack([self.counterfactual_trajectories.get(key, no_path) for key in keys])
        latents = torch.stack([self.cache.get(key + COUNTERFACTUAL_SUFFIX, no_frame) for key in keys])
        valid = torch.tensor([key in self.counterfactual_trajectories for key in keys])
        batch, alternatives = latents.shape[:2]
        device = queries.device
        with torch.no_grad():
            repeated = queries.detach().repeat_interleave(alternatives, dim=0)  # (B*A, Ns, D)
            targets = self.read(latents.flatten(0, 1).to(device, torch.float32), repeated)
        return (trajectories.to(device), targets.unflatten(0, (batch, alternatives)), valid.to(device))

    def target(self, next_images: Tensor, queries: Tensor, keys: list[str] | None = None,
               stop_gradient: bool = True) -> Tensor:
        """z_w(t+delta) by the same procedure as ``forward``.

        Args:
            next_images: (B, V, 3, H, W) uint8.
            queries: (B, Ns, D) scene queries (those of t; detached under stop-gradient).
            keys: optional B cache keys of the current frames (the next frames get a suffix).
            stop_gradient: compute it without gradient (``world_model.stop_gradient_target``).
        Returns:
            z_w(t+delta), shaped as ``forward``'s output.
        """
        next_keys = None if keys is None else [key + NEXT_SUFFIX for key in keys]
        if not stop_gradient:
            return self(next_images, queries, next_keys)
        with torch.no_grad():
            return self(next_images, queries.detach(), next_keys)


class GridWorldFeatures(FrozenVaeLatents):
    """``features: grid``: z_w = the frozen VAE latents, each view pooled to ``grid`` cells, (B, V*r*c, D)."""

    def __init__(self, config: WorldModelConfig, width: int, vae: AutoencoderKL, seed: int = 0) -> None:
        super().__init__(config, vae)
        channels = int(vae.config.latent_channels)
        if width < channels:
            raise ValueError(f"width {width} must be at least the VAE's {channels} latent channels")
        generator = torch.Generator().manual_seed(seed)
        basis, _ = torch.linalg.qr(torch.randn(width, channels, generator=generator))  # (D, C) orthonormal columns
        # unit-variance latents stay unit-variance per feature; the map is injective, so nothing is lost
        self.register_buffer("lift", basis.T * (width / channels) ** 0.5, persistent=False)  # (C, D)

    def forward(self, images: Tensor, queries: Tensor | None = None, keys: list[str] | None = None) -> Tensor:
        """The latent grid of every view, view-major then row-major; ``queries`` are not read.

        Args:
            images: (B, V, 3, H, W) uint8.
            queries: unused (the signature of the other world features).
            keys: optional B cache keys.
        Returns:
            (B, V * rows * columns, D), no gradient.
        """
        return self.read(self.latents(images, keys), queries)

    def fine_grid(self, images: Tensor, keys: list[str] | None = None) -> Tensor:
        """The lifted latents before the pooling, (B, V, h, w, D): what ``world_model.warp_source: latent`` warps;
        their average over each cell of ``grid`` is ``forward``'s output."""
        latents = self.latents(images, keys)  # (B, V, C, h, w)
        return latents.permute(0, 1, 3, 4, 2) @ self.lift.to(latents.device)

    def encode_frames(self, frames: Tensor, batch_size: int = 16) -> Tensor:
        """The latent grid (N, V * rows * columns, D) of frames (N, V, 3, H, W) uint8 that no cache holds (the warped
        cameras of ``warp_source: pixels``), ``batch_size`` frames at a time, without gradient."""
        return self.read(encode_views(self.vae, frames, self.config.latent_pool, batch_size))

    def warped_starts(self, keys: list[str] | None, poses: Tensor) -> Tensor | None:
        """The stored starts of the teacher-forced trajectories (``warp_source: pixels``, model/latent_store.py):
        the cameras at t warped to each pose, encoded and read as :meth:`encode_frames` reads them.

        Args:
            keys: the B sample tokens.
            poses: (B, M, 3) each trajectory's pose at t + delta.
        Returns:
            (B, M, Ns, D), or None unless every sample's stored poses are exactly ``poses`` (then the warp is
            computed as without a store).
        """
        if keys is None or any(key not in self.warped_poses for key in keys):
            return None
        stored = torch.stack([self.warped_poses[key] for key in keys])  # (B, M, 3)
        if stored.shape != poses.shape or not torch.equal(stored.to(poses), poses):
            return None
        latents = torch.stack([self.cache[key + WARPED_SUFFIX] for key in keys]).to(poses.device)  # (B, M, V, C, h, w)
        return self.read(latents.flatten(0, 1)).unflatten(0, poses.shape[:2])

    def read(self, latents: Tensor, queries: Tensor | None = None) -> Tensor:
        """The latent grid of latents (B, V, C, h, w): (B, V * rows * columns, D), as ``forward``."""
        batch = latents.shape[0]
        cells = F.adaptive_avg_pool2d(latents.flatten(0, 1), tuple(self.config.grid))  # (B*V, C, rows, columns)
        tokens = cells.flatten(2).transpose(1, 2).reshape(batch, -1, cells.shape[1])  # (B, V*rows*columns, C)
        dtype = queries.dtype if queries is not None else tokens.dtype
        return (tokens @ self.lift.to(tokens.device)).to(dtype)


class VaeWorldFeatures(FrozenVaeLatents):
    """Frozen VAE per view -> MLP -> cross-attention with the scene queries -> z_w (B, Ns, D)."""

    def __init__(self, config: WorldModelConfig, width: int, vae: AutoencoderKL, max_views: int = 8) -> None:
        """Wrap a VAE.

        Args:
            config: the world_model section (latent_pool, feature_layers, heads, feedforward, cache_latents).
            width: D, the planner's width (a multiple of 4), also the width of z_w.
            vae: the autoencoder; it is frozen here (no gradient, always in eval mode).
            max_views: rows of the per-view embedding.
        """
        if width % 4 != 0 or width % config.heads != 0:
            raise ValueError(f"width must be a multiple of 4 and of world_model.heads={config.heads}, got {width}")
        super().__init__(config, vae)
        channels = int(vae.config.latent_channels)
        self.latent_mlp = nn.Sequential(nn.Linear(channels, width), nn.GELU(), nn.Linear(width, width))
        self.view_embedding = nn.Parameter(torch.randn(max_views, width) * 0.02)  # (V_max, D)
        layer = nn.TransformerDecoderLayer(width, config.heads, dim_feedforward=config.feedforward, dropout=0.0,
                                           batch_first=True, norm_first=True)
        self.attention = nn.TransformerDecoder(layer, config.feature_layers, norm=nn.LayerNorm(width))
        if config.feature_training == "frozen":  # a fixed projection of the frame (config.py explains)
            for part in (self.latent_mlp, self.attention):
                part.requires_grad_(False)
            self.view_embedding.requires_grad_(False)

    def cells(self, latents: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """What the attention reads of every cell: the MLP's hidden activations and the two embeddings.

        Args:
            latents: (B, V, C, h, w).
        Returns:
            hidden: (B, V*h*w, D) GELU(W_1 latent + b_1), view-major; view: (V, D) the per-view embedding;
            position: (h*w, D) the 2D sine embedding of a view's cells.
        """
        views, _, height, width = latents.shape[1:]
        if views > self.view_embedding.shape[0]:
            raise ValueError(f"at most {self.view_embedding.shape[0]} views, got {views}")
        cells = latents.flatten(3).transpose(2, 3).flatten(1, 2)  # (B, V*h*w, C)
        hidden = self.latent_mlp[1](self.latent_mlp[0](cells))  # (B, V*h*w, D)
        position = sine_embedding_2d(height, width, self.view_embedding.shape[1], device=latents.device)  # (h*w, D)
        return hidden, self.view_embedding[:views], position

    def tokens(self, latents: Tensor) -> Tensor:
        """Per-cell tokens MLP(latent) + view embedding + 2D sine embedding: the memory of eq. 5, which
        ``forward`` attends to without forming it (model/cell_attention.py).

        Args:
            latents: (B, V, C, h, w).
        Returns:
            (B, V*h*w, D), view-major.
        """
        hidden, view, position = self.cells(latents)
        memory = self.latent_mlp[2](hidden).unflatten(1, (view.shape[0], -1)) + view[:, None] + position
        return memory.flatten(1, 2)  # (B, V*h*w, D)

    def attend(self, queries: Tensor, latents: Tensor) -> Tensor:
        """The scene queries read the latent cells: ``self.attention(queries, self.tokens(latents))`` to rounding,
        with each layer's cross-attention formed from the MLP's hidden activations (model/cell_attention.py).
        With ``query_residual: false`` the queries themselves are taken out of the residual stream before the
        final norm, so z_w holds only what the layers added: what was read from the frame.

        Args:
            queries: (B, Ns, D).
            latents: (B, V, C, h, w).
        Returns:
            (B, Ns, D).
        """
        hidden, view, position = self.cells(latents)
        hidden = hidden.to(queries.dtype)
        x = queries
        for layer in self.attention.layers:  # nn.TransformerDecoderLayer: norm first, no dropout
            h = layer.norm1(x)
            x = x + layer.self_attn(h, h, h, need_weights=False)[0]
            x = x + attend_cells(layer.multihead_attn, layer.norm2(x), hidden, self.latent_mlp[2], view, position)
            x = x + layer.linear2(layer.activation(layer.linear1(layer.norm3(x))))
        return self.attention.norm(x if self.config.query_residual else x - queries)

    def forward(self, images: Tensor, queries: Tensor, keys: list[str] | None = None) -> Tensor:
        """z_w = CrossAttn(Q_scene, {MLP(E_vae(I_v))}) (eq. 5).

        Args:
            images: (B, V, 3, H, W) uint8.
            queries: (B, Ns, D) the planner's scene queries.
            keys: optional B cache keys.
        Returns:
            (B, Ns, D).
        """
        if queries.ndim != 3 or queries.shape[0] != images.shape[0]:
            raise ValueError(f"queries must be (B, Ns, D) with B={images.shape[0]}, got {tuple(queries.shape)}")
        return self.attend(queries, self.latents(images, keys))

    def read(self, latents: Tensor, queries: Tensor) -> Tensor:
        """z_w of latents (B, V, C, h, w) at hand: :meth:`attend`."""
        return self.attend(queries, latents)


def build_world_features(config: WorldModelConfig, vae_config: VaeConfig, width: int, max_views: int = 8,
                         seed: int = 0) -> FrozenVaeLatents | None:
    """The feature extractor of ``config.features``: VaeWorldFeatures for ``vae``, GridWorldFeatures for
    ``grid``, None for ``scene``.

    An empty ``vae_path`` builds the small VAE of ``vae_config`` untrained, its weights drawn from ``seed``.
    """
    if config.features == "scene":
        return None
    if config.features not in ("vae", "grid"):
        raise ValueError(f"world_model.features must be 'vae', 'grid' or 'scene', got {config.features!r}")
    vae = load_vae(config.vae_path) if config.vae_path else build_small_vae(vae_config, seed)
    if config.features == "grid":
        return GridWorldFeatures(config, width, vae, seed)
    return VaeWorldFeatures(config, width, vae, max_views)


def world_latent_tokens(config: WorldModelConfig, scene_queries: int, views: int) -> int:
    """Ns, the tokens of z_w: the planner's scene queries, or for ``grid`` ``views`` x rows x columns cells."""
    return views * config.grid[0] * config.grid[1] if config.features == "grid" else scene_queries


def latent_spread(z_t: Tensor) -> Tensor:
    """() the root mean squared distance of a sample's latent (B, Ns, D) from the mean latent token (the mean
    over samples and tokens of each channel): the scale of z_w that ``latent_change`` is relative to."""
    centred = z_t - z_t.mean(dim=(0, 1), keepdim=True)
    return centred.pow(2).sum(dim=(1, 2)).mean().sqrt()


def latent_change(z_t: Tensor, z_next: Tensor, valid: Tensor) -> Tensor:
    """How far the world latent moves from t to t + delta, no gradient: the mean ||z_next - z_t|| of the
    samples with a next frame over :func:`latent_spread` of z_t; near 0, z_w ignores the frame.

    Args:
        z_t: (B, Ns, D) the current world latent.
        z_next: (B, Ns, D) the latent at t + delta.
        valid: (B,) whether each sample has a frame at t + delta.
    Returns:
        () the ratio (0 when no sample is valid).
    """
    with torch.no_grad():
        valid = valid.to(z_t.device)
        moved = (z_next - z_t).flatten(1).norm(dim=1)  # (B,)
        return (moved * valid).sum() / valid.sum().clamp(min=1) / latent_spread(z_t).clamp(min=1e-12)


def sample_keys(batch: Batch) -> list[str] | None:
    """The batch's sample tokens (``meta["token"]``), or None when any sample lacks one."""
    keys = [meta.get("token") for meta in batch.meta]
    if len(keys) != len(batch) or any(not isinstance(key, str) for key in keys):
        return None
    return keys


def world_latents(features: FrozenVaeLatents | None, batch: Batch, scene: Tensor, encode_scene: SceneEncoderFn,
                  stop_gradient_target: bool = True, next_scene: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The current world latent and its target for a training batch.

    Args:
        features: from :func:`build_world_features`; None selects the planner's scene queries (ablation).
        batch: reads images, next_images (training only), intrinsics, extrinsics and the sample tokens.
        scene: (B, Ns, D) the planner's scene queries at t.
        encode_scene: the planner's scene encoder, used on next_images when ``features`` is None.
        stop_gradient_target: compute the target without gradient (``world_model.stop_gradient_target``).
        next_scene: (B, Ns, D) the scene queries the target is read with (``target_queries: next``: the
            planner's encoder on next_images); None reads it with those of t.
    Returns:
        z_t: (B, Ns, D) and z_next: (B, Ns, D). Mask the samples where ``batch.next_valid`` is False.
    """
    if features is not None:
        keys = sample_keys(batch)
        z_next = features.target(batch.next_images, scene if next_scene is None else next_scene, keys,
                                 stop_gradient_target)
        return features(batch.images, scene, keys), z_next
    if not stop_gradient_target:
        return scene, encode_scene(batch.next_images, batch.intrinsics, batch.extrinsics)
    with torch.no_grad():
        return scene, encode_scene(batch.next_images, batch.intrinsics, batch.extrinsics)
