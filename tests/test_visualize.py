"""`dynflowdrive visualize`: the camera projection by hand, the latent path and its PCA, the world-model file,
the PNGs and the command.

A module-scoped tiny DynFlowDrive run (the sizes of tests/test_variants.py, 6 steps on the tiny synthetic world
of tests/conftest.py) backs the world-model and command tests; a vanilla run of 4 steps on fake samples
(tests/fakes.py) backs the no-flow case. The camera rig of tests/fakes.py is a 90-degree pinhole (fx = fy = W/2,
principal point (W/2, H/2)) at x = 1 m, z = 1.6 m looking forward, so projections can be worked out on paper.
"""

from __future__ import annotations

import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from matplotlib.image import imread
from safetensors.torch import load_file

from dynflowdrive.cli import main
from dynflowdrive.compose import compose_config
from dynflowdrive.data.sample import collate
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.evaluation.flow_world import load_flow_world, rollout_path
from dynflowdrive.flow.euler import euler_rollout
from dynflowdrive.losses import trajectory_distance
from dynflowdrive.train.checkpoint import load_planner, world_weights_path
from dynflowdrive.train.loop import train
from dynflowdrive.train.world_terms import world_terms
from dynflowdrive.viz.figures import (
    CHOSEN_COLOUR,
    GT_COLOUR,
    bev_figure,
    front_view,
    ground_polyline,
    pca_2d,
    project_to_image,
    sample_indices,
    visible_runs,
    visualize,
    visualize_checkpoint,
)
from tests.fakes import CueDataset, rig
from tests.test_train import KeepModule

pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.filterwarnings("ignore:You defined a `validation_step` but have no `val_dataloader`")]

TINY = ["model.width=32", "model.scene_queries=4", "model.heads=2", "model.feedforward=64",
        "model.encoder_layers=1", "model.decoder_layers=1", "world_model.width=32", "world_model.heads=2",
        "world_model.feedforward=64", "world_model.layers=1", "world_model.vae_path=",
        "vae.block_out_channels=[8,16]", "vae.norm_num_groups=8", "data.workers=0", "train.batch_size=4",
        "train.lr=0.001", "train.warmup_steps=2", "train.log_every=1", "train.max_epochs=100"]
H, W = 64, 112  # the fake rig: fx = fy = 56, principal point (56, 32)


@pytest.fixture(scope="module")
def flow_run(one_thread, tiny_dataset, tmp_path_factory):
    root, _ = tiny_dataset
    config = compose_config(["experiment=dynflowdrive", "setting=plain", *TINY, "train.max_steps=6"])
    keep = KeepModule()
    out = tmp_path_factory.mktemp("visualize_flow_run")
    path = train(config, out, SyntheticDataset(root, "train", config.data), None, verbose=False, callbacks=[keep])
    return SimpleNamespace(root=root, config=config, path=path, module=keep.module)


def colour_pixels(png, colour: str, tolerance: float = 0.08) -> int:
    """How many pixels of a PNG are within ``tolerance`` of a hex colour in every channel."""
    rgb = np.array([int(colour[i:i + 2], 16) / 255 for i in (1, 3, 5)])
    image = imread(png)[..., :3]
    return int((np.abs(image - rgb) < tolerance).all(axis=-1).sum())


def assert_not_blank(png) -> None:
    image = imread(png)[..., :3]
    assert image.shape[0] > 200 and image.shape[1] > 200, image.shape
    assert image.std() > 0.05, f"{png.name} is nearly uniform"
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 100, f"{png.name} has few colours"


# --- geometry by hand ------------------------------------------------------------------------------------

def test_projection_by_hand_and_points_behind_dropped():
    intrinsics, extrinsics = rig(1, H, W)
    points = np.array([[11.0, 0.0, 1.6],   # on the optical axis, 10 m ahead: the principal point
                       [9.0, 0.0, 0.0],    # ground 8 m ahead: 1.6 m below the axis -> row 32 + 56 * 1.6 / 8
                       [5.0, 2.0, 1.6],    # 4 m ahead, 2 m left: column 56 - 56 * 2 / 4
                       [-3.0, 0.0, 0.0],   # behind the camera
                       [1.05, 0.0, 1.6]])  # 5 cm ahead, inside the near plane
    uv, in_front = project_to_image(points, intrinsics[0], extrinsics[0], H, W)
    np.testing.assert_allclose(uv[:3], [[56.0, 32.0], [56.0, 43.2], [28.0, 32.0]], atol=1e-9)
    assert in_front.tolist() == [True, True, True, False, False]
    assert np.isnan(uv[3]).all()


def test_front_view_is_the_camera_looking_along_ego_x():
    _, extrinsics = rig(6, H, W)  # front, front right, front left, back, ...
    assert front_view(extrinsics) == 0
    assert front_view(extrinsics[[3, 1, 0, 2]]) == 2


def test_ground_line_is_clipped_at_the_near_plane():
    intrinsics, extrinsics = rig(1, H, W)
    points = ground_polyline(np.array([[5.0, 0.0], [10.0, 0.0]]))  # from the rear axle, straight ahead
    assert points[0].tolist() == [0.0, 0.0, 0.0] and points[-1].tolist() == [10.0, 0.0, 0.0]
    assert np.allclose(np.diff(points[:, 0]), 0.25)
    uv, in_front = project_to_image(points, intrinsics[0], extrinsics[0], H, W)
    assert in_front.tolist() == (points[:, 0] > 1.1 + 1e-9).tolist()  # depth x - 1 must exceed 0.1 m
    runs = visible_runs(uv, in_front)
    assert len(runs) == 1 and len(runs[0]) == in_front.sum()
    np.testing.assert_allclose(runs[0][-1], [56.0, 32.0 + 56.0 * 1.6 / 9.0])  # 10 m: depth 9 m
    pattern = np.array([False, True, True, False, True, False, True, True, True])
    assert [len(r) for r in visible_runs(np.arange(18.0).reshape(9, 2), pattern)] == [2, 3]  # a lone point is no line


def test_rollout_path_rebuilds_every_euler_step():
    def field(z, s):
        return torch.sin(3 * z) - s

    z0 = torch.randn(2, 3, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    final, velocities = euler_rollout(field, z0, 4)
    expected, z = [z0], z0
    for k in range(4):
        z = z + 0.25 * field(z, torch.tensor(k / 4, dtype=torch.float64))
        expected.append(z)
    torch.testing.assert_close(rollout_path(final, velocities), torch.stack(expected), atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match=r"velocities must be \(K, \*final.shape\)"):
        rollout_path(final, velocities[:, :1])


def test_pca_of_points_on_a_line_and_on_a_plane():
    t = torch.tensor([0.0, 1.0, 3.0, 4.5], dtype=torch.float64)
    direction = torch.tensor([0.0, 1.2, 0.0, -1.6, 0.0], dtype=torch.float64)  # length 2
    line = torch.tensor([1.0, -2.0, 0.5, 3.0, 7.0], dtype=torch.float64) + t[:, None] * direction
    coordinates, explained = pca_2d(line)
    np.testing.assert_allclose(coordinates[:, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(coordinates[:, 0] - coordinates[0, 0]), 2.0 * t, atol=1e-12)
    np.testing.assert_allclose(explained, [1.0, 0.0], atol=1e-12)
    # a +-3 by +-1 rectangle's corners: variances 9 and 1 along two orthogonal axes
    u, v = torch.eye(6, dtype=torch.float64)[:2]
    corners = torch.stack([a * 3 * u + b * v for a in (-1, 1) for b in (-1, 1)])
    _, explained = pca_2d(corners)
    np.testing.assert_allclose(explained, [0.9, 0.1], atol=1e-12)


def test_samples_are_spread_over_the_split():
    assert sample_indices(10, 4) == [0, 3, 6, 9]
    assert sample_indices(3, 8) == [0, 1, 2]
    assert sample_indices(0, 5) == [] and sample_indices(5, 0) == []


# --- the training-time world model ----------------------------------------------------------------------

def test_world_weights_file_holds_the_world_model_only(flow_run):
    world = load_file(str(world_weights_path(flow_run.path)))
    assert world and all(k.startswith(("world_model.", "world_features.")) for k in world)
    assert not [k for k in world if k.startswith("world_features.vae.")]  # frozen: rebuilt from the seed or path
    module_state = flow_run.module.state_dict()
    for name, tensor in world.items():
        torch.testing.assert_close(tensor, module_state[name].cpu(), atol=0, rtol=0)
    planner_keys = set(load_file(str(flow_run.path)))
    assert not [k for k in planner_keys if "world" in k]  # the inference checkpoint stays free of it


def test_rebuilt_world_model_matches_the_training_module(flow_run):
    planner, config = load_planner(flow_run.path)
    flow, note = load_flow_world(flow_run.path, config)
    assert note is None
    dataset = SyntheticDataset(flow_run.root, "val", config.data)
    batch = collate([dataset[i] for i in range(2)])
    module = flow_run.module.eval()
    with torch.no_grad():
        output = module.planner.forward_batch(batch)
        terms = world_terms(module.world_model, module.world_features, module.config, batch, output,
                            module.planner.encoder)
        _, losses = module._losses(batch, output)  # training's n*
    for b in range(2):
        one = collate([dataset[b]])
        with torch.inference_mode():
            output = planner.forward_batch(one)
        modes = flow.modes(one, output, planner)
        np.testing.assert_allclose(modes.stability, terms.stability[b].numpy(), atol=1e-5)
        expected_l2 = trajectory_distance(output.trajectories, one.gt_trajectory, one.gt_trajectory_mask)[0]
        np.testing.assert_allclose(modes.l2, expected_l2.numpy(), atol=1e-6)
        steps = config.world_model.num_steps
        assert modes.path.shape == (config.model.num_modes, steps + 1, config.model.scene_queries * config.model.width)
        assert modes.winner == int(losses["selected"][b])  # one function gives both the same n*


def test_missing_world_file_skips_the_flow_figures_with_a_note(flow_run, tmp_path):
    for suffix in (".safetensors", ".json"):  # the planner checkpoint alone
        shutil.copy(flow_run.path.with_suffix(suffix), tmp_path / f"alone{suffix}")
    pictures = visualize_checkpoint(tmp_path / "alone.safetensors", flow_run.root, tmp_path / "out", samples=1,
                                    progress=False)
    assert len(pictures.notes) == 1 and "alone.world.safetensors does not exist" in pictures.notes[0]
    assert sorted(p.name.rsplit("_", 1)[1] for p in pictures.images) == ["bev.png", "camera.png"]


# --- the pictures and the command -----------------------------------------------------------------------

def test_cli_writes_every_picture_and_the_index(flow_run, tmp_path, capsys):
    out = tmp_path / "pictures"
    assert main(["visualize", "--checkpoint", str(flow_run.path), "--data", str(flow_run.root), "--out", str(out),
                 "--samples", "2", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert f"wrote 7 images to {out}" in printed and "world-model health over" in printed
    dataset = SyntheticDataset(flow_run.root, "val", flow_run.config.data)
    stems = [f"{rank:03d}_{dataset[i].meta['token']}" for rank, i in enumerate(sample_indices(len(dataset), 2))]
    expected = {f"{stem}_{kind}.png" for stem in stems for kind in ("bev", "camera", "flow")}
    expected |= {"flow_stability_vs_l2.png", "index.md"}
    assert {p.name for p in out.iterdir()} == {*expected, ".dynflowdrive.json"}  # the marker: a folder of ours
    index = (out / "index.md").read_text()
    for name in expected - {"index.md"}:
        assert_not_blank(out / name)
        assert f"({name})" in index
    for stem in stems:
        assert colour_pixels(out / f"{stem}_bev.png", CHOSEN_COLOUR) > 20  # the chosen mode is drawn
        assert colour_pixels(out / f"{stem}_bev.png", GT_COLOUR) > 20


def test_world_health_command_writes_its_figures_and_keeps_foreign_files(flow_run, tmp_path, capsys):
    import json

    out = tmp_path / "health.json"
    assert main(["world-health", "--checkpoint", str(flow_run.path), "--data", str(flow_run.root), "--limit", "6",
                 "--batch-size", "3", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "world-model health over" in printed and "counterfactual ranking" in printed
    health = json.loads(out.read_text())
    assert health["format"].startswith("dynflowdrive world-health") and 0 < health["samples"] <= 6
    assert health["latent_change"] > 0 and health["rollout_skill"] < 1.0
    assert 0.0 <= health["counterfactual_ranking"] <= 1.0 and set(health["counterfactual_by_kind"]) == {
        "left", "right", "slower", "faster", "other"}
    assert health["mode_spread_s"] >= 0 and health["noise_spread_s"] == 0.0  # rollouts start from the clean z_w(t)
    assert 0.0 <= health["nstar_changed"] <= 1.0 and "rendered_ranking" not in health  # only when asked for
    rendered = tmp_path / "rendered.json"
    assert main(["world-health", "--checkpoint", str(flow_run.path), "--data", str(flow_run.root), "--limit", "6",
                 "--batch-size", "3", "--rendered", "2", "--perturbation-oracle", "--selection-sweep",
                 "--out", str(rendered), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "rendered ranking" in printed and "each perturbation against its rendered future" in printed
    again = json.loads(rendered.read_text())
    assert "selection_sweep" not in health and "| λ_rec | λ_θ |" in printed
    sweep = {(row["rec_weight"], row["stability_weight"]): row for row in again["selection_sweep"]}
    assert len(sweep) == 30 and sweep[0.0, 0.0]["nstar_changed"] == 0.0  # no world term: the L2-closest mode
    selection = flow_run.config.selection  # the run's own weights give the run's own n*
    assert sweep[selection.rec_weight, selection.stability_weight]["nstar_changed"] == health["nstar_changed"]
    assert 0.0 <= again["rendered_ranking"] <= 1.0
    oracle = again["perturbation_oracle"]
    assert {"left", "right", "slower", "faster"} <= set(oracle) <= set(health["counterfactual_by_kind"])
    for kind in ("left", "right", "slower", "faster"):  # every scored sample, as the logged ranking counts them
        assert oracle[kind]["pairs"] == health["samples"] and oracle[kind]["rendered_response"] > 0
        assert oracle[kind]["logged_ranking"] == pytest.approx(health["counterfactual_by_kind"][kind])
        assert 0.0 <= oracle[kind]["oracle_ranking"] <= 1.0 and -1.0 <= oracle[kind]["cosine"] <= 1.0
    assert again["counterfactual_ranking"] == health["counterfactual_ranking"]  # the rest as without renders
    foreign = tmp_path / "mine.json"
    foreign.write_text("{}")
    assert main(["world-health", "--checkpoint", str(flow_run.path), "--data", str(flow_run.root),
                 "--out", str(foreign), "--quiet"]) == 2
    assert foreign.read_text() == "{}" and "--overwrite" in capsys.readouterr().err


def test_cli_missing_checkpoint_is_one_line(tmp_path, capsys):
    assert main(["visualize", "--checkpoint", str(tmp_path / "none.safetensors"), "--data", str(tmp_path),
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "none.safetensors does not exist" in err


def test_vanilla_planner_on_fake_samples_projects_the_gt_into_the_camera(tmp_path):
    config = compose_config(["experiment=vanilla", "setting=plain", *TINY, "train.max_steps=4"])
    data = CueDataset(8, seed=3, views=2, height=32, width=56)
    path = train(config, tmp_path / "run", data, None, verbose=False)
    planner, config = load_planner(path)
    pictures = visualize(planner, config, data, tmp_path / "out", samples=2, checkpoint=path, progress=False)
    assert [p.name for p in pictures.images] == ["000_sample00000_bev.png", "000_sample00000_camera.png",
                                                 "001_sample00007_bev.png", "001_sample00007_camera.png"]
    assert len(pictures.notes) == 1 and "world_model.kind is 'none'" in pictures.notes[0]
    assert "world_model.kind is 'none'" in pictures.index.read_text()
    for png in pictures.images:
        assert_not_blank(png)
    # the GT runs 2.5 m to 27 m ahead on the ground: in front of the 90-degree front camera
    assert colour_pixels(tmp_path / "out" / "000_sample00000_camera.png", GT_COLOUR) > 50


def test_the_bev_picture_draws_the_refined_plan_where_no_mode_lies(tmp_path):
    sample = CueDataset(1, seed=3, views=2, height=32, width=56)[0]
    modes = np.stack([sample.gt_trajectory + [0.0, dy, 0.0] for dy in (-4.0, 0.0, 4.0)])  # (3, T, 3)
    probabilities, cell = np.array([0.2, 0.5, 0.3]), compose_config(["experiment=vanilla"]).data.drivable_resolution
    plain = bev_figure(sample, modes, probabilities, 0, cell, [], "s", tmp_path / "plain.png")
    refined = bev_figure(sample, modes, probabilities, 0, cell, [], "s", tmp_path / "refined.png",
                         refined=modes[2] + [0.0, 3.0, 0.0])
    # the plan is drawn (dashed, in the chosen mode's colour) where no mode lies
    assert colour_pixels(refined, CHOSEN_COLOUR) > colour_pixels(plain, CHOSEN_COLOUR) + 50
