"""pretrain_vae: a few steps on the tiny synthetic dataset lower the reconstruction loss and write the files."""

from __future__ import annotations

import json

import pytest
import torch
from PIL import Image

from dynflowdrive.config import VaeConfig
from dynflowdrive.io.kinds import MARKER, file_kind
from dynflowdrive.model.world_features import encode_views, load_vae
from dynflowdrive.train.pretrain_vae import METRICS_NAME, PNG_NAME, VAE_FILES, pretrain_vae

# 10 AdamW steps of 4 images at lr 1e-3 (seed 0) bring the preview MSE from about 0.28 to about 0.07;
# the bound asks for a halving.
TINY = VaeConfig(block_out_channels=(8, 16), norm_num_groups=8, steps=10, batch_size=4, preview_images=4)


@pytest.fixture(scope="module")
def pretrained(tiny_dataset, tmp_path_factory: pytest.TempPathFactory):
    root, _ = tiny_dataset
    out = tmp_path_factory.mktemp("pretrain") / "vae"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small convolutions: one thread is as fast and safe on a busy machine
    try:
        return out, pretrain_vae(root, out, TINY, seed=0)
    finally:
        torch.set_num_threads(threads)


def test_reconstruction_loss_goes_down(pretrained):
    _, metrics = pretrained
    assert metrics["reconstruction_after"] < 0.5 * metrics["reconstruction_before"]
    assert metrics["steps"] == TINY.steps


def test_png_is_a_valid_image_of_originals_over_reconstructions(pretrained):
    out, _ = pretrained
    with Image.open(out / PNG_NAME) as image:
        image.verify()
    with Image.open(out / PNG_NAME) as image:
        assert image.format == "PNG" and image.mode == "RGB"
        assert image.size == (4 * 112, 2 * 64)  # four 112 x 64 camera images, two rows


def test_saved_vae_loads_from_the_folder_with_unit_scaled_latents(pretrained, tiny_dataset):
    out, metrics = pretrained
    vae = load_vae(out)
    assert vae.config.scaling_factor == pytest.approx(metrics["scaling_factor"])
    assert tuple(vae.config.block_out_channels) == (8, 16)
    from dynflowdrive.data.synthetic.dataset import SyntheticDataset

    images = torch.from_numpy(SyntheticDataset(tiny_dataset[0], "train")[0].images.copy())[None]  # (1, V, 3, H, W)
    assert 0.5 < encode_views(vae, images).std().item() < 2.0
    assert json.loads((out / METRICS_NAME).read_text())["reconstruction_after"] == metrics["reconstruction_after"]
    assert {p.name for p in out.iterdir()} == {*VAE_FILES, MARKER}  # no temporary files left


def test_the_marker_records_each_file_of_the_vae_with_its_kind(pretrained):
    out, _ = pretrained
    assert {p.name: file_kind(p) for p in out.iterdir()} == {**VAE_FILES, MARKER: "marker"}
