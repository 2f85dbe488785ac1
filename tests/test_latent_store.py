"""VAE latents encoded once per dataset and VAE, on disk, filling the world features' cache."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from dynflowdrive.config import DataConfig, VaeConfig, WorldModelConfig
from dynflowdrive.data.sample import collate
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.model import latent_store
from dynflowdrive.model.world_features import NEXT_SUFFIX, build_world_features, encode_views

TINY_VAE = VaeConfig(block_out_channels=(8, 16), norm_num_groups=8, latent_channels=4)
CONFIG = WorldModelConfig(kind="flow", heads=4, feedforward=64, latent_pool=2, cache_latents=True)


def features(seed: int = 0):
    return build_world_features(CONFIG, TINY_VAE, 32, seed=seed)


def test_every_sample_gets_its_current_and_next_latents(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    dataset = SyntheticDataset(root, "train", DataConfig(delta=3))
    wf = features()
    path = latent_store.prepare_latents(wf, dataset, tmp_path, progress=False)
    assert path.parent == tmp_path and path.name.startswith("latents-train-")
    frames = len(dataset.scene(0).images)
    assert len(wf.cache) == len(dataset) + (frames - 3)  # every current frame; next frames where they exist
    sample = dataset[2]
    batch = collate([sample])
    token = sample.meta["token"]
    torch.testing.assert_close(wf.cache[token], encode_views(wf.vae, batch.images, 2)[0], atol=2e-3, rtol=2e-3)
    torch.testing.assert_close(wf.cache[token + NEXT_SUFFIX], encode_views(wf.vae, batch.next_images, 2)[0],
                               atol=2e-3, rtol=2e-3)
    last = dataset[len(dataset) - 1]
    assert not last.next_valid and last.meta["token"] + NEXT_SUFFIX not in wf.cache


def test_the_file_is_reused_and_names_the_vae(tiny_dataset, tmp_path, monkeypatch):
    root, _ = tiny_dataset
    dataset = SyntheticDataset(root, "train", DataConfig())
    path, encoded = latent_store.load_or_encode(features(), dataset, tmp_path, progress=False)
    assert encoded and path.is_file() and not list(tmp_path.glob(".*tmp"))
    monkeypatch.setattr(latent_store, "encode_dataset", lambda *a, **k: pytest.fail("encoded again"))
    again, encoded = latent_store.load_or_encode(features(), dataset, tmp_path, progress=False)
    assert again == path and not encoded
    assert latent_store.store_path(tmp_path, features(seed=1), dataset) != path  # another VAE, another file
    pooled = dataclasses.replace(CONFIG, latent_pool=1)
    assert latent_store.store_path(tmp_path, build_world_features(pooled, TINY_VAE, 32), dataset) != path


def test_the_file_name_follows_the_images_not_the_logs(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    dataset = SyntheticDataset(root, "train", DataConfig())
    path = latent_store.store_path(tmp_path, features(), dataset)
    files = dataset.manifest["files"]
    log = next(name for name in files if name.startswith("train/") and name.endswith("log.npz"))
    image = next(name for name in files if name.startswith("train/") and name.endswith("images.npy"))
    dataset.manifest["files"] = {**files, log: {**files[log], "sha256": "0" * 64}}
    assert latent_store.store_path(tmp_path, features(), dataset) == path  # a new log keeps the latents
    dataset.manifest["files"] = {**files, image: {**files[image], "sha256": "0" * 64}}
    assert latent_store.store_path(tmp_path, features(), dataset) != path


def test_a_filled_cache_never_runs_the_vae(tiny_dataset, tmp_path, monkeypatch):
    root, _ = tiny_dataset
    dataset = SyntheticDataset(root, "train", DataConfig())
    wf = features()
    latent_store.prepare_latents(wf, dataset, tmp_path, progress=False)
    batch = collate([dataset[i] for i in range(3)])
    monkeypatch.setattr(wf.vae, "encode", lambda *a, **k: pytest.fail("the VAE ran"))
    queries = torch.zeros(3, 4, 32)
    assert wf(batch.images, queries, [m["token"] for m in batch.meta]).shape == (3, 4, 32)
