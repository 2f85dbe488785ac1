"""Training end to end on fake samples whose images determine the trajectory (tests/fakes.py).

One module-scoped run of 300 CPU steps (batch 8, the front camera at 64 x 112, the default model, lr 1e-3
with 20 warmup steps) backs the learning, baseline and checkpoint tests. Reference values of that run
(torch 2.14.1 CPU, seed 0, measured by running the fixture's code, with the per-epoch sample order of
``data.sampler.EpochSampler``): mean training loss 3.69 over the first 10 steps and 0.65 over the last 50;
val L2 0.84 m against 1.66 m for constant velocity, and 2.53 m when each sample gets another sample's
images. The bounds below leave margin for other CPUs.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from types import SimpleNamespace

import lightning as L
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from dynflowdrive.config import ConfigError, config_to_dict, load_config
from dynflowdrive.data.sample import collate
from dynflowdrive.losses import trajectory_distance
from dynflowdrive.model.anchors import save_anchors
from dynflowdrive.train.checkpoint import load_planner, read_checkpoint
from dynflowdrive.train.loop import resolve_precision, train
from dynflowdrive.train.schedule import adamw, warmup_cosine
from tests.fakes import CueDataset, Modified, constant_velocity, plans_before_and_after_reload, predict

pytestmark = [pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.filterwarnings("ignore:You defined a `validation_step` but have no `val_dataloader`")]

VIEWS = 1  # the learning run; 2 cameras learn as well but take twice as long (and the seeded runs use 2)
STEPS = 300


def fake_config(*overrides: str):
    base = ["train.lr=0.001", "train.warmup_steps=20", "train.batch_size=8", "train.max_epochs=1000",
            "train.log_every=5", "train.val_every=4", "data.workers=0", f"train.max_steps={STEPS}"]
    return load_config(None, base + list(overrides))


class KeepModule(L.Callback):
    """Keeps the trained module to compare it with the reloaded checkpoint."""

    def on_train_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self.module = module


def logged_losses(run_dir) -> list[float]:
    with open(run_dir / "csv" / "metrics.csv") as handle:
        return [float(row["train/loss"]) for row in csv.DictReader(handle) if row.get("train/loss")]


def mean_l2(trajectory: np.ndarray | torch.Tensor, samples) -> float:
    """Mean over samples of the L2 (metres, mean over the valid steps) of (S, T, 3) plans."""
    batch = collate([samples[i] for i in range(len(samples))])
    plans = torch.as_tensor(trajectory)[:, None]  # (S, 1, T, 3)
    return float(trajectory_distance(plans, batch.gt_trajectory, batch.gt_trajectory_mask).mean())


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    config = fake_config()
    out = tmp_path_factory.mktemp("run")
    keep = KeepModule()
    val = CueDataset(64, seed=2, views=VIEWS)
    path = train(config, out, CueDataset(256, seed=1, views=VIEWS), val, verbose=False, callbacks=[keep])
    return SimpleNamespace(config=config, out=out, path=path, module=keep.module, val=val)


def test_training_loss_falls_under_bound(trained):
    losses = logged_losses(trained.out)
    assert len(losses) == STEPS // 5
    first, last = np.mean(losses[:2]), np.mean(losses[-10:])  # steps 0-9 and the last 50 steps
    assert last < 0.8, f"mean loss of the last 50 steps {last:.3f}"
    assert last < first / 3, f"loss fell only from {first:.3f} to {last:.3f}"


def test_planner_beats_constant_velocity_and_reads_the_images(trained):
    planner, _ = load_planner(trained.path)
    l2 = mean_l2(predict(planner, trained.val)["trajectory"], trained.val)
    batch = collate([trained.val[i] for i in range(len(trained.val))])
    baseline = mean_l2(constant_velocity(batch.ego_status, 6), trained.val)
    assert baseline == pytest.approx(1.66, abs=0.01)  # the fake data's constant-velocity L2
    assert l2 < 0.6 * baseline, f"planner L2 {l2:.3f} m, constant velocity {baseline:.3f} m"
    # The same samples with another sample's images: the plan must follow the images, not the command.
    shuffled = Modified(trained.val, lambda i, s: dataclasses.replace(
        s, images=trained.val[(i + 7) % len(trained.val)].images))
    assert mean_l2(predict(planner, shuffled)["trajectory"], trained.val) > 1.5 * l2


def test_checkpoint_reloads_with_identical_predictions(trained):
    planner, config = load_planner(trained.path)
    assert config == trained.config
    reloaded = predict(planner, trained.val)
    original = predict(trained.module.planner, trained.val)
    for key in original:
        np.testing.assert_array_equal(reloaded[key], original[key])
    # safetensors weights of the planner alone, and a JSON sidecar; nothing pickled in the run
    weights = load_file(str(trained.path))
    assert set(weights) == set(trained.module.planner.state_dict())
    _, record = read_checkpoint(trained.path)
    assert record["config"] == config_to_dict(trained.config)
    assert set(record["git"]) == {"commit", "dirty"}
    assert record["step"] == STEPS and "val/l2" in record["metrics"] and "train/loss" in record["metrics"]
    assert [entry["epoch"] for entry in record["history"]] == list(range(len(record["history"])))
    assert (trained.out / "checkpoints" / "best.safetensors").is_file()
    assert not [p for p in trained.out.rglob("*") if p.suffix in (".ckpt", ".pt", ".pth", ".pkl")]


def test_kmeans_checkpoint_needs_no_anchor_file(tmp_path):
    anchors = np.random.default_rng(0).normal(size=(3, 6, 6, 3)).astype(np.float32)
    anchor_file = save_anchors(tmp_path / "anchors.npy", anchors, {})
    config = load_config(None, ["model.anchors=kmeans", f"model.anchors_path={anchor_file}"])
    np.testing.assert_array_equal(*plans_before_and_after_reload(config, tmp_path, anchor_file))


def test_seeded_runs_give_identical_losses(tmp_path):
    data = CueDataset(16, seed=4, views=2)

    def run(name: str, seed: int) -> tuple[list[float], dict]:
        config = fake_config("train.max_steps=6", "train.batch_size=4", "train.log_every=1", f"seed={seed}")
        path = train(config, tmp_path / name, data, verbose=False)
        return logged_losses(tmp_path / name), load_file(str(path))

    (first, weights), (second, again), (other, _) = run("a", 0), run("b", 0), run("c", 1)
    assert len(first) == 6 and first == second
    assert all(torch.equal(weights[k], again[k]) for k in weights)
    assert other != first


def test_warmup_cosine_schedule_by_hand():
    assert warmup_cosine(0, 10, 110, 0.01) == pytest.approx(0.1)
    assert warmup_cosine(9, 10, 110, 0.01) == pytest.approx(1.0)
    assert warmup_cosine(10, 10, 110, 0.01) == pytest.approx(1.0)
    assert warmup_cosine(60, 10, 110, 0.01) == pytest.approx(0.505)  # half way down the cosine
    assert warmup_cosine(110, 10, 110, 0.01) == pytest.approx(0.01)
    assert warmup_cosine(500, 10, 110, 0.01) == pytest.approx(0.01)
    assert warmup_cosine(35, 0, 70, 0.0) == pytest.approx(0.5 * (1 + math.cos(math.pi / 2)))


def test_fused_adamw_steps_as_the_reference_loop_and_leaves_frozen_tensors_out():
    generator = torch.Generator().manual_seed(0)
    weights = [torch.randn(5, 3, generator=generator, requires_grad=True), torch.randn(7, generator=generator)]
    start = weights[0].detach().clone()
    copies = [start.clone().requires_grad_(True)]
    fused = adamw(weights, lr=1e-2, weight_decay=0.1)
    reference = torch.optim.AdamW(copies, lr=1e-2, weight_decay=0.1, foreach=False)
    assert fused.defaults["fused"] and len(fused.param_groups[0]["params"]) == 1  # the frozen tensor is left out
    for _ in range(4):
        gradient = torch.randn(5, 3, generator=generator)
        weights[0].grad, copies[0].grad = gradient.clone(), gradient.clone()
        fused.step()
        reference.step()
    assert (weights[0] - start).abs().max() > 2e-2  # 4 steps of up to lr each
    assert torch.allclose(weights[0], copies[0], atol=1e-6)


@pytest.mark.parametrize("precision, fused", [("32-true", True), ("bf16-mixed", False)])
def test_training_clips_gradients_under_either_precision_with_the_matching_optimiser(tmp_path, precision, fused):
    """bf16-mixed is what a GPU run gets: Lightning's mixed-precision clipping refuses a fused optimiser."""
    optimisers = []

    class Record(L.Callback):
        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
            optimisers.append(trainer.optimizers[0])

    config = fake_config("train.max_steps=2", "train.batch_size=4", f"train.precision={precision}",
                         "train.grad_clip=1e-3")
    train(config, tmp_path, CueDataset(8, seed=4, views=2), verbose=False, callbacks=[Record()])
    assert len(optimisers) == 2
    assert bool(optimisers[0].defaults["fused"]) is fused


def test_precision_policy(monkeypatch):
    config = load_config()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_precision(config.train) == "32-true"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_precision(config.train) == "bf16-mixed"
    assert resolve_precision(dataclasses.replace(config.train, accelerator="cpu")) == "32-true"
    assert resolve_precision(dataclasses.replace(config.train, precision="32-true")) == "32-true"


@pytest.mark.parametrize("override, message", [
    ("model.heads=3", "model.heads must divide width=128, got 3"),
    ("model.width=130", "model.width must be a multiple of 4 (2D sine embedding), got 130"),
    ("model.anchors=kmeans", "model.anchors_path must name the k-means anchor file"),
    ("model.backbone=vgg", "model.backbone must be one of 'small_cnn', 'resnet18'"),
    ("train.max_steps=0", "train.max_steps must be -1 or >= 1, got 0"),
    ("train.lr=0", "train.lr must be > 0, got 0.0"),
    ("train.learning_rate=0.1", "unknown key train.learning_rate"),
    ("loss.score_weight=-1", "loss.score_weight must be >= 0.0, got -1.0"),
])
def test_config_errors_name_the_field(override, message):
    with pytest.raises(ConfigError) as error:
        load_config(None, [override])
    assert str(error.value).startswith(f"override {override}: {message}")  # the word that gave the value
