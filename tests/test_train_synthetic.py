"""The planner learns on the synthetic world itself, not only on the fake cue data of test_train.py.

One module-scoped run: 150 CPU steps (batch 8, lr 1e-3, 20 warmup steps) of the ◇ planner (ego status on,
learned anchors, the default model) on eight train scenes of the default world seen through the front
camera only, scored on two val scenes with the VAD protocol. The ◇ variant is used because a single camera
frame does not show the ego speed (see the closing note of the Planner issue); constant velocity reads
the same ego status.
Reference values (torch 2.14.1 CPU, one thread, seed 0, measured by running this fixture's code): mean
training loss 3.75 over the first 10 steps and 0.80 over the last 50; VAD L2 avg 0.756 m against 1.129 m for
constant velocity (300 steps gave 0.77 and 0.625 m for twice the time). The bounds below leave margin for
other CPUs.
"""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest

from dynflowdrive.config import WorldConfig, load_config
from dynflowdrive.data.loader import make_loader
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.data.synthetic.generate import generate_dataset
from dynflowdrive.evaluation.evaluate import constant_velocity, evaluate_open_loop
from dynflowdrive.train.checkpoint import load_planner
from dynflowdrive.train.loop import train

pytestmark = [pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.filterwarnings("ignore:You defined a `validation_step` but have no `val_dataloader`")]

STEPS = 150


# The default world through the front camera only: the run costs a sixth of the 6-camera one.
FRONT = dataclasses.replace(WorldConfig(), train_scenes=8, val_scenes=2, cameras="front")


@pytest.fixture(scope="module")
def front_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "front"
    generate_dataset(root, FRONT, seed=0, progress=False)
    return root


@pytest.fixture(scope="module")
def run(front_world, tmp_path_factory):
    config = load_config(None, ["model.ego_status=true", "train.lr=0.001", "train.warmup_steps=20",
                                "train.batch_size=8", "train.max_epochs=1000", f"train.max_steps={STEPS}",
                                "train.log_every=5", "data.workers=0"])
    out = tmp_path_factory.mktemp("synthetic_run")
    path = train(config, out, SyntheticDataset(front_world, "train", config.data), verbose=False)
    val = make_loader(SyntheticDataset(front_world, "val", config.data), 16, shuffle=False, workers=0)
    planner, _ = load_planner(path)
    planned = evaluate_open_loop(val, planner.plan, progress=False)["open_loop"]["vad"]
    baseline = evaluate_open_loop(val, constant_velocity, progress=False)["open_loop"]["vad"]
    with open(out / "csv" / "metrics.csv") as handle:
        losses = [float(row["train/loss"]) for row in csv.DictReader(handle) if row.get("train/loss")]
    return planned, baseline, losses


def test_training_loss_falls_on_the_synthetic_world(run):
    _, _, losses = run
    first, last = np.mean(losses[:2]), np.mean(losses[-10:])  # steps 0-9 and the last 50 steps
    assert len(losses) == STEPS // 5
    assert last < 1.1, f"mean loss of the last 50 steps {last:.3f}"
    assert last < first / 2.5, f"loss fell only from {first:.3f} to {last:.3f}"


def test_planner_beats_constant_velocity_on_the_synthetic_world(run):
    planned, baseline, _ = run
    assert baseline["l2_avg"] == pytest.approx(1.129, abs=0.002)  # the data, not the training: exact up to float
    assert planned["l2_avg"] < 0.8 * baseline["l2_avg"], f"planner {planned['l2_avg']:.3f} m, constant velocity " \
        f"{baseline['l2_avg']:.3f} m"
