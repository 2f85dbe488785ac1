"""World features: a frozen AutoencoderKL read from a local save_pretrained folder, the latent cache, the target."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from dynflowdrive.config import VaeConfig, WorldModelConfig
from dynflowdrive.data.sample import collate
from dynflowdrive.model.world_features import (
    build_small_vae,
    build_world_features,
    encode_views,
    load_vae,
    sample_keys,
    world_latent_tokens,
    world_latents,
)
from tests.fakes import CueDataset

TINY_VAE = VaeConfig(block_out_channels=(8, 16), norm_num_groups=8, latent_channels=4)
WIDTH, QUERIES = 32, 5
CONFIG = WorldModelConfig(kind="flow", heads=4, feedforward=64, latent_pool=2)


@pytest.fixture(scope="module")
def vae_folder(tmp_path_factory: pytest.TempPathFactory):
    """A tiny AutoencoderKL written by save_pretrained, and its state dict."""
    vae = build_small_vae(TINY_VAE, seed=0)
    folder = tmp_path_factory.mktemp("vae") / "tiny"
    vae.save_pretrained(folder)
    return folder, {k: v.clone() for k, v in vae.state_dict().items()}


@pytest.fixture(scope="module")
def batch():
    """Two cue samples, 2 views of 32 x 48 pixels."""
    return collate([CueDataset(2, seed=0, views=2, height=32, width=48)[i] for i in range(2)])


def features_from(folder, **changes):
    return build_world_features(dataclasses.replace(CONFIG, vae_path=str(folder), **changes), TINY_VAE, WIDTH)


def queries(batch_size: int = 2, requires_grad: bool = False) -> torch.Tensor:
    return torch.randn(batch_size, QUERIES, WIDTH, generator=torch.Generator().manual_seed(0),
                       requires_grad=requires_grad)


def test_loads_the_local_folder_with_identical_weights(vae_folder):
    folder, state = vae_folder
    loaded = load_vae(folder)
    assert loaded.state_dict().keys() == state.keys()
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in state.items())
    with pytest.raises(FileNotFoundError, match="not a save_pretrained folder"):
        load_vae(folder.parent / "missing")


def test_vae_stays_frozen_through_a_training_step(vae_folder, batch):
    folder, state = vae_folder
    features = features_from(folder).train()
    assert not any(p.requires_grad for p in features.vae.parameters())
    assert not features.vae.training  # train() leaves the VAE in eval mode
    trainable = [p for p in features.parameters() if p.requires_grad]
    mlp_before = features.latent_mlp[0].weight.detach().clone()
    optimizer = torch.optim.AdamW(trainable, lr=1e-2)
    z_w = features(batch.images, queries())
    assert z_w.shape == (2, QUERIES, WIDTH)
    z_w.pow(2).mean().backward()
    optimizer.step()
    assert all(torch.equal(features.vae.state_dict()[k], v) for k, v in state.items())
    assert all(p.grad is None for p in features.vae.parameters())
    assert not torch.equal(features.latent_mlp[0].weight, mlp_before)


def test_frozen_features_keep_their_initial_projection_and_pass_gradient_to_the_queries(vae_folder, batch):
    folder, _ = vae_folder
    torch.manual_seed(0)
    learned = features_from(folder)
    torch.manual_seed(0)
    frozen = features_from(folder, feature_training="frozen")
    assert all(p.requires_grad for p in learned.attention.parameters())
    assert not any(p.requires_grad for p in frozen.parameters())
    pairs = zip(learned.state_dict().values(), frozen.state_dict().values(), strict=True)
    assert all(torch.equal(a, b) for a, b in pairs)
    scene = queries(requires_grad=True)
    z_t, z_next = frozen(batch.images, scene), frozen.target(batch.next_images, scene)
    (z_t - z_next).pow(2).mean().backward()
    assert scene.grad is not None and scene.grad.abs().sum() > 0  # the planner still learns through z_w


def test_grid_features_are_the_pooled_latents_lifted_without_loss(vae_folder, batch):
    folder, _ = vae_folder
    grid = features_from(folder, features="grid", grid=(2, 3))
    assert not [p for p in grid.parameters() if p.requires_grad]  # nothing to learn, nothing to collapse
    z_t, z_next = grid(batch.images), grid.target(batch.next_images, queries())
    assert z_t.shape == (2, 2 * 2 * 3, WIDTH) and world_latent_tokens(grid.config, QUERIES, views=2) == 12
    latents = grid.latents(batch.images)  # (B, V, C, h, w)
    cells = torch.nn.functional.adaptive_avg_pool2d(latents.flatten(0, 1), (2, 3)).reshape(2, 2, -1, 6)
    # the lift has orthonormal directions: the latent cells come back exactly
    scale = (WIDTH / latents.shape[2]) ** 0.5
    recovered = (z_t @ grid.lift.T) / scale**2  # (B, V*6, C)
    torch.testing.assert_close(recovered, cells.transpose(2, 3).reshape(2, 12, -1), atol=1e-5, rtol=1e-5)
    # the lifted latent before the pooling (what warp_source: latent warps) averages over each cell to z_t
    fine = grid.fine_grid(batch.images)  # (B, V, h, w, D)
    assert fine.shape == (2, 2, *latents.shape[3:], WIDTH)
    pooled = torch.nn.functional.adaptive_avg_pool2d(fine.flatten(0, 1).permute(0, 3, 1, 2), (2, 3))
    torch.testing.assert_close(pooled.flatten(2).transpose(1, 2).reshape(2, 12, WIDTH), z_t, atol=1e-5, rtol=1e-5)
    # unlike the paper's extractor at initialisation, t and t + delta give clearly different latents
    vae_features = features_from(folder)
    scene = queries()
    paper = (vae_features(batch.images, scene) - vae_features.target(batch.next_images, scene)).pow(2).mean()
    ours = (z_t - z_next).pow(2).mean()
    assert ours / z_t.var() > 100 * paper / vae_features(batch.images, scene).var()


def test_latents_are_the_scaled_pooled_posterior_mean(vae_folder, batch):
    vae = load_vae(vae_folder[0])
    latents = encode_views(vae, batch.images, pool=2)
    assert latents.shape == (2, 2, 4, 8, 12)  # (B, V, C, h, w): 32 x 48 pixels, one downsampling, pooled by 2
    with torch.no_grad():
        mean = vae.encode(batch.images[0, :1].float() / 127.5 - 1).latent_dist.mean
    expected = torch.nn.functional.avg_pool2d(mean * vae.config.scaling_factor, 2)
    assert torch.allclose(latents[0, 0], expected[0], atol=1e-5)
    assert not latents.requires_grad


def test_frozen_vae_encodes_channels_last_to_row_major_latents(vae_folder, batch):
    row_major = encode_views(load_vae(vae_folder[0]), batch.images, pool=2)
    features = features_from(vae_folder[0])
    assert features.vae.encoder.conv_in.weight.is_contiguous(memory_format=torch.channels_last)
    latents = features.latents(batch.images)
    assert latents.is_contiguous()  # what the safetensors latent cache needs
    assert torch.allclose(latents, row_major, atol=1e-5)  # the same latents, to float rounding


def test_cache_hit_gives_identical_latents_without_encoding(vae_folder, batch):
    features = features_from(vae_folder[0], cache_latents=True).eval()
    calls = [0]
    features.vae.encoder.register_forward_hook(lambda *_: calls.__setitem__(0, calls[0] + 1))
    keys = ["scene-a-000", "scene-a-001"]
    first = features.latents(batch.images, keys)
    second = features.latents(batch.images, keys)
    assert calls[0] == 1 and torch.equal(first, second)
    assert torch.equal(features(batch.images, queries(), keys), features(batch.images, queries(), keys))
    assert calls[0] == 1
    features.latents(batch.images, ["scene-a-001", "scene-b-000"])  # one new sample: one more encoding
    assert calls[0] == 2 and len(features.cache) == 3
    features.target(batch.next_images, queries(), keys)  # the next frames have their own keys
    assert calls[0] == 3 and "scene-a-000@next" in features.cache


def test_target_without_gradient_by_default(vae_folder, batch):
    features = features_from(vae_folder[0])
    scene = queries(requires_grad=True)
    target = features.target(batch.next_images, scene)
    assert not target.requires_grad
    with_gradient = features.target(batch.next_images, scene, stop_gradient=False)
    assert with_gradient.requires_grad
    with_gradient.sum().backward()
    assert scene.grad is not None


def test_world_latents_for_both_feature_switches(vae_folder, batch):
    scene = queries(requires_grad=True)
    features = features_from(vae_folder[0])
    z_t, z_next = world_latents(features, batch, scene, encode_scene=None)
    assert z_t.shape == z_next.shape == (2, QUERIES, WIDTH)
    assert z_t.requires_grad and not z_next.requires_grad

    assert build_world_features(dataclasses.replace(CONFIG, features="scene"), TINY_VAE, WIDTH) is None
    seen = []

    def encode_scene(images, intrinsics, extrinsics):  # stands in for the planner's scene encoder
        seen.append(images)
        return torch.ones(len(images), QUERIES, WIDTH, requires_grad=True) * images.float().mean()

    z_t, z_next = world_latents(None, batch, scene, encode_scene)
    assert z_t is scene and seen[0] is batch.next_images and not z_next.requires_grad
    _, z_next = world_latents(None, batch, scene, encode_scene, stop_gradient_target=False)
    assert z_next.requires_grad


def test_sample_keys_read_the_tokens(batch):
    assert sample_keys(batch) is None  # the cue samples carry no token
    tokened = dataclasses.replace(batch, meta=[{"token": "train-s-000"}, {"token": "train-s-001"}])
    assert sample_keys(tokened) == ["train-s-000", "train-s-001"]


def test_small_vae_is_seeded_and_leaves_the_global_rng_alone():
    torch.manual_seed(5)
    expected = torch.rand(1)
    torch.manual_seed(5)
    first = build_small_vae(TINY_VAE, seed=1)
    assert torch.equal(torch.rand(1), expected)
    second = build_small_vae(TINY_VAE, seed=1)
    assert all(torch.equal(a, b) for a, b in zip(first.state_dict().values(), second.state_dict().values(),
                                                  strict=True))
