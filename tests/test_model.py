"""The planner's parts: positional embeddings by hand, backbones and their weight files, the decoder's
residual and command selection, and that inference reads nothing of the future."""

from __future__ import annotations

import dataclasses
import inspect
import math

import numpy as np
import pytest
import torch
import torchvision
from safetensors.torch import save_file

from dynflowdrive.config import ModelConfig
from dynflowdrive.data.sample import collate
from dynflowdrive.model.backbone import build_backbone, widen_input
from dynflowdrive.model.planner import Planner
from dynflowdrive.model.positional import fourier_features, ray_directions, sine_embedding_2d
from dynflowdrive.model.trajectory_decoder import select_command
from tests.fakes import CueDataset, Modified, predict, rig

H, W = 64, 112


def small_config(**changes) -> ModelConfig:
    return dataclasses.replace(ModelConfig(width=32, feedforward=64, scene_queries=4, num_modes=2), **changes)


def fake_batch(size: int = 2, views: int = 2):
    return collate([CueDataset(size, seed=0, views=views)[i] for i in range(size)])


def test_sine_embedding_by_hand():
    # one cell: normalised centre 0.5 -> angle pi for every coordinate; frequency 1 and 1/100 for D = 8
    embedding = sine_embedding_2d(1, 1, 8)
    angles = [math.pi, math.pi / 100]
    expected = [math.sin(a) for a in angles] + [math.cos(a) for a in angles]
    assert embedding.shape == (1, 8)
    assert embedding[0].tolist() == pytest.approx(expected * 2, abs=1e-6)
    # row-major over the grid: cell (0, 1) of a 2 x 3 grid has row angle pi / 2, column angle pi
    grid = sine_embedding_2d(2, 3, 4)
    assert grid[1].tolist() == pytest.approx([1.0, 0.0, 0.0, -1.0], abs=1e-6)
    with pytest.raises(ValueError, match="multiple of 4"):
        sine_embedding_2d(2, 2, 6)


def test_ray_directions_by_hand():
    intrinsics, extrinsics = (torch.from_numpy(a)[None] for a in rig(3, H, W))  # front, front right, front left
    centre = ray_directions(intrinsics, extrinsics, (1, 1), (H, W))  # (1, V, 1, 3)
    s, c = math.sin(math.radians(60)), math.cos(math.radians(60))
    torch.testing.assert_close(centre[0, :, 0], torch.tensor([[1.0, 0, 0], [c, -s, 0], [c, s, 0]]))
    # two cells across the front camera: centres at u = W/4 and 3W/4, i.e. x_cam = -0.5 and +0.5 (fx = W/2)
    halves = ray_directions(intrinsics[:, :1], extrinsics[:, :1], (1, 2), (H, W))[0, 0]
    norm = math.sqrt(1.25)
    torch.testing.assert_close(halves, torch.tensor([[1 / norm, 0.5 / norm, 0], [1 / norm, -0.5 / norm, 0]]))


def test_fourier_features_by_hand():
    features = fourier_features(torch.tensor([[0.25]]), 2)  # [x, sin(pi x), sin(2 pi x), cos(pi x), cos(2 pi x)]
    r = math.sqrt(0.5)
    assert features[0].tolist() == pytest.approx([0.25, r, 1.0, r, 0.0], abs=1e-6)


@pytest.mark.parametrize("name, channels", [("small_cnn", 128), ("resnet18", 512), ("resnet34", 512),
                                            ("resnet50", 2048), ("swin_t", 768)])
def test_backbones_build_offline(name, channels):
    backbone = build_backbone(name, "none")
    features = backbone(torch.zeros(1, 3, H, W))
    assert backbone.out_channels == channels
    expected = (8, 14) if name == "small_cnn" else (2, 4)  # stride 8, or stride 32 (rounded up)
    assert tuple(features.shape) == (1, channels, *expected)


def test_backbone_weights_from_local_files(tmp_path):
    torch.manual_seed(0)
    resnet = torchvision.models.resnet18(weights=None)
    torch.save(resnet.state_dict(), tmp_path / "resnet18.pth")  # pickled: read back with weights_only=True
    loaded = build_backbone("resnet18", str(tmp_path / "resnet18.pth"))
    torch.testing.assert_close(loaded.body[0].weight, resnet.conv1.weight)
    torch.testing.assert_close(loaded.body[7][1].conv2.weight, resnet.layer4[1].conv2.weight)
    torch.testing.assert_close(loaded.body[1].running_var, resnet.bn1.running_var)
    cnn = build_backbone("small_cnn")
    save_file(cnn.body.state_dict(), str(tmp_path / "cnn.safetensors"))
    again = build_backbone("small_cnn", str(tmp_path / "cnn.safetensors"))
    torch.testing.assert_close(again.body.state_dict(), cnn.body.state_dict())
    with pytest.raises(ValueError, match="does not match the backbone"):
        build_backbone("resnet34", str(tmp_path / "resnet18.pth"))
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        build_backbone("resnet18", str(tmp_path / "missing.pth"))


def test_outputs_select_the_command_modes():
    torch.manual_seed(0)
    planner = Planner(small_config(), num_future=6).eval()
    batch = fake_batch(3)
    batch.command[:] = torch.tensor([0, 2, 1])
    output = planner.forward_batch(batch)
    assert output.all_trajectories.shape == (3, 3, 2, 6, 3) and output.all_scores.shape == (3, 3, 2)
    assert output.trajectories.shape == (3, 2, 6, 3) and output.scores.shape == (3, 2)
    assert output.scene.shape == (3, 4, 32)
    for b, command in enumerate([0, 2, 1]):
        torch.testing.assert_close(output.trajectories[b], output.all_trajectories[b, command])
    best = output.scores.argmax(dim=1)
    torch.testing.assert_close(output.best_trajectory, output.trajectories[torch.arange(3), best])
    torch.testing.assert_close(planner.plan(batch), output.best_trajectory)  # evaluate.PlannerFn
    with pytest.raises(ValueError, match=r"command must be in \[0, 3\)"):
        select_command(output.all_scores, torch.tensor([0, 3, 1]))


def test_trajectory_is_anchor_plus_scaled_residual():
    anchors = torch.randn(3, 2, 6, 3)
    planner = Planner(small_config(anchors="kmeans", anchors_path="unused"), 6, anchors).eval()
    head = planner.decoder.trajectory_head[-1]
    torch.nn.init.zeros_(head.weight)
    with torch.no_grad():
        head.bias.copy_(torch.tensor([0.1, -0.2, 0.3] * 6))
    output = planner.forward_batch(fake_batch())
    expected = anchors + torch.tensor([0.1 * 10, -0.2 * 10, 0.3])  # x, y in units of trajectory_scale = 10 m
    torch.testing.assert_close(output.all_trajectories, expected.expand(2, -1, -1, -1, -1))


def test_inference_needs_no_next_images():
    assert "next_images" not in inspect.signature(Planner.forward).parameters
    torch.manual_seed(0)
    planner = Planner(small_config(), num_future=6)
    data = CueDataset(6, seed=1, views=2)
    zeroed = Modified(data, lambda i, s: dataclasses.replace(s, next_images=np.zeros_like(s.next_images),
                                                            next_valid=False))
    plain, blind = predict(planner, data, batch_size=4), predict(planner, zeroed, batch_size=4)
    for key in plain:
        np.testing.assert_array_equal(plain[key], blind[key])
    assert plain["trajectory"].shape == (6, 6, 3) and plain["scores"].shape == (6, 2)


def test_images_and_calibration_reach_the_output():
    torch.manual_seed(0)
    batch = fake_batch()
    sine, rays = (Planner(small_config(positional=kind), 6).eval() for kind in ("sine", "rays"))
    reference = {planner: planner.forward_batch(batch).all_trajectories for planner in (sine, rays)}
    moved = dataclasses.replace(batch, extrinsics=batch.extrinsics.flip(1))  # swap the two cameras' poses
    assert not torch.allclose(rays.forward_batch(moved).all_trajectories, reference[rays])
    torch.testing.assert_close(sine.forward_batch(moved).all_trajectories, reference[sine])  # index, not pose
    dark = dataclasses.replace(batch, images=torch.zeros_like(batch.images))
    assert not torch.allclose(sine.forward_batch(dark).all_trajectories, reference[sine])


def test_ego_status_only_in_the_variant():
    torch.manual_seed(0)
    batch = fake_batch()
    plain = Planner(small_config(), 6).eval()
    with pytest.raises(ValueError, match="ego_status must be given exactly when model.ego_status is true"):
        plain(batch.images, batch.intrinsics, batch.extrinsics, batch.command, batch.ego_status)
    diamond = Planner(small_config(ego_status=True), 6).eval()
    faster = dataclasses.replace(batch, ego_status=batch.ego_status * 2)
    assert not torch.allclose(diamond.forward_batch(faster).trajectories, diamond.forward_batch(batch).trajectories)
    with pytest.raises(ValueError, match="ego_status must be given"):
        diamond(batch.images, batch.intrinsics, batch.extrinsics, batch.command)


def test_ego_prior_moves_every_mode_of_a_command_and_starts_at_zero():
    anchors = torch.randn(3, 2, 6, 3)
    planner = Planner(small_config(ego_status=True, ego_prior=True, anchors="kmeans", anchors_path="unused"), 6,
                      anchors).eval()
    centred = anchors - anchors.mean(dim=1, keepdim=True)  # the prior carries the mean, the anchors the spread
    torch.testing.assert_close(planner.decoder.anchors, centred)
    torch.nn.init.zeros_(planner.decoder.trajectory_head[-1].weight)
    torch.nn.init.zeros_(planner.decoder.trajectory_head[-1].bias)
    batch = fake_batch()
    # zero-initialised: whatever the ego status, the prior adds nothing yet
    torch.testing.assert_close(planner.forward_batch(batch).all_trajectories, centred.expand(2, -1, -1, -1, -1))
    shift = torch.zeros(3, 6, 3)
    shift[1, :, 0] = torch.arange(1.0, 7.0)  # command left: x += 1..6 units of trajectory_scale (10 m)
    with torch.no_grad():
        planner.decoder.ego_prior[-1].bias.copy_(shift.flatten())
    moved = planner.forward_batch(batch).all_trajectories - centred
    torch.testing.assert_close(moved, (shift * torch.tensor([10.0, 10.0, 1.0]))[None, :, None].expand(2, -1, 2, -1, -1))


def test_ego_prior_learns_what_the_ego_status_says_faster():
    # scene queries carry nothing; the GT is the ego status' constant-velocity future. With the prior the
    # decoder's error after 100 steps is under 0.7 of the error without it (both from the same seed; 0.48 measured)
    from dynflowdrive.losses import closest_mode, winner_l1
    from dynflowdrive.model.trajectory_decoder import TrajectoryDecoder

    generator = torch.Generator().manual_seed(0)
    status = torch.rand(256, 5, generator=generator) * torch.tensor([12.0, 1.0, 2.0, 1.0, 0.2])
    times = torch.arange(1, 7) * 0.5
    gt = torch.stack([status[:, :1] * times, status[:, 1:2] * times, torch.zeros(256, 6)], dim=-1)  # (B, 6, 3)
    mask = torch.ones(256, 6, dtype=torch.bool)
    errors = {}
    for prior in (False, True):
        torch.manual_seed(0)
        decoder = TrajectoryDecoder(small_config(ego_status=True, ego_prior=prior), 6)
        optimiser = torch.optim.AdamW(decoder.parameters(), lr=1e-3)
        scene = torch.zeros(64, 4, 32)
        for _ in range(100):
            index = torch.randint(256, (64,), generator=generator)
            trajectories = decoder(scene, status[index])[0][:, 2]  # command straight: (64, N, 6, 3)
            loss = winner_l1(trajectories, gt[index], mask[index], closest_mode(trajectories, gt[index], mask[index]))
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        errors[prior] = loss.item()
    assert errors[True] < 0.7 * errors[False], errors


def test_score_head_reads_its_trajectory_only_with_the_switch_and_does_not_move_it():
    batch = fake_batch()
    for reads in (False, True):
        torch.manual_seed(0)
        planner = Planner(small_config(score_reads_trajectory=reads), 6)
        before = planner.forward_batch(batch).all_scores
        with torch.no_grad():
            planner.decoder.trajectory_head[-1].bias.add_(0.5)  # every mode moves by 5 m, 5 m, 0.5 rad
        after = planner.forward_batch(batch)
        assert torch.equal(before, after.all_scores) != reads
        after.all_scores.sum().backward()  # L_score's gradient never reaches the trajectory head
        assert all(p.grad is None or not p.grad.any() for p in planner.decoder.trajectory_head.parameters())


def test_shape_errors_say_what_they_got():
    planner = Planner(small_config(), 6)
    batch = fake_batch()
    with pytest.raises(ValueError, match=r"images must be \(B, V, 3, H, W\), got \(2, 3, 64, 112\)"):
        planner(batch.images[:, 0], batch.intrinsics, batch.extrinsics, batch.command)
    with pytest.raises(ValueError, match=r"extrinsics must be \(B, V, 4, 4\) like intrinsics, got \(2, 1, 4, 4\)"):
        planner(batch.images, batch.intrinsics, batch.extrinsics[:, :1], batch.command)
    with pytest.raises(ValueError, match=r"3 views exceed model.max_views=2"):
        Planner(small_config(max_views=2), 6)(*[x[:, [0, 1, 1]] for x in (batch.images, batch.intrinsics,
                                                                         batch.extrinsics)], batch.command)


def test_widened_first_convolution_first_computes_what_the_original_did():
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(3, 8, 3, padding=1)
    wide = widen_input(conv, 6)
    x, extra = torch.randn(2, 3, 9, 9), torch.randn(2, 3, 9, 9)
    torch.testing.assert_close(wide(torch.cat([x, extra], dim=1)), conv(x))
    assert widen_input(conv, 3) is conv
    backbone = build_backbone("resnet18", in_channels=6)
    assert backbone(torch.randn(1, 6, 64, 64)).shape == (1, 512, 2, 2)
    with pytest.raises(ValueError, match=r"images must be \(N, 6, H, W\), got \(1, 3, 64, 64\)"):
        backbone(torch.randn(1, 3, 64, 64))


def test_history_planner_sees_the_change_since_the_previous_frame():
    torch.manual_seed(0)
    batch = fake_batch()
    still = dataclasses.replace(batch, prev_images=batch.images.clone())
    moved = dataclasses.replace(batch, prev_images=batch.images.roll(5, dims=-1))
    temporal = Planner(small_config(history=True), 6).eval()
    assert not torch.allclose(temporal.forward_batch(still).all_trajectories,
                              temporal.forward_batch(moved).all_trajectories)
    with pytest.raises(ValueError, match="the batch has none: load the data with data.history: true"):
        temporal.forward_batch(batch)
    with pytest.raises(ValueError, match="prev_images must be given exactly when model.history is true"):
        Planner(small_config(), 6)(batch.images, batch.intrinsics, batch.extrinsics, batch.command,
                                   prev_images=batch.images)
