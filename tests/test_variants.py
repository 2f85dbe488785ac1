"""The method's variants as configs, the world model wired into training, and zero-cost inference.

Training runs use tiny models (width 32, 4 scene queries, one layer each, a (8, 16)-channel VAE built
untrained from the seed with ``world_model.vae_path: ""``) on 2 cameras of 32 x 56 fake samples
(tests/fakes.py), so every run takes about a second on one CPU thread.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from dynflowdrive.compose import compose_config
from dynflowdrive.data.sample import collate
from dynflowdrive.errors import UserError
from dynflowdrive.flow.stability import stability
from dynflowdrive.losses import closest_mode, world_model_term
from dynflowdrive.model import flow_world_model, static_world_model, world_features
from dynflowdrive.selection import selection_criterion, trajectory_error, winner_mode
from dynflowdrive.train.checkpoint import load_planner, save_checkpoint
from dynflowdrive.train.loop import train
from dynflowdrive.train.module import PlannerModule
from tests.fakes import CueDataset, predict
from tests.test_train import KeepModule

pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.filterwarnings("ignore:You defined a `validation_step` but have no `val_dataloader`")]

VARIANTS = ("vanilla", "static_wm", "dyn_wm", "ms_only", "dynflowdrive_paper", "dynflowdrive_ego", "dyn_wm_scene")
TINY = ["model.width=32", "model.scene_queries=4", "model.heads=2", "model.feedforward=64",
        "model.encoder_layers=1", "model.decoder_layers=1", "world_model.width=32", "world_model.heads=2",
        "world_model.feedforward=64", "world_model.layers=1", "world_model.vae_path=",
        "vae.block_out_channels=[8,16]", "vae.norm_num_groups=8", "data.workers=0", "train.batch_size=4",
        "train.lr=0.001", "train.warmup_steps=2", "train.log_every=1", "train.max_epochs=100"]
STEPS = 8
TWO_VIEWS = ("world.cameras=ring", "world.num_cameras=2")  # the fake batch's rig, for the grid's token count


# the variant files these tests were written for, as experiment configs of the package (the ◇ setting off, as
# the tests' seeded figures were made)
EXPERIMENTS = {"vanilla": "vanilla", "static_wm": "static_wm", "dyn_wm": "dyn_wm", "ms_only": "ms_only",
               "dynflowdrive_paper": "dynflowdrive", "dynflowdrive": "dfd_recommended",
               "dynflowdrive_ego": "dynflowdrive", "dyn_wm_scene": "dyn_wm_scene"}


def variant(name: str, *overrides: str):
    """The experiment config of ``name`` with ``overrides`` (the ego status only where the name says so)."""
    setting = "setting=ego" if name.endswith("_ego") else "setting=plain"
    return compose_config([f"experiment={EXPERIMENTS[name]}", setting, *overrides])


def tiny(name: str, *overrides: str):
    return variant(name, *TINY, *overrides)


def fake_data(size: int, seed: int = 0) -> CueDataset:
    return CueDataset(size, seed=seed, views=2, height=32, width=56)


def fake_batch(size: int = 4, seed: int = 0):
    data = fake_data(size, seed)
    return collate([data[i] for i in range(size)])


@pytest.mark.parametrize("name, kind, features, criterion, planner_gradient, ego", [
    ("vanilla", "none", "vae", "none", True, False),
    ("static_wm", "static", "vae", "none", True, False),
    ("dyn_wm", "flow", "vae", "none", True, False),
    ("ms_only", "flow", "vae", "l2_rec_stability", False, False),
    ("dynflowdrive_paper", "flow", "vae", "l2_rec_stability", True, False),
    ("dynflowdrive", "flow", "grid", "l2_rec_stability", True, False),
    ("dynflowdrive_ego", "flow", "vae", "l2_rec_stability", True, True),
    ("dyn_wm_scene", "flow", "scene", "none", True, False),
])
def test_every_variant_config_loads(name, kind, features, criterion, planner_gradient, ego):
    config = variant(name)
    world = config.world_model
    assert (world.kind, world.features, config.selection.criterion) == (kind, features, criterion)
    assert (world.planner_gradient, config.model.ego_status) == (planner_gradient, ego)
    # the paper's loss weights, and a pretrained VAE wherever VAE features are used
    assert (config.loss.score_weight, world.rec_weight, world.flow_weight) == (0.5, 0.2, 0.1)
    assert world.vae_path == ("runs/vae" if kind != "none" and features in ("vae", "grid") else "")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    runs = {}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    for name in ("static_wm", "dyn_wm", "dynflowdrive_paper"):
        config = tiny(name, f"train.max_steps={STEPS}")
        out = tmp_path_factory.mktemp(name)
        keep = KeepModule()
        path = train(config, out, fake_data(16, seed=1), verbose=False, callbacks=[keep])
        with open(out / "csv" / "metrics.csv") as handle:
            rows = [row for row in csv.DictReader(handle) if row.get("train/loss")]
        runs[name] = SimpleNamespace(config=config, out=out, path=path, module=keep.module, rows=rows)
    torch.set_num_threads(threads)
    return runs


@pytest.mark.parametrize("name", ["static_wm", "dyn_wm", "dynflowdrive_paper"])
def test_world_model_variants_train_and_log_finite_terms(trained, name):
    rows = trained[name].rows
    assert len(rows) == STEPS
    terms = ["train/loss", "train/trajectory", "train/score", "train/rec"]
    terms += ["train/flow", "train/stability"] if name != "static_wm" else []
    for term in terms:
        values = [float(row[term]) for row in rows]
        assert all(math.isfinite(v) for v in values), f"{term}: {values}"
    assert ("train/flow" in rows[0]) == (name != "static_wm")
    if name != "static_wm":  # an untrained rollout misses z_w(t+delta); the flow loss is not zero either
        assert float(rows[0]["train/rec"]) > 0 and float(rows[0]["train/flow"]) > 0
    if name == "dynflowdrive_paper":
        assert all(0.0 <= float(row["train/selection_changed"]) <= 1.0 for row in rows)


@pytest.mark.parametrize("name", VARIANTS)
def test_every_variant_loss_goes_down(name, tmp_path):
    # 40 steps on 16 fixed fake samples: every term of the variant's loss is being fitted
    config = tiny(name, "train.max_steps=40")
    train(config, tmp_path, fake_data(16, seed=1), verbose=False)
    with open(tmp_path / "csv" / "metrics.csv") as handle:
        losses = [float(row["train/loss"]) for row in csv.DictReader(handle) if row.get("train/loss")]
    first, last = np.mean(losses[:5]), np.mean(losses[-10:])
    assert len(losses) == 40 and last < 0.7 * first, f"{name}: loss {first:.3f} -> {last:.3f}"


@pytest.mark.parametrize("name", ["static_wm", "dynflowdrive_paper", "dyn_wm_scene"])
def test_world_model_gets_gradients_and_the_vae_none(name):
    torch.manual_seed(0)
    module = PlannerModule(tiny(name))
    _, losses = module._losses(fake_batch())
    losses["loss"].backward()
    for part in (module.world_model, module.planner):
        grads = [p.grad for p in part.parameters()]
        assert any(g is not None and g.abs().sum() > 0 for g in grads), type(part).__name__
    if name == "dyn_wm_scene":
        assert module.world_features is None
        return
    vae = module.world_features.vae
    assert all(not p.requires_grad and p.grad is None for p in vae.parameters())
    assert module.world_features.latent_mlp[0].weight.grad.abs().sum() > 0
    # the optimiser holds the planner, the world features' MLP and attention, the world model; not the VAE
    optimised = {id(p) for p in module.parameters() if p.requires_grad}
    assert not optimised & {id(p) for p in vae.parameters()}
    assert {id(p) for p in module.world_model.parameters()} <= optimised


@pytest.mark.parametrize("name", ["vanilla", "dynflowdrive_paper"])
def test_score_target_criterion_regresses_each_modes_criterion(name):
    from dynflowdrive.losses import score_regression, trajectory_distance
    from dynflowdrive.train.world_terms import mode_criterion, selected_modes, world_terms

    torch.manual_seed(0)
    module = PlannerModule(tiny(name, "loss.score_target=criterion")).eval()
    batch = fake_batch()
    torch.manual_seed(1)
    output, losses = module._losses(batch, stream="val")
    torch.manual_seed(1)
    terms = world_terms(module.world_model, module.world_features, module.config, batch, output,
                        module.planner.encoder, generator=module.noise_generator("val", "cpu"))
    criterion = mode_criterion(module.config, batch, output, terms)  # (B, M)
    if name == "vanilla":  # the vanilla rule's criterion is each mode's ADE
        torch.testing.assert_close(criterion, trajectory_distance(output.trajectories, batch.gt_trajectory,
                                                                  batch.gt_trajectory_mask))
    else:  # n* is the least criterion, the score head's target is every mode's criterion
        assert torch.equal(selected_modes(module.config, batch, output, terms)[0], criterion.argmin(dim=1))
    expected = score_regression(output.scores, criterion, batch.gt_trajectory_mask.any(dim=1))
    torch.testing.assert_close(losses["score"], expected)


def test_ms_only_world_model_does_not_train_the_planner():
    torch.manual_seed(0)
    module = PlannerModule(tiny("ms_only"))
    _, losses = module._losses(fake_batch())
    (losses["rec"] + losses["flow"]).backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in module.planner.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.world_model.parameters())


def test_stable_mode_wins_over_the_closest_one():
    # Two modes; GT drives straight along x at 1 m per step. Mode 0 lies on the GT, mode 1 0.5 m to its left.
    gt = torch.zeros(1, 3, 3)
    gt[0, :, 0] = torch.tensor([1.0, 2.0, 3.0])
    mask = torch.ones(1, 3, dtype=torch.bool)
    trajectories = gt[:, None].repeat(1, 2, 1, 1)
    trajectories[0, 1, :, 1] = 0.5
    # Velocities of K = 3 steps: mode 0 turns once by a right angle (S = pi/4), mode 1 goes straight (S = 0).
    velocities = torch.zeros(3, 1, 2, 2)  # (K, B, M, D)
    velocities[:, 0, 0] = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    velocities[:, 0, 1] = torch.tensor([1.0, 0.0])
    angles = stability(velocities, batch_dims=2)
    torch.testing.assert_close(angles, torch.tensor([[math.pi / 4, 0.0]]))
    errors = trajectory_error(trajectories, gt, mask)
    torch.testing.assert_close(errors, torch.tensor([[0.0, 0.5]]))
    rec = torch.zeros(1, 2)
    # C = L_traj + L_rec + 1.0 S: mode 0 pi/4 = 0.785, mode 1 0.5, so n* = 1 while the closest mode is 0
    values = selection_criterion("l2_rec_stability", errors, rec, angles, stability_weight=1.0)
    assert closest_mode(trajectories, gt, mask).item() == 0
    assert winner_mode(values).item() == 1
    assert winner_mode(selection_criterion("l2_rec", errors, rec, angles)).item() == 0
    # Without a world-model target the sample falls back to the trajectory error alone
    assert winner_mode(selection_criterion("l2_rec_stability", errors, rec, angles, torch.tensor([False]),
                                           stability_weight=1.0)).item() == 0


def test_world_model_term_by_hand():
    per_mode = torch.tensor([[1.0, 3.0], [10.0, 20.0], [float("nan"), 5.0]])
    valid = torch.tensor([True, False, False])
    assert world_model_term(per_mode, valid).item() == pytest.approx(2.0)
    assert world_model_term(per_mode, torch.tensor([True, True, False])).item() == pytest.approx((2 + 15) / 2)
    assert world_model_term(per_mode, valid, torch.tensor([1, 0, 0])).item() == pytest.approx(3.0)
    assert world_model_term(per_mode, torch.zeros(3, dtype=torch.bool)).item() == 0.0


@pytest.mark.parametrize("name", ["static_wm", "dynflowdrive_paper"])
def test_samples_without_next_frame_contribute_nothing(name):
    torch.manual_seed(0)
    module = PlannerModule(tiny(name))
    batch = fake_batch()
    batch.next_valid[:] = torch.tensor([True, False, True, False])
    other = dataclasses.replace(batch, next_images=batch.next_images.clone())
    other.next_images[1] = 255 - other.next_images[1]  # a different "future" for an invalid sample
    other.next_images[3] = 0

    def terms(b) -> dict:
        module.on_validation_epoch_start()  # the same eps and s in the flow loss: a fresh validation stream
        return module._losses(b, stream="val")[1]

    first, second = terms(batch), terms(other)
    for key in ("rec", "flow", "loss"):
        assert first[key].item() == second[key].item(), key
    assert first["rec"].item() > 0
    # and no gradient from them: with no valid sample L_rec and L_flow are exactly 0
    batch.next_valid[:] = False
    none = terms(batch)
    assert none["rec"].item() == 0.0 and none["flow"].item() == 0.0


def test_exported_checkpoint_holds_no_world_model_and_predicts_the_same(trained, tmp_path, monkeypatch):
    run = trained["dynflowdrive_paper"]
    module = run.module
    path = save_checkpoint(tmp_path / "export", module.planner, run.config)
    weights = load_file(str(path))
    assert set(weights) == set(module.planner.state_dict())
    assert not [k for k in weights if k.startswith(("world_model", "world_features", "vae"))]
    world_names = {f"world_model.{k}" for k in module.world_model.state_dict()}
    world_names |= {f"world_features.{k}" for k in module.world_features.state_dict()}
    assert not world_names & set(weights) and not world_names & set(load_file(str(run.path)))
    assert sum(t.numel() for t in weights.values()) == sum(p.numel() for p in module.planner.state_dict().values())

    def refuse(*args, **kwargs):
        raise AssertionError("inference built a world-model part")

    for owner, name in ((world_features, "build_small_vae"), (world_features, "load_vae"),
                        (flow_world_model.FlowWorldModel, "__init__"),
                        (static_world_model.StaticWorldModel, "__init__")):
        monkeypatch.setattr(owner, name, refuse)
    planner, config = load_planner(path)
    assert config == run.config
    samples = fake_data(6, seed=5)
    exported = predict(planner, samples)
    original = predict(module.planner, samples)
    for key in original:
        np.testing.assert_array_equal(exported[key], original[key])


def test_missing_vae_folder_is_a_one_line_error_naming_the_field(tmp_path):
    config = tiny("dyn_wm", f"world_model.vae_path={tmp_path / 'vae'}")
    with pytest.raises(FileNotFoundError) as error:
        PlannerModule(config)
    message = str(error.value)
    assert message.startswith("world_model.vae_path ") and "dynflowdrive pretrain-vae" in message
    assert "\n" not in message


def test_the_grid_world_trains_the_planner_through_its_trajectories_and_reports_the_latent_change():
    torch.manual_seed(0)
    module = PlannerModule(tiny("dynflowdrive_paper", "world_model.features=grid", "world_model.grid=[2,2]",
                                *TWO_VIEWS))
    batch = fake_batch()
    assert module.world_model.num_tokens == 2 * 2 * 2  # 2 views x 2 x 2 cells
    _, losses = module._losses(batch)
    (losses["rec"] + losses["flow"]).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.planner.parameters())
    assert not [p for p in module.world_features.parameters() if p.requires_grad]
    assert losses["latent_change"] > 0.01
    still = dataclasses.replace(batch, next_images=batch.images)  # a world where nothing moves
    assert module._losses(still)[1]["latent_change"] == 0.0


def test_the_recommended_reading_trains_the_world_model_beside_the_planner_not_through_it():
    # the latent grid has no learned part and the world losses read the logged trajectory, so L_rec and L_flow
    # reach the world model only: the planner feels it through n* alone
    torch.manual_seed(0)
    module = PlannerModule(tiny("dynflowdrive", "world_model.grid=[2,2]", *TWO_VIEWS))
    assert (module.config.world_model.features, module.config.world_model.loss_modes) == ("grid", "gt")
    _, losses = module._losses(fake_batch())
    assert losses["rec"] > 0 and losses["flow"] > 0
    (losses["rec"] + losses["flow"]).backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in module.planner.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.world_model.parameters())


def test_a_grid_world_latent_for_another_rig_than_the_data_is_a_one_line_error(tmp_path):
    # the fake samples have 2 views; the default config's rig is nuScenes' 6 cameras
    with pytest.raises(UserError, match=r"^world.cameras: the grid world latent is sized for 6 cameras") as error:
        train(tiny("dynflowdrive", "train.max_steps=1"), tmp_path / "run", fake_data(4), verbose=False)
    assert "\n" not in str(error.value) and "2 views" in str(error.value)
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_paired_seeds_give_variants_that_spare_the_planner_its_exact_weights(tmp_path):
    # Dyn-WM under the recommended reading trains its world model beside the planner, never through it: with the
    # same seed it must leave the planner exactly as vanilla's, dropout and the flow's noise draws included (the
    # world model draws from its own generator, so it cannot shift the planner's dropout masks), and with a clip
    # that binds at every step (the world's gradients are clipped apart from the planner's), the conv field too
    common = ("model.dropout=0.2", "train.max_steps=6", "train.grad_clip=0.01", *TWO_VIEWS)
    recommended = ("world_model.features=grid", "world_model.loss_modes=gt", "world_model.grid=[2,2]")
    runs = {"vanilla": ("vanilla", ()), "transformer": ("dyn_wm", recommended),
            "conv": ("dyn_wm", (*recommended, "world_model.field=conv"))}
    weights = {name: load_file(train(tiny(variant, *common, *extra), tmp_path / name, fake_data(8), verbose=False))
               for name, (variant, extra) in runs.items()}
    for name in ("transformer", "conv"):
        assert weights["vanilla"].keys() == weights[name].keys()
        assert all(torch.equal(weights["vanilla"][k], weights[name][k]) for k in weights["vanilla"]), name
    # and the pairing is not vacuous: another seed moves the planner
    other = load_file(train(tiny("vanilla", *common, "seed=1"), tmp_path / "seed1", fake_data(8), verbose=False))
    assert not all(torch.equal(weights["vanilla"][k], other[k]) for k in other)


def test_a_world_model_that_does_not_touch_the_planner_leaves_vanillas_weights_bit_for_bit(tmp_path):
    # paired seeds (train/module.py): the same planner initialisation, data order and augmentation for every
    # variant; the world model and its noise draw from generators of their own. Dyn-WM on the frozen latent
    # grid, teacher-forced and with no selection criterion, sends the planner no gradient and leaves n* the
    # L2-closest mode, so its planner must be vanilla's to the bit after the same steps.
    # The paper's Dyn-WM (world latent from the scene queries) does send the planner gradients: its weights move.
    runs = {"vanilla": ("vanilla", ()), "grid": ("dyn_wm", ("world_model.features=grid", "world_model.loss_modes=gt")),
            "paper": ("dyn_wm", ())}
    weights = {}
    for key, (name, extra) in runs.items():
        config = tiny(name, f"train.max_steps={STEPS}", *TWO_VIEWS, *extra)
        weights[key] = load_file(str(train(config, tmp_path / key, fake_data(16, seed=1), verbose=False)))
    assert weights["vanilla"].keys() == weights["grid"].keys() == weights["paper"].keys()
    assert all(torch.equal(weights["vanilla"][k], weights["grid"][k]) for k in weights["vanilla"])
    assert not all(torch.equal(weights["vanilla"][k], weights["paper"][k]) for k in weights["vanilla"])
