"""VAE latents computed once per dataset and VAE, kept on disk and shared by every run that uses them.

The VAE is frozen, so the latents of a key frame never change: a run with ``world_model.cache_latents``
encodes each stored key frame once (not once per sample and again as some other sample's next frame), writes
them to ``world_model.latent_cache_dir`` under a name made of the VAE weights' and the dataset's digests, and
fills the world features' in-memory cache with the current frame (``token``) and the frame ``delta`` key
frames later (``token@next``) of every sample. The ablation suite's runs share one file.

Dimensions: K key frames of a scene, V views, C latent channels, h x w latent cells.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save
from tqdm import tqdm

from dynflowdrive.data.store import atomic_write_bytes
from dynflowdrive.model.world_features import NEXT_SUFFIX, FrozenVaeLatents, encode_views

FORMAT = 1


def vae_digest(features: FrozenVaeLatents) -> str:
    """sha256 over the VAE's weights (names, shapes and values): one file per distinct VAE."""
    digest = hashlib.sha256()
    for name, tensor in sorted(features.vae.state_dict().items()):
        digest.update(name.encode())
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(tensor.detach().float().cpu().numpy().tobytes())
    return digest.hexdigest()


def store_path(cache_dir: str | Path, features: FrozenVaeLatents, dataset) -> Path:
    """Where the latents of ``dataset`` (a SyntheticDataset) under this VAE and pooling live.

    The name hashes the split's image files only (their checksums in the manifest): latents depend on
    nothing else, so a dataset whose logs change (a new format version) keeps its latents.
    """
    images = {name: record for name, record in dataset.manifest["files"].items()
              if name.startswith(f"{dataset.split}/") and name.endswith("/images.npy")}
    manifest = json.dumps(images, sort_keys=True).encode()
    key = hashlib.sha256(f"{vae_digest(features)}|{features.config.latent_pool}|{dataset.split}|".encode()
                         + manifest).hexdigest()[:20]
    return Path(cache_dir) / f"latents-{dataset.split}-{key}.safetensors"


def encode_dataset(features: FrozenVaeLatents, dataset, batch_size: int = 16,
                   progress: bool = True) -> dict[str, torch.Tensor]:
    """Latents (K, V, C, h, w) of every key frame of every scene of ``dataset``, by scene name."""
    out = {}
    scenes = range(len(dataset.scene_names))
    for i in tqdm(scenes, desc=f"VAE latents ({dataset.split})", unit="scene", disable=not progress):
        images = torch.from_numpy(np.array(dataset.scene(i).images))  # (K, V, 3, H, W) uint8, off the memory map
        parts = [encode_views(features.vae, images[start:start + batch_size], features.config.latent_pool)
                 for start in range(0, len(images), batch_size)]
        out[dataset.scene_names[i]] = torch.cat(parts).to(torch.float16)
    return out


def load_or_encode(features: FrozenVaeLatents, dataset, cache_dir: str | Path,
                   progress: bool = True) -> tuple[Path, bool]:
    """The latent file of ``dataset``: read when present, else encoded and written atomically.

    Returns:
        (path, whether it was encoded now).
    """
    path = store_path(cache_dir, features, dataset)
    if path.is_file():
        return path, False
    latents = encode_dataset(features, dataset, progress=progress)
    tensors = {name.replace("/", "|"): value for name, value in latents.items()}
    atomic_write_bytes(path, save(tensors, metadata={"format": str(FORMAT), "split": dataset.split}))
    return path, True


def fill_cache(features: FrozenVaeLatents, dataset, path: str | Path) -> int:
    """Fill ``features.cache`` with the current and next latents of every sample of ``dataset``.

    Returns:
        The number of samples filled.
    """
    delta = dataset.data.delta
    with safe_open(str(path), framework="pt") as handle:
        scenes = {name.replace("|", "/"): handle.get_tensor(name).float() for name in handle.keys()}
    filled = 0
    for scene_index, k in dataset.index:
        frames = scenes[dataset.scene_names[scene_index]]
        token = dataset.token(scene_index, k)
        features.cache[token] = frames[k]
        if k + delta < len(frames):
            features.cache[token + NEXT_SUFFIX] = frames[k + delta]
        filled += 1
    return filled


def prepare_latents(features: FrozenVaeLatents, dataset, cache_dir: str | Path, progress: bool = True) -> Path:
    """:func:`load_or_encode` then :func:`fill_cache`: what a run with ``cache_latents`` does before training."""
    path, _ = load_or_encode(features, dataset, cache_dir, progress)
    fill_cache(features, dataset, path)
    return path
