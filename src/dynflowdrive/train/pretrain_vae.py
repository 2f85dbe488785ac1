"""`pretrain_vae(data_root, out_dir, config)`: the small AutoencoderKL of the synthetic default.

The world features (``model/world_features.py``) need a frozen VAE. Real data uses a pretrained SD VAE;
the synthetic world's images are far from its training distribution, so the package trains its own small
``AutoencoderKL`` on the dataset's camera images for a few CPU minutes: per-pixel MSE of the
reconstruction from a sampled latent + ``kl_weight`` x the KL per latent element, AdamW. Afterwards
``scaling_factor`` is set to 1 / std of the latent means (the SD convention: unit-variance latents).

Layout of ``out_dir`` (``world_model.vae_path`` points at it)::

    config.json, diffusion_pytorch_model.safetensors   save_pretrained; load with world_features.load_vae
    reconstructions.png    top row originals, bottom row reconstructions (posterior mean)
    pretrain_vae.json      losses before and after, steps, seconds, seed

Every file is written to a temporary name and renamed into place, and the folder's marker records each with
its kind (:data:`VAE_FILES`; ``dynflowdrive.io.kinds``).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F
from tqdm import tqdm

from dynflowdrive.config import VaeConfig, config_to_dict
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.errors import UserError
from dynflowdrive.io.outputs import record_files
from dynflowdrive.model.world_features import build_small_vae, vae_input

PNG_NAME = "reconstructions.png"
METRICS_NAME = "pretrain_vae.json"
# what ``out_dir`` receives (relative path -> kind): checked before a VAE is written, recorded in its marker
VAE_FILES = {"config.json": "vae", "diffusion_pytorch_model.safetensors": "vae", PNG_NAME: "figure",
             METRICS_NAME: "vae"}


class CameraImages:
    """Every camera image of a split, addressed as (scene, key frame, view), read from the memory maps."""

    def __init__(self, data_root: str | Path, split: str = "train") -> None:
        self.dataset = SyntheticDataset(data_root, split)
        shapes = [self.dataset.scene(i).images.shape for i in range(len(self.dataset.scene_names))]
        self.index = [(s, k, v) for s, shape in enumerate(shapes) for k in range(shape[0]) for v in range(shape[1])]
        if not self.index:
            raise UserError(f"{data_root}: split {split} holds no camera images")

    def __len__(self) -> int:
        return len(self.index)

    def get(self, indices: np.ndarray) -> Tensor:
        """(n, 3, H, W) uint8 images at the given flat indices."""
        images = [np.asarray(self.dataset.scene(s).images[k, v]) for s, k, v in (self.index[i] for i in indices)]
        return torch.from_numpy(np.stack(images))


def vae_losses(vae: Any, images: Tensor, generator: torch.Generator | None = None,
               sample: bool = True) -> tuple[Tensor, Tensor]:
    """Reconstruction MSE per pixel and KL per latent element.

    Args:
        vae: an AutoencoderKL.
        images: (n, 3, H, W) uint8.
        generator: for the latent sample.
        sample: decode a sampled latent (training) or the posterior mean (evaluation).
    Returns:
        (reconstruction, kl), scalars.
    """
    x = vae_input(images)  # (n, 3, H, W) in [-1, 1]
    posterior = vae.encode(x).latent_dist
    latent = posterior.sample(generator) if sample else posterior.mean  # (n, C, h, w)
    reconstruction = vae.decode(latent).sample
    kl = posterior.kl().mean() / latent[0].numel()  # diffusers sums the KL over a sample's elements
    return F.mse_loss(reconstruction, x), kl


def _atomic_write(path: Path, write) -> None:
    """Call ``write(temp_path)``, then rename the temporary file onto ``path``."""
    handle, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(handle)
    try:
        write(Path(temp))
        os.chmod(temp, 0o644)  # mkstemp creates it private
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


def _save_pretrained(vae: Any, out_dir: Path) -> None:
    """save_pretrained into a temporary folder beside out_dir's files, then rename each file into place."""
    temp = Path(tempfile.mkdtemp(dir=out_dir, prefix=".vae-"))
    try:
        vae.save_pretrained(temp, safe_serialization=True)
        for file in temp.iterdir():
            os.chmod(file, 0o644)
            os.replace(file, out_dir / file.name)
    finally:
        shutil.rmtree(temp, ignore_errors=True)


def reconstruction_grid(originals: Tensor, reconstructions: Tensor) -> np.ndarray:
    """(2H, n W, 3) uint8: originals on top, reconstructions below.

    Args:
        originals: (n, 3, H, W) uint8.
        reconstructions: (n, 3, H, W) float in [-1, 1].
    """
    decoded = ((reconstructions.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)
    rows = [torch.cat(list(images), dim=2) for images in (originals, decoded)]  # (3, H, n W) each
    return torch.cat(rows, dim=1).permute(1, 2, 0).numpy()


def write_png(path: Path, image: np.ndarray) -> None:
    """An (h, w, 3) uint8 array as a PNG, written atomically."""
    from PIL import Image

    _atomic_write(path, lambda temp: Image.fromarray(image).save(temp, format="PNG"))


def pretrain_vae(data_root: str | Path, out_dir: str | Path, config: VaeConfig | None = None, *, seed: int = 0,
                 split: str = "train", progress: bool = False) -> dict[str, Any]:
    """Train a small AutoencoderKL on a synthetic dataset's camera images and save it.

    Args:
        data_root: a dataset folder written by ``dynflowdrive generate``.
        out_dir: where the VAE, the PNG and the metrics go (created if missing).
        config: the vae section (architecture, steps, batch size, lr, kl_weight); defaults if None.
        seed: initial weights, batch order and latent samples.
        split: which split's images to train on.
        progress: show a progress bar with the running loss.
    Returns:
        The metrics written to ``pretrain_vae.json``: reconstruction (per-pixel MSE of the posterior mean
        on a fixed preview batch) before and after, kl after, steps, seconds, scaling_factor, seed.
    """
    config = config or VaeConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    images = CameraImages(data_root, split)
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    preview = images.get(np.linspace(0, len(images) - 1, min(config.preview_images, len(images))).astype(int))
    vae = build_small_vae(config, seed)
    optimizer = torch.optim.AdamW(vae.parameters(), lr=config.lr)
    start = time.perf_counter()
    vae.eval()
    with torch.no_grad():
        before, _ = vae_losses(vae, preview, sample=False)
    vae.train()
    bar = tqdm(range(config.steps), desc="VAE pretraining", unit="step", disable=not progress)
    for step in bar:
        batch = images.get(rng.integers(0, len(images), config.batch_size))
        reconstruction, kl = vae_losses(vae, batch, generator)
        loss = reconstruction + config.kl_weight * kl
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step % 10 == 0:
            bar.set_postfix(mse=f"{reconstruction.item():.4f}")
    vae.eval()
    with torch.no_grad():
        after, kl_after = vae_losses(vae, preview, sample=False)
        latents = vae.encode(vae_input(images.get(rng.integers(0, len(images), 32)))).latent_dist.mean
        scaling = float(1.0 / latents.std().clamp(min=1e-6))
        vae.register_to_config(scaling_factor=scaling)
        grid = reconstruction_grid(preview, vae.decode(vae.encode(vae_input(preview)).latent_dist.mean).sample)
    _save_pretrained(vae, out)
    write_png(out / PNG_NAME, grid)
    metrics = {"reconstruction_before": float(before), "reconstruction_after": float(after),
               "kl_after": float(kl_after), "steps": config.steps, "seconds": time.perf_counter() - start,
               "scaling_factor": scaling, "seed": seed, "data": str(data_root), "split": split,
               "vae": config_to_dict(config)}
    _atomic_write(out / METRICS_NAME, lambda temp: temp.write_text(json.dumps(metrics, indent=2) + "\n"))
    record_files(out, "pretrain-vae", VAE_FILES)
    return metrics
