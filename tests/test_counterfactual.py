"""Counterfactual futures: the kinematic family, the rendered pose, the cache and the training terms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dynflowdrive.config import Config, DataConfig, VaeConfig, WorldModelConfig, config_from_dict, config_to_dict
from dynflowdrive.data.sample import collate
from dynflowdrive.data.synthetic import counterfactual as cf
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.geometry import planar as geo
from dynflowdrive.model import latent_store
from dynflowdrive.model.world_features import COUNTERFACTUAL_SUFFIX, build_world_features, encode_views

TINY_VAE = VaeConfig(block_out_channels=(8, 16), norm_num_groups=8, latent_channels=4)
GRID = WorldModelConfig(kind="flow", features="grid", loss_modes="gt", counterfactuals=2, cache_latents=True,
                        heads=4, feedforward=64, width=32)


def test_the_family_integrates_to_known_answers():
    straight = cf.kinematic_trajectory(8.0, 0.0, 0.0, 6)
    np.testing.assert_allclose(straight[:, 0], 4.0 * np.arange(1, 7), atol=1e-5)  # 8 m/s, 0.5 s apart
    assert np.abs(straight[:, 1:]).max() == 0.0
    stop = cf.kinematic_trajectory(2.0, -2.5, 0.0, 4)  # stops after 0.8 s, v0^2 / (2a) = 0.8 m on
    np.testing.assert_allclose(stop[1:, 0], 0.8, atol=1e-5)
    np.testing.assert_allclose(stop[0, 0], 2.0 * 0.5 - 0.5 * 2.5 * 0.25, atol=1e-5)
    arc = cf.kinematic_trajectory(10.0, 0.0, 0.02, 6)  # a circle of radius 50 m: yaw = s / R
    distance = 5.0 * np.arange(1, 7)
    np.testing.assert_allclose(arc[:, 2], distance * 0.02, atol=1e-5)
    np.testing.assert_allclose(arc[:, 0], 50 * np.sin(distance / 50), atol=1e-3)
    np.testing.assert_allclose(arc[:, 1], 50 * (1 - np.cos(distance / 50)), atol=1e-3)


def test_alternatives_are_distinct_members_drawn_repeatably():
    first = cf.alternatives(6.0, 4, 6, cf.scene_rng(0, 0, 3, 7))
    again = cf.alternatives(6.0, 4, 6, cf.scene_rng(0, 0, 3, 7))
    other = cf.alternatives(6.0, 4, 6, cf.scene_rng(0, 0, 3, 8))
    assert first.shape == (4, 6, 3) and np.array_equal(first, again) and not np.array_equal(first, other)
    assert len({tuple(np.round(t[-1], 4)) for t in first}) == 4
    with pytest.raises(ValueError, match=r"world_model.counterfactuals must be in \[1, 9\], got 10"):
        cf.alternatives(6.0, 10, 6, np.random.default_rng(0))


def test_local_to_world_composes_the_ego_frame():
    pose = np.array([10.0, -2.0, math.pi / 2])
    np.testing.assert_allclose(geo.local_to_world(np.array([3.0, 1.0, 0.25]), pose), [9.0, 1.0, math.pi / 2 + 0.25],
                               atol=1e-12)


def test_the_gt_trajectory_renders_the_logged_next_frame(tiny_dataset):
    root, _ = tiny_dataset
    dataset = SyntheticDataset(root, "train", DataConfig(delta=3))
    scene = cf.FutureRenderer(root / dataset.scene_names[0], dataset.manifest["world"])
    sample = dataset[2]
    log = dataset.scene(0).log
    steps = log["keyframe_steps"]
    # the pose the trajectory reaches at t + delta is the logged one
    reached = geo.local_to_world(sample.gt_trajectory[2].astype(np.float64), log["ego"][steps[2], :3])
    reached[2] = geo.wrap_angle(reached[2])
    np.testing.assert_allclose(reached, log["ego"][steps[5], :3], atol=1e-4)
    image = scene.render(2, sample.gt_trajectory[None], 3)[0].astype(int)
    difference = np.abs(image - sample.next_images.astype(int))  # only the map's stored rounding differs
    assert difference.mean() < 1.0 and (difference > 8).mean() < 0.01
    shifted = sample.gt_trajectory.copy()
    shifted[:, 1] += 2.0
    assert np.abs(scene.render(2, shifted[None], 3)[0].astype(int) - sample.next_images).mean() > 5.0
    with pytest.raises(ValueError, match="key frame 6 \\+ delta 3 is outside the scene's 8 key frames"):
        scene.render(6, sample.gt_trajectory[None], 3)


def features():
    return build_world_features(GRID, TINY_VAE, 32)


def test_rendered_trajectories_read_like_the_logged_future(tiny_dataset):
    from dynflowdrive.evaluation.world_health import render_trajectories

    root, _ = tiny_dataset
    dataset = SyntheticDataset(root, "train", DataConfig(delta=3))
    wf = features()
    samples = [1, 2]
    batch = collate([dataset[i] for i in samples])
    shifted = batch.gt_trajectory.clone()
    shifted[..., 1] += 2.0
    paths = torch.stack([batch.gt_trajectory, shifted], dim=1)  # (B, 2, T, 3): the GT, then 2 m to the left
    futures = render_trajectories(dataset, samples, wf, None, paths.numpy())
    assert futures.latents.shape == (2, 2, *wf(batch.next_images).shape[1:]) and futures.valid.all()
    logged = wf(batch.next_images)  # (B, Ns, D): the logged next frame, read the same way
    gt_gap = (futures.latents[:, 0] - logged).abs().mean()
    assert gt_gap < 0.05 * (futures.latents[:, 1] - logged).abs().mean()  # only the map's stored rounding differs
    last = len(dataset.scene(0).images) - 1  # a key frame without a frame at t + delta renders nothing
    assert not render_trajectories(dataset, [last - 1], wf, None, paths[:1].numpy()).valid.any()


def test_the_cache_holds_each_alternative_s_future_and_resumes(tiny_dataset, tmp_path, monkeypatch):
    root, _ = tiny_dataset
    dataset = SyntheticDataset(root, "train", DataConfig(delta=3))
    wf = features()
    folder = latent_store.prepare_counterfactuals(wf, dataset, tmp_path, count=2, progress=False)
    assert folder.name.startswith("counterfactuals-train-") and len(list(folder.glob("*.safetensors"))) == 1
    frames = len(dataset.scene(0).images)
    assert len(wf.counterfactual_trajectories) == frames - 3  # the key frames with a frame at t + delta
    sample = dataset[1]
    token = sample.meta["token"]
    paths = wf.counterfactual_trajectories[token]
    scene = cf.FutureRenderer(root / dataset.scene_names[0], dataset.manifest["world"])
    np.testing.assert_allclose(paths.numpy(), cf.alternatives(scene.ego_speed(1), 2, 6, cf.scene_rng(0, 0, 0, 1)))
    rendered = torch.from_numpy(scene.render(1, paths.numpy(), 3))  # (A, V, 3, H, W)
    torch.testing.assert_close(wf.cache[token + COUNTERFACTUAL_SUFFIX].float(), encode_views(wf.vae, rendered, 2),
                               atol=3e-3, rtol=3e-3)
    assert dataset[frames - 1].meta["token"] not in wf.counterfactual_trajectories
    monkeypatch.setattr(latent_store, "encode_counterfactual_scene", lambda *a, **k: pytest.fail("encoded again"))
    again = features()
    assert latent_store.prepare_counterfactuals(again, dataset, tmp_path, count=2, progress=False) == folder
    assert latent_store.counterfactual_folder(tmp_path, again, dataset, 3) != folder  # another count, another cache



HOLD_AND_WRITE = """
import sys, time, torch
from pathlib import Path
from safetensors.torch import save
from dynflowdrive.io.outputs import lock_path, try_lock
path = Path(sys.argv[1])
with try_lock(lock_path(path)) as owner:
    assert owner is None
    print("held", flush=True)
    time.sleep(1.0)
    path.write_bytes(save({"x": torch.tensor([100])}))
"""


def test_processes_sharing_a_store_split_its_scenes(tmp_path):
    import os
    import subprocess
    import sys
    from types import SimpleNamespace

    from safetensors.torch import load_file

    from dynflowdrive.io.outputs import lock_path, try_lock

    dataset = SimpleNamespace(scene_names=[f"train/scene_{i}" for i in range(4)])
    folder = tmp_path / "store"
    folder.mkdir()
    with try_lock(lock_path(folder / "x")) as owner:  # held here: a second open of it is refused with our pid
        assert owner is None
        with try_lock(lock_path(folder / "x")) as again:
            assert again == str(os.getpid())
    # scene 1 is another process's (it holds the lock, then writes the file); scene 3's lock file is a dead
    # process's (no lock held on it): taken over
    lock_path(latent_store.scene_file(folder, dataset, 3)).write_text("999999999")
    other = subprocess.Popen([sys.executable, "-c", HOLD_AND_WRITE, str(latent_store.scene_file(folder, dataset, 1))],
                             stdout=subprocess.PIPE, text=True)
    assert other.stdout.readline().strip() == "held"
    encoded = []

    def encode(i):
        encoded.append(i)
        return {"x": torch.tensor([i])}

    latent_store.write_scene_files(folder, dataset, encode, {}, "test", progress=False, poll=0.05)
    assert other.wait(timeout=300) == 0
    assert encoded == [0, 2, 3]  # not scene 1, whose file came from the other process
    assert [int(load_file(latent_store.scene_file(folder, dataset, i))["x"]) for i in range(4)] == [0, 100, 2, 3]
    assert sorted(p.name for p in folder.iterdir()) == [f"scene_{i}.safetensors" for i in range(4)]  # no lock left

def cached_module(root, cache, world: dict, selection: dict | None = None):
    """(config, a tiny PlannerModule on GRID with ``world`` over it, the train split) with the split's latents and
    its 2 counterfactual alternatives cached in ``cache``."""
    from dynflowdrive.train.module import PlannerModule

    base = config_to_dict(Config())
    base["world_model"] = {**config_to_dict(GRID), "vae_path": "", **world}
    base["vae"] = config_to_dict(TINY_VAE)
    base["model"].update(width=32, scene_queries=4, heads=2, feedforward=64)
    base["selection"].update(selection or {})
    config = config_from_dict(base)
    module = PlannerModule(config)
    dataset = SyntheticDataset(root, "train", config.data)
    latent_store.prepare_latents(module.world_features, dataset, cache, progress=False)
    latent_store.prepare_counterfactuals(module.world_features, dataset, cache, 2, progress=False)
    return config, module, dataset


@pytest.mark.parametrize("warp", [None, "latent", "pixels"])
def test_training_sends_each_alternative_toward_its_own_future(tiny_dataset, tmp_path, warp):
    # warp: every rollout starts from the ego-motion warp of the finer latent (warp_source: latent) or of the cameras
    # (pixels)
    from dynflowdrive.train.world_terms import loss_terms, selected_modes, world_terms

    config, module, dataset = cached_module(tiny_dataset[0], tmp_path,
                                            {"ego_warp": warp is not None, "warp_source": warp or "grid"})
    module.eval()
    batch = collate([dataset[i] for i in (0, 1, len(dataset) - 1)])  # the last one has no future
    output = module.planner.forward_batch(batch)
    torch.manual_seed(0)
    terms = world_terms(module.world_model, module.world_features, config, batch, output, module.planner.encoder)
    assert terms.counterfactual_reconstruction.shape == terms.counterfactual_flow.shape == (3, 2)
    assert terms.counterfactual_valid.tolist() == [True, True, False]
    # each alternative's rollout is scored against its own rendered future, not against the logged one
    paths, targets, _ = module.world_features.counterfactuals(list(m["token"] for m in batch.meta), output.scene)
    world = module.world_model
    rollout = world.rollout(terms.z_t, paths, world.condition(terms.z_t, paths, terms.source)).final
    expected = (rollout - targets).pow(2).mean(dim=(2, 3))
    torch.testing.assert_close(terms.counterfactual_reconstruction, expected)
    assert (terms.source is not None) == (warp is not None)
    if warp == "latent":  # the source is the finer latent, and the rollouts start from its warp, not from z_t's cells
        rows, columns = config.world_model.grid
        assert terms.source.shape[:2] == (3, terms.z_t.shape[1] // (rows * columns)) and terms.source.shape[-1] == 32
    if warp == "pixels":  # the cameras at t, warped and read again: to the pose at t, z_t itself
        assert torch.equal(terms.source.images, batch.images)
        standing = torch.zeros_like(paths[:, :1])
        torch.testing.assert_close(world.start(terms.z_t, standing, terms.source)[:, 0], terms.z_t, atol=1e-4,
                                   rtol=1e-4)
    if warp:
        from_cells = world.rollout(terms.z_t, paths, world.condition(terms.z_t, paths)).final
        assert not torch.allclose(rollout, from_cells)
    assert not torch.allclose(expected, (rollout - terms.z_next[:, None]).pow(2).mean(dim=(2, 3)))
    selected, closest = selected_modes(config, batch, output, terms)
    rec, _ = loss_terms(config, batch, terms, selected, closest)
    gt_valid = batch.next_valid & batch.gt_trajectory_mask.all(dim=1)
    gt_term = terms.gt_reconstruction[gt_valid].mean()
    torch.testing.assert_close(rec, 0.5 * (gt_term + terms.counterfactual_reconstruction[:2].mean()))


@pytest.mark.parametrize("warp", ["latent", "pixels"])
def test_the_live_reading_trains_its_world_model_beside_the_planner_not_through_it(tiny_dataset, tmp_path, warp):
    # the live reading's world losses read the GT and its counterfactuals from the frozen latent grid: the planner
    # gets no gradient from them, so its Dyn-WM row is vanilla's planner and its MS row (planner_gradient: false)
    # DynFlowDrive's, with paired seeds (results/live_trunk/README.md "The pixels' row at the suite's budget")
    from dynflowdrive.train.world_terms import loss_terms, selected_modes, world_terms

    live = {"ego_warp": True, "warp_source": warp, "field": "conv", "alpha": 0.0, "target": "velocity",
            "zero_time_share": 0.5}
    config, module, dataset = cached_module(tiny_dataset[0], tmp_path, live,
                                            {"criterion": "l2_rec_stability", "normalise": "spread"})
    batch = collate([dataset[i] for i in (0, 1, 2)])
    output = module.planner.forward_batch(batch)
    terms = world_terms(module.world_model, module.world_features, config, batch, output, module.planner.encoder,
                        generator=torch.Generator().manual_seed(0))
    selected, closest = selected_modes(config, batch, output, terms)
    rec, flow = loss_terms(config, batch, terms, selected, closest)
    assert rec > 0 and flow > 0 and terms.counterfactual_valid.all()
    (rec + flow).backward()
    assert all(p.grad is None or not p.grad.any() for p in module.planner.parameters())
    assert any(p.grad is not None and p.grad.any() for p in module.world_model.parameters())
    assert terms.stability.std(dim=1).min() > 0  # the modes' criterion still reads the world model


def test_the_warped_cameras_are_stored_once_and_start_the_teacher_forced_rollouts(tiny_dataset, tmp_path,
                                                                                  monkeypatch):
    # warp_source pixels: the GT's and the alternatives' starts are the same at every visit, so training reads them
    from dynflowdrive.train.module import PlannerModule
    from dynflowdrive.train.world_terms import world_terms

    config, module, dataset = cached_module(tiny_dataset[0], tmp_path, {"ego_warp": True, "warp_source": "pixels",
                                                                         "latent_cache_dir": str(tmp_path)})
    module.eval()
    world, wf = module.world_model, module.world_features
    batch = collate([dataset[i] for i in (0, 1, len(dataset) - 1)])  # the last: no future, no alternatives
    output = module.planner.forward_batch(batch)

    def terms():
        return world_terms(world, wf, config, batch, output, module.planner.encoder,
                           generator=torch.Generator().manual_seed(0))

    computed = terms()
    warps = []
    original = world.warp.warp_images
    monkeypatch.setattr(world.warp, "warp_images", lambda *a: warps.append(len(a[0])) or original(*a))
    terms()
    assert warps == [3 * 6, 3 * 3]  # without the store: the planner's 6 modes, then the GT and its 2 alternatives

    world.prepare(wf, dataset, progress=False)  # what training's loop calls before the first step
    folders = list(tmp_path.glob("warped-train-*"))
    assert len(folders) == 1 and len(list(folders[0].glob("*.safetensors"))) == 1
    assert len(wf.warped_poses) == len(dataset)  # every key frame, with or without alternatives
    keys = [meta["token"] for meta in batch.meta]
    paths, _, valid = wf.counterfactuals(keys, output.scene)
    conditions = torch.cat([batch.gt_trajectory[:, None], paths], dim=1)  # (B, 3, T, 3) as training forms them
    stored = wf.warped_starts(keys, conditions[:, :, 2])
    torch.testing.assert_close(stored, world.start(computed.z_t, conditions, computed.source), atol=1e-5, rtol=1e-5)
    assert not valid[2] and torch.equal(wf.warped_poses[keys[2]][1:], torch.zeros(2, 3))
    warps.clear()
    read = terms()
    assert warps == [3 * 6]  # the teacher-forced starts came from the store
    torch.testing.assert_close(read.gt_reconstruction, computed.gt_reconstruction, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(read.counterfactual_reconstruction, computed.counterfactual_reconstruction,
                               atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(read.counterfactual_flow, computed.counterfactual_flow, atol=1e-5, rtol=1e-5)
    moved = conditions[:, :, 2].clone()
    moved[0, 1, 0] += 0.5  # other poses than those stored: computed, not read
    assert wf.warped_starts(keys, moved) is None and wf.warped_starts(None, moved) is None

    monkeypatch.setattr(latent_store, "encode_warped_scene", lambda *a, **k: pytest.fail("encoded again"))
    again = PlannerModule(config).eval()
    again.world_model.prepare(again.world_features, dataset, progress=False)
    assert torch.equal(again.world_features.cache[keys[0] + "@warped"], wf.cache[keys[0] + "@warped"])
    assert latent_store.warped_folder(tmp_path, wf, dataset, 2, 4) != folders[0]  # another warp, another store


def test_counterfactuals_need_teacher_forcing_and_cached_vae_latents():
    with pytest.raises(ValueError, match="counterfactuals needs loss_modes: gt"):
        WorldModelConfig(kind="flow", counterfactuals=2, cache_latents=True)
    with pytest.raises(ValueError, match="counterfactuals needs features vae or grid with cache_latents: true"):
        WorldModelConfig(kind="flow", counterfactuals=2, loss_modes="gt", features="scene", cache_latents=True)
    with pytest.raises(ValueError, match="counterfactuals"):
        WorldModelConfig(kind="flow", counterfactuals=2, loss_modes="gt")
