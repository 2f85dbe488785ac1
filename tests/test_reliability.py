"""Reliability and scale-out (issue 8): resume after SIGKILL, atomic and checked checkpoints, bad input with
one-line errors, pickled payloads refused, DDP on CPU processes, determinism.

Every run trains a tiny planner (width 32, one layer each, 2 modes) with the flow world model on scene
features (its noise draws random numbers, so restoring the RNG states matters) on a tiny synthetic world:
2 train scenes and 1 val scene of 3.5 s (14 and 7 samples) seen by one 32 x 48 front camera; batch 2 gives
7 steps per epoch, 3 epochs 21 steps. Each process uses one thread: on a busy 2-core machine two threads
made a step some 50 times slower.

Figures (torch 2.14.1 CPU, Lightning 2.6.6, this machine), all asserted below:
- SIGKILL at step 10 (mid-epoch 1; the last state is step 8's), then ``--resume``: final weights bit-equal
  to the uninterrupted run's, the same CSV log and history. The same after a crash whose last state is an
  epoch end. Bit-equal is expected: same CPU, same thread count, the same batches in the same order, the
  RNG states restored right before the first resumed step.
- DDP, 2 gloo processes x 2 samples against 1 process x 4 (global batch 4, 12 steps, vanilla planner):
  largest relative difference of the logged losses 1.2e-6, asserted < 1e-5. They differ at all only because
  the gradient is summed in another order (float32); the vanilla planner's losses are plain means over
  samples, so the two are the same function of the weights.
- Distributed evaluation on 2 processes (7 samples, batch 3: 2 batches on rank 0, 1 on rank 1): the metrics
  JSON equals the single-process one exactly.
"""

from __future__ import annotations

import csv
import dataclasses
import gc
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
from functools import partial
from pathlib import Path
from unittest import mock

import lightning as L
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import dynflowdrive.io.files as files
import dynflowdrive.train.loop as loop
from dynflowdrive.cli import main
from dynflowdrive.config import WorldConfig, load_config
from dynflowdrive.data.sampler import EpochSampler, sharded_batches
from dynflowdrive.data.synthetic.generate import generate_dataset
from dynflowdrive.errors import DatasetError
from dynflowdrive.io.files import file_record, read_json
from dynflowdrive.model.planner import build_planner
from dynflowdrive.train.checkpoint import save_checkpoint
from dynflowdrive.train.faults import NonFiniteWeightsError
from dynflowdrive.train.resume import RESUME_FILE, read_resume_state

pytestmark = [pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.usefixtures("one_thread")]

WORLD = dataclasses.replace(WorldConfig(), train_scenes=2, val_scenes=1, scene_seconds=3.5, workers=1,
                            cameras="front", image_height=32, image_width=48)
TINY = ["data.workers=0", "train.accelerator=cpu", "train.max_epochs=3", "train.warmup_steps=2", "train.log_every=1",
        "train.lr=0.001", "model.width=32", "model.heads=2", "model.feedforward=32", "model.scene_queries=4",
        "model.encoder_layers=1", "model.decoder_layers=1", "model.num_modes=2"]
FLOW = ["world_model.kind=flow", "world_model.features=scene", "world_model.width=16", "world_model.heads=2",
        "world_model.feedforward=16", "world_model.layers=1", "selection.criterion=l2_rec_stability"]
RUN = [*TINY, *FLOW, "train.batch_size=2", "train.resume_every=4"]  # 7 steps per epoch, states at 4, 7, 8, 12, ...


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("reliability") / "world"
    generate_dataset(root, WORLD, seed=0, progress=False)
    return root


def train_cli(world: Path, out: Path, *overrides: str, resume: bool = False) -> int:
    return main(["train", "--data", str(world), "--out", str(out), "--quiet", *(["--resume"] if resume else []),
                 *RUN, *overrides])


@pytest.fixture(scope="module")
def reference(world, tmp_path_factory) -> Path:
    """The uninterrupted run."""
    out = tmp_path_factory.mktemp("reference")
    assert train_cli(world, out) == 0
    return out


def weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(str(run / "checkpoints" / "last.safetensors"))


def assert_same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name


def logged(run: Path) -> list[tuple[str, str]]:
    with open(run / "csv" / "metrics.csv", newline="") as handle:
        return [(row["step"], row.get("train/loss", ""), row.get("val/l2", "")) for row in csv.DictReader(handle)]


def history(run: Path) -> list[dict]:
    return json.loads((run / "checkpoints" / "last.json").read_text())["history"]


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    return err


class CrashAt(L.Callback):
    """Raises right after optimiser step ``step``, as a crash would (the state on disk is what counts)."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer: L.Trainer, *args) -> None:
        if trainer.global_step == self.step:
            raise RuntimeError("simulated crash")


# --------------------------------------------------------------------------------------------------
# Resume


KILLED_RUN = """
import os, signal, sys
from functools import partial
import torch
torch.set_num_threads(1)
import lightning as L
import dynflowdrive.train.loop as loop
from dynflowdrive.cli import main

class KillAt(L.Callback):
    def on_train_batch_end(self, trainer, *args):
        if trainer.global_step == int(os.environ["KILL_AT_STEP"]):
            os.kill(os.getpid(), signal.SIGKILL)

loop.train = partial(loop.train, callbacks=[KillAt()])
sys.exit(main(sys.argv[1:]))
"""


def test_sigkill_mid_epoch_then_resume_ends_bit_equal_to_the_uninterrupted_run(world, reference, tmp_path):
    script, out = tmp_path / "killed_run.py", tmp_path / "run"
    script.write_text(KILLED_RUN)
    env = {**os.environ, "KILL_AT_STEP": "10", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, str(script), "train", "--data", str(world), "--out", str(out), "--quiet",
                           *RUN], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == -signal.SIGKILL, done.stderr[-3000:]
    state = read_resume_state(out / "checkpoints" / RESUME_FILE)
    assert (state["global_step"], state["epoch"]) == (8, 1)  # written at step 8, then killed at step 10
    assert (state["callbacks"]["ResumeState"]["epoch"], state["callbacks"]["ResumeState"]["consumed"]) == (1, 2)
    assert json.loads((out / "checkpoints" / "last.json").read_text())["step"] == 7  # epoch 0's
    assert train_cli(world, out, resume=True) == 0
    assert_same_weights(weights(out), weights(reference))
    assert logged(out) == logged(reference)  # the CSV log continues where the state was written
    assert history(out) == history(reference) and len(history(out)) == 3


def test_resume_from_an_epoch_end_state_and_refusing_another_config(world, reference, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    monkeypatch.setattr(loop, "train", partial(loop.train, callbacks=[CrashAt(9)]))
    with pytest.raises(RuntimeError, match="simulated crash"):  # a crash is a fault, not a user error
        train_cli(world, out, "train.resume_every=0")  # states at epoch ends only
    monkeypatch.undo()
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "failed" and record["error"] == "simulated crash"
    state = read_resume_state(out / "checkpoints" / RESUME_FILE)
    assert state["global_step"] == 7 and state["callbacks"]["ResumeState"]["consumed"] == 0
    assert train_cli(world, out, "model.width=64", resume=True) == 2
    assert ("the run was started with model.width=32, the config now gives 64: a checkpoint from an incompatible "
            "config") in one_line_error(capsys)
    assert json.loads((out / "run.json").read_text())["status"] == "failed"  # a refused resume changes no record
    assert train_cli(world, out, resume=True) == 0  # resume_every is one of the fields a resume may change
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "complete" and record["resumed"] and "error" not in record  # the crash was mended
    assert_same_weights(weights(out), weights(reference))
    assert logged(out) == logged(reference) and history(out) == history(reference)


@pytest.mark.parametrize("validation", ["every epoch", "none"])
def test_resume_from_an_epoch_end_state_starts_the_next_epoch_at_its_first_batch(world, tmp_path, monkeypatch,
                                                                                 validation):
    # 14 samples in batches of 7: epochs end at steps 2, 4, 6. Lightning restarts a state saved at an epoch's end
    # by running that end again (history 2, 2, 4, 6 with validation) or one more batch of the epoch (2, 3, 5, 6
    # without); train/resume.as_epoch_boundary makes it start the next epoch as the uninterrupted run does.
    overrides = ["train.batch_size=7", "train.max_steps=6", "train.resume_every=0",
                 *(["train.val_every=1000"] if validation == "none" else [])]
    reference, out = tmp_path / "reference", tmp_path / "run"
    assert train_cli(world, reference, *overrides) == 0
    monkeypatch.setattr(loop, "train", partial(loop.train, callbacks=[CrashAt(3)]))
    with pytest.raises(RuntimeError, match="simulated crash"):
        train_cli(world, out, *overrides)
    monkeypatch.undo()
    assert read_resume_state(out / "checkpoints" / RESUME_FILE)["global_step"] == 2
    assert train_cli(world, out, *overrides, resume=True) == 0
    assert [row["step"] for row in history(out)] == [row["step"] for row in history(reference)] == [2, 4, 6]
    assert_same_weights(weights(out), weights(reference))


def test_same_config_and_seed_give_the_same_metrics(world, reference, tmp_path):
    again, other = tmp_path / "again", tmp_path / "other"
    assert train_cli(world, again) == 0 and train_cli(world, other, "seed=1") == 0
    assert_same_weights(weights(again), weights(reference))
    assert logged(again) == logged(reference)
    different = weights(other)
    assert any(not torch.equal(different[k], v) for k, v in weights(reference).items())

    def metrics(run: Path) -> dict:
        path = run / "metrics.json"
        assert main(["evaluate", "--checkpoint", str(run / "checkpoints" / "last.safetensors"), "--data", str(world),
                     "--out", str(path), "--quiet", "--no-pdm"]) == 0
        return {k: v for k, v in json.loads(path.read_text()).items() if k in ("open_loop", "per_command", "samples")}

    first = metrics(reference)
    assert first["samples"] == 7 and metrics(again) == first and metrics(other) != first


# --------------------------------------------------------------------------------------------------
# Checkpoint files: atomic, checked, never pickled


def test_corrupted_or_truncated_checkpoints_are_refused_in_one_line(world, reference, tmp_path, capsys):
    folder = tmp_path / "checkpoints"
    shutil.copytree(reference / "checkpoints", folder)
    model = folder / "last.safetensors"
    evaluate = ["evaluate", "--checkpoint", str(model), "--data", str(world), "--quiet", "--no-pdm"]
    data = model.read_bytes()
    model.write_bytes(data[:-100] + bytes([data[-100] ^ 1]) + data[-99:])  # one bit of one weight
    assert main(evaluate) == 2
    assert f"{model}: SHA-256 differs from the one in {folder / 'last.json'}" in one_line_error(capsys)
    model.write_bytes(data[: len(data) // 2])
    assert main(evaluate) == 2 and "truncated, corrupted" in one_line_error(capsys)
    sidecar = json.loads((folder / "last.json").read_text())
    del sidecar["sha256"]  # an old sidecar: the safetensors header still catches the truncation
    (folder / "last.json").write_text(json.dumps(sidecar))
    assert main(evaluate) == 2 and "not a readable safetensors file" in one_line_error(capsys)

    run = tmp_path / "run"
    shutil.copytree(reference, run, ignore=shutil.ignore_patterns("csv", "tensorboard"))
    state = run / "checkpoints" / RESUME_FILE
    data = state.read_bytes()
    state.write_bytes(data[:-5] + bytes([data[-5] ^ 1]) + data[-4:])
    assert train_cli(world, run, resume=True) == 2
    assert "do not match the SHA-256 it records: the file is corrupted" in one_line_error(capsys)
    state.write_bytes(data[:-1000])
    assert train_cli(world, run, resume=True) == 2 and "not a readable safetensors file" in one_line_error(capsys)


def test_writes_are_atomic_and_bad_weights_are_never_written(reference, tmp_path, monkeypatch):
    config = load_config(None, TINY)
    planner = build_planner(config.model, config.data.num_future)
    path = save_checkpoint(tmp_path / "model", planner, config)
    before = path.read_bytes()

    def interrupted(fd: int) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(files.os, "fsync", interrupted)  # the crash hits after the bytes, before the rename
    with torch.no_grad():
        planner.decoder.score_head[2].bias.add_(1.0)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, planner, config)
    monkeypatch.undo()
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["model.json",
                                                                                           "model.safetensors"]
    with torch.no_grad():
        planner.decoder.score_head[2].bias.fill_(float("nan"))
    with pytest.raises(NonFiniteWeightsError, match=r"decoder.score_head.2.bias holds NaN or inf; the checkpoint"):
        save_checkpoint(path, planner, config)
    assert path.read_bytes() == before


class Payload:
    """Unpickling this creates ``marker``: any code could run there instead."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return Path.touch, (self.marker,)


def test_pickled_payloads_are_refused_and_never_unpickled(world, reference, tmp_path, capsys):
    marker = tmp_path / "payload_ran"
    evil = tmp_path / "evil.pt"
    torch.save({"state_dict": {"w": torch.zeros(1)}, "extra": Payload(marker)}, evil)
    torch.load(evil, weights_only=False)  # the payload is live: a plain load runs it
    assert marker.exists()
    marker.unlink()

    folder = tmp_path / "checkpoints"
    shutil.copytree(reference / "checkpoints", folder)
    shutil.copy(evil, folder / "last.safetensors")
    assert main(["evaluate", "--checkpoint", str(folder / "last.safetensors"), "--data", str(world), "--quiet",
                 "--no-pdm"]) == 2
    assert "last.safetensors: holds a pickle (torch.save or a Lightning .ckpt), which is never loaded" in \
        one_line_error(capsys)
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / RESUME_FILE).write_bytes(pickle.dumps(Payload(marker), protocol=2))  # a raw pickle
    assert train_cli(world, run, resume=True) == 2 and "holds a pickle" in one_line_error(capsys)
    assert train_cli(world, tmp_path / "other", f"model.backbone_weights={evil}") == 2
    assert "evil.pt: refused, the pickle holds more than tensors and plain data" in one_line_error(capsys)
    assert not marker.exists()


def test_nan_loss_stops_naming_the_term_and_batch_and_keeps_the_good_checkpoints(world, tmp_path, monkeypatch,
                                                                              capsys):
    out = tmp_path / "run"

    class PoisonAt(L.Callback):
        """Makes the score head NaN before step 9, and notes the checkpoint files on disk then."""

        def on_train_batch_start(self, trainer, module, batch, batch_idx) -> None:
            if trainer.global_step == 9:
                self.files = {p.name: p.read_bytes() for p in (out / "checkpoints").iterdir()}
                with torch.no_grad():
                    module.planner.decoder.score_head[2].bias.fill_(float("nan"))

    poison = PoisonAt()
    monkeypatch.setattr(loop, "train", partial(loop.train, callbacks=[poison]))
    assert train_cli(world, out) == 2
    err = one_line_error(capsys)
    assert "error: training stopped: loss term(s) loss, score became NaN or inf at step 9 (epoch 1, batch 2; " \
           "samples train-scene_0000" in err
    assert "trajectory=" in err and "trajectory=nan" not in err and "score=nan" in err
    assert {p.name: p.read_bytes() for p in (out / "checkpoints").iterdir()} == poison.files
    assert read_resume_state(out / "checkpoints" / RESUME_FILE)["global_step"] == 8
    assert all(bool(torch.isfinite(t).all()) for t in weights(out).values())


# --------------------------------------------------------------------------------------------------
# Bad input through the CLI: one line naming the file or field, status 2, no traceback


def _copy(world: Path, tmp_path: Path) -> Path:
    root = tmp_path / "data"
    shutil.copytree(world, root)
    return root


def _rewrite(root: Path, name: str, change) -> None:
    """Apply ``change`` to a scene file's arrays and update the manifest, so that only the contents are wrong."""
    path = root / name
    if path.suffix == ".npy":
        np.save(path, change(np.load(path)))
    else:
        with np.load(path) as stored:
            arrays = {key: stored[key] for key in stored.files}
        files.save_npz(path, **change(arrays))
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["files"][name] = file_record(path)
    (root / "manifest.json").write_text(json.dumps(manifest))


def _with_ego(row: int, column: int, value: float):
    def change(arrays):
        arrays["ego"] = arrays["ego"].copy()
        arrays["ego"][row, column] = value
        return arrays
    return change


def _config_file(tmp_path: Path, text: str) -> list[str]:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    return ["--config", str(path)]


def _case(name: str, world: Path, reference: Path, tmp_path: Path) -> tuple[list[str], str]:
    """(arguments of `dynflowdrive`, a part of the expected message) for the bad input ``name``."""
    train = ["train", "--out", str(tmp_path / "out"), "--quiet", *RUN]
    if name.startswith(("YAML", "misspelt", "value")):  # --data, so that no default path can be read
        train += ["--data", str(world)]
    if name == "missing data folder":
        return [*train, "--data", str(tmp_path / "nowhere")], "nowhere: dataset folder does not exist (run `dynflow"
    if name == "empty data folder":
        (tmp_path / "empty").mkdir()
        return [*train, "--data", str(tmp_path / "empty")], "empty: dataset folder is empty"
    root = _copy(world, tmp_path)
    scene = "train/scene_00000"
    if name == "dataset of another format version":
        manifest = json.loads((root / "manifest.json").read_text())
        (root / "manifest.json").write_text(json.dumps({**manifest, "format_version": 99}))
        return [*train, "--data", str(root)], "manifest.json: format_version must be 2, got 99 (regenerate"
    if name == "missing camera image":
        (root / scene / "images.npy").unlink()
        return [*train, "--data", str(root)], f"{scene}/images.npy: file is missing"
    if name == "image of the wrong size":
        _rewrite(root, f"{scene}/images.npy", lambda images: np.ascontiguousarray(images[..., :40]))
        return [*train, "--data", str(root)], (f"{scene}/images.npy: camera images are (7, 1, 3, 32, 40) (key frames, "
                                               "cameras, 3, H, W), expected (7, 1, 3, 32, 48)")
    if name == "NaN in ego status":  # the speed at t; a DataLoader worker process finds it
        _rewrite(root, f"{scene}/log.npz", _with_ego(0, 3, float("nan")))
        return [*train, "data.workers=1", "--data", str(root)], \
            f"{scene}/log.npz: ego holds NaN or inf (first at row 0)"
    if name == "inf in trajectories":  # a future position
        _rewrite(root, f"{scene}/log.npz", _with_ego(20, 0, float("inf")))
        return [*train, "--data", str(root)], f"{scene}/log.npz: ego holds NaN or inf (first at row 20)"
    if name == "YAML syntax error":
        return [*train, *_config_file(tmp_path, "train: [1, 2\n")], "bad.yaml: YAML syntax error at line 2"
    if name == "YAML that would run code":
        code = f"seed: !!python/object/apply:os.system ['touch {tmp_path / 'ran'}']\n"
        return [*train, *_config_file(tmp_path, code)], "bad.yaml: YAML syntax error at line 1"
    if name == "misspelt config key":
        return [*train, *_config_file(tmp_path, "train:\n  learnig_rate: 0.1\n")], \
            "bad.yaml: unknown key train.learnig_rate (valid keys of train:"
    if name == "value out of range":
        return [*train, *_config_file(tmp_path, "world_model:\n  alpha: 1.5\n")], \
            "bad.yaml: world_model.alpha must be in [0.0, 1.0], got 1.5"
    if name == "checkpoint from an incompatible config":
        folder = tmp_path / "checkpoints"
        shutil.copytree(reference / "checkpoints", folder)
        sidecar = json.loads((folder / "last.json").read_text())
        sidecar["config"]["model"]["width"] = 64
        (folder / "last.json").write_text(json.dumps(sidecar))
        return ["evaluate", "--checkpoint", str(folder / "last.safetensors"), "--data", str(world), "--no-pdm"], (
            "last.safetensors: the weights do not fit the config in last.json (encoder.scene_queries has shape "
            "(4, 32), the config builds (4, 64)")
    if name == "nothing to resume":
        return [*train, "--data", str(root), "--resume"], "out: nothing to resume, "
    raise AssertionError(name)


BAD_INPUTS = ["missing data folder", "empty data folder", "dataset of another format version", "missing camera image",
              "image of the wrong size", "NaN in ego status", "inf in trajectories", "YAML syntax error",
              "YAML that would run code", "misspelt config key", "value out of range",
              "checkpoint from an incompatible config", "nothing to resume"]


@pytest.mark.parametrize("name", BAD_INPUTS)
def test_bad_input_is_one_line_naming_it_and_status_2(name, world, reference, tmp_path, capsys):
    args, expected = _case(name, world, reference, tmp_path)
    assert main(args) == 2
    err = one_line_error(capsys)
    assert expected in err, err
    assert not (tmp_path / "ran").exists()
    if name in ("missing data folder", "dataset of another format version"):
        with pytest.raises(DatasetError, match=expected.split(" (")[0]):  # --debug: the exception itself
            main(["--debug", *args])


def test_bad_input_in_a_real_process_prints_no_traceback(tmp_path):
    done = subprocess.run([sys.executable, "-m", "dynflowdrive.cli", "evaluate", "--planner", "expert", "--data",
                           str(tmp_path / "nowhere"), "--no-pdm"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "nowhere: dataset folder does not exist" in done.stderr


# --------------------------------------------------------------------------------------------------
# Several processes


def test_epoch_sampler_shards_resumes_and_pads_only_for_training():
    one = EpochSampler(14, shuffle=True, seed=3, rank=0, world_size=1)
    two = [EpochSampler(14, shuffle=True, seed=3, rank=r, world_size=2) for r in range(2)]
    order = list(one)
    assert sorted(order) == list(range(14))
    # the k-th batches of 2 processes x 2 samples hold the k-th global batch of 4 of one process
    shards = [list(s) for s in two]
    for k in range(3):
        assert sorted(shards[0][2 * k:2 * k + 2] + shards[1][2 * k:2 * k + 2]) == sorted(order[4 * k:4 * k + 4])
    one.set_epoch(1)
    assert list(one) != order  # a new order per epoch, a function of (seed, epoch) only
    one.resume_at(1, 8)  # after two global batches of 4 of epoch 1
    assert list(one) == np.random.default_rng([3, 1]).permutation(14)[8:].tolist()
    assert len(one) == 14  # Lightning counts the epoch's batches from it and goes on from the restored index
    padded = EpochSampler(7, shuffle=False, rank=1, world_size=2)
    assert list(padded) == [1, 3, 5, 0]  # training: every process takes 4 steps' worth
    assert list(EpochSampler(7, shuffle=False, pad=False, rank=1, world_size=2)) == [1, 3, 5]
    assert [sharded_batches(7, 3, r, 2) for r in range(2)] == [[[0, 1, 2], [6]], [[3, 4, 5]]]


DDP_RUN = """
import sys
import torch
torch.set_num_threads(1)
from dynflowdrive.cli import main
world, out, metrics, *overrides = sys.argv[1:]
assert main(["train", "--data", world, "--out", out, "--quiet", *overrides]) == 0
assert main(["evaluate", "--checkpoint", out + "/checkpoints/last.safetensors", "--data", world, "--out", metrics,
             "--batch-size", "3", "--quiet", "--no-pdm"]) == 0
"""


def test_ddp_on_two_processes_follows_one_process_and_distributed_evaluation_is_exact(world, tmp_path):
    vanilla = [*TINY, "train.batch_size=4"]  # the global batch: 2 samples per process under DDP
    script, ddp, one = tmp_path / "ddp_run.py", tmp_path / "ddp", tmp_path / "one"
    script.write_text(DDP_RUN)
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(script), str(world), str(ddp), str(tmp_path / "ddp.json"), *vanilla, "train.devices=2",
                           "train.strategy=ddp"], capture_output=True, text=True, timeout=400,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    assert main(["train", "--data", str(world), "--out", str(one), "--quiet", *vanilla]) == 0
    curve = {run: [float(loss) for _, loss, _ in logged(run) if loss] for run in (ddp, one)}
    assert len(curve[one]) == 12
    np.testing.assert_allclose(curve[ddp], curve[one], rtol=1e-5, atol=0)
    assert main(["evaluate", "--checkpoint", str(ddp / "checkpoints" / "last.safetensors"), "--data", str(world),
                 "--out", str(tmp_path / "one.json"), "--batch-size", "3", "--quiet", "--no-pdm"]) == 0
    distributed, single = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("ddp", "one"))
    assert distributed == single and single["samples"] == 7


def test_read_json_pauses_the_collector_and_restores_it_even_on_a_bad_file(tmp_path):
    good, bad = tmp_path / "map.json", tmp_path / "broken.json"
    good.write_text('{"drivable_area": [[[0.0, 1.5], [2.0, 3.0]]], "route": []}')
    bad.write_text('{"drivable_area": [')
    seen = []
    original = json.loads
    with mock.patch.object(json, "loads", lambda text: seen.append(gc.isenabled()) or original(text)):
        assert read_json(good) == {"drivable_area": [[[0.0, 1.5], [2.0, 3.0]]], "route": []}
        assert gc.isenabled()
        with pytest.raises(json.JSONDecodeError):
            read_json(bad)
        assert gc.isenabled()
        gc.disable()
        try:
            read_json(good)
            assert not gc.isenabled()  # a caller's disabled collector stays disabled
        finally:
            gc.enable()
    assert seen == [False, False, False]
