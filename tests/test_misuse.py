"""Bad input and misuse through the command line, one table row per case (issue 15).

Every row runs `dynflowdrive ...` in this process and asserts the exit status and, for a refusal, a single
line on stderr that names the path or field, with no traceback. A row that guards paths takes a checksum of
everything at them (every file's bytes, every name, empty folders included) before and after: a refusal
leaves every byte as it was. The next case is one more entry of ``CASES``.

The cases that need a real process (Ctrl-C and SIGKILL during `generate`) and the ones that follow a run
through an interruption are separate tests at the end.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import lightning as L
import numpy as np
import pytest

import dynflowdrive.train.loop as loop
from dynflowdrive.cli import main
from dynflowdrive.data.synthetic.generate import generate_dataset
from dynflowdrive.io.files import file_record
from dynflowdrive.io.outputs import output_lock
from tests.test_reliability import TINY, WORLD

pytestmark = [pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.usefixtures("one_thread")]

# the tiny world and planner of tests/test_reliability.py; 4 steps an epoch, 3 steps a finished run
RUN = [*TINY, "train.max_steps=3", "train.max_epochs=5", "train.warmup_steps=1", "train.batch_size=4"]
WORLD_YAML = ("world:\n  train_scenes: 2\n  val_scenes: 1\n  test_scenes: 0\n  scene_seconds: 3.5\n  cameras: front\n"
              "  image_height: 32\n  image_width: 48\n  workers: 1\n")


def tree_digest(path: Path) -> str:
    """SHA-256 over every name under ``path`` (or the file itself) and every file's bytes."""
    digest = hashlib.sha256()
    path = Path(path)
    if not path.exists():
        return "missing"
    if path.is_file():
        return hashlib.sha256(path.read_bytes()).hexdigest()
    for item in sorted(path.rglob("*")):
        digest.update(str(item.relative_to(path)).encode())
        if item.is_file():
            digest.update(hashlib.sha256(item.read_bytes()).digest())
    return digest.hexdigest()


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    return err


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("misuse") / "world"
    generate_dataset(root, WORLD, seed=0, progress=False)
    return root


@pytest.fixture(scope="module")
def finished_run(world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("misuse") / "run"
    assert main(["train", "--data", str(world), "--out", str(out), "--quiet", *RUN]) == 0
    return out


@dataclass
class Case:
    """What one row runs, what it expects, and which paths must come out byte for byte the same."""

    args: list[str]
    status: int
    message: str = ""  # a part of the one-line error (status 2)
    guarded: list[Path] = field(default_factory=list)


def _precious(folder: Path) -> Path:
    folder.mkdir(parents=True)
    (folder / "precious.txt").write_text("a user's own file\n")
    (folder / "notes").mkdir()
    (folder / "notes" / "draft.md").write_text("# mine\n")
    return folder


def _config(tmp: Path, text: str = WORLD_YAML) -> list[str]:
    path = tmp / "world.yaml"
    path.write_text(text)
    return ["--config", str(path)]


def _copy(world: Path, target: Path) -> Path:
    shutil.copytree(world, target)
    return target


def _other_cameras(tmp: Path) -> Path:
    root = tmp / "wide"
    generate_dataset(root, dataclasses.replace(WORLD, train_scenes=0, val_scenes=1, image_width=64), seed=0,
                     progress=False)
    return root


def _six_cameras(tmp: Path) -> Path:
    root = tmp / "six"
    generate_dataset(root, dataclasses.replace(WORLD, train_scenes=0, val_scenes=1, cameras="nuscenes"), seed=0,
                     progress=False)
    return root


def _float_images(world: Path, tmp: Path) -> Path:
    root = _copy(world, tmp / "data")
    rel = "train/scene_00000/images.npy"
    np.save(root / rel, np.load(root / rel).astype(np.float32))
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["files"][rel] = file_record(root / rel)
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def _without(world: Path, tmp: Path, rel: str) -> Path:
    root = _copy(world, tmp / "data")
    (root / rel).unlink()
    return root


def _no_train(tmp: Path) -> Path:
    root = tmp / "empty_train"
    generate_dataset(root, dataclasses.replace(WORLD, train_scenes=0), seed=0, progress=False)
    return root


def _ckpt(run: Path) -> str:
    return str(run / "checkpoints" / "last.safetensors")


GEN = ["--quiet", "--workers", "1"]
CASES: dict[str, Callable[[Path, Path, Path], Case]] = {
    # data loss and silent overwrites
    "generate into a folder dynflowdrive did not make": lambda w, r, t: Case(
        ["generate", "--out", str(_precious(t / "mine")), *GEN, *_config(t)], 2,
        "mine: is a folder that dynflowdrive did not make, where a dataset would go", [t / "mine"]),
    "generate over another dataset": lambda w, r, t: Case(
        ["generate", "--out", str(_copy(w, t / "data")), "--train-scenes", "1", *GEN, *_config(t)], 2,
        "data: holds another dataset (2 / 1 / 0 train / val / test scenes, front cameras, seed 0) than the one "
        "asked for (1 / 1 / 0", [t / "data"]),
    "generate with --force over another dataset": lambda w, r, t: Case(
        ["generate", "--out", str(_copy(w, t / "data")), "--train-scenes", "1", "--force", *GEN, *_config(t)], 2,
        "data: holds another dataset", [t / "data"]),
    "a bare generate in a project root that holds the default world": lambda w, r, t: Case(
        ["generate", "--train-scenes", "1", *GEN, *_config(t)], 2,
        "data/synthetic: holds another dataset", [_copy(w, t / "data" / "synthetic")]),
    "the main job on a data.path that holds another dataset": lambda w, r, t: Case(
        ["main", "--out", str(t / "m"), "--quiet", *_config(t, WORLD_YAML.replace("train_scenes: 2", "train_scenes: 1")
                                                            + f"data:\n  path: {_copy(w, t / 'data')}\n")], 2,
        "data: holds another dataset (2 / 1 / 0 train / val / test scenes, front cameras, seed 0) than the one "
        "asked for (1 / 1 / 0 train / val / test scenes, front cameras, seed 0); set data.path to another folder, "
        "or replace it with `dynflowdrive generate --out", [t / "data"]),
    "ablate on a data folder of another dataset": lambda w, r, t: Case(
        ["ablate", "--data", str(_copy(w, t / "data")), "--out", str(t / "results"), "--quiet", "--scale", "small",
         *_config(t, WORLD_YAML.replace("train_scenes: 2", "train_scenes: 1"))], 2,
        "data: holds another dataset", [t / "data"]),
    "generate into the working directory": lambda w, r, t: Case(
        ["generate", "--out", ".", *GEN, *_config(t)], 2, "is the working directory or one of its parents", [t]),
    "generate into a parent of the working directory": lambda w, r, t: Case(
        ["generate", "--out", "..", *GEN, *_config(t)], 2, "is the working directory or one of its parents",
        [t.parent]),
    "generate while another process writes it": lambda w, r, t: Case(
        ["generate", "--out", str(t / "locked"), *GEN, *_config(t)], 2,
        f"locked: another dynflowdrive process (pid {os.getpid()}) is writing it", [t / "locked"]),
    "export-nuscenes into a folder dynflowdrive did not make": lambda w, r, t: Case(
        ["export-nuscenes", "--data", str(_six_cameras(t)), "--out", str(_precious(t / "mine"))], 2,
        "mine: is a folder that dynflowdrive did not make, where a nuScenes export would go", [t / "mine"]),
    "ablate --tables-only on a data folder of another dataset": lambda w, r, t: Case(
        ["ablate", "--tables-only", "--data", str(_copy(w, t / "data")), "--out", str(t / "results"), "--quiet"],
        0, "", [t / "data"]),
    "ablate into a folder dynflowdrive did not make": lambda w, r, t: Case(
        ["ablate", "--tables-only", "--data", str(w), "--out", str(_precious(t / "mine")), "--quiet"], 2,
        "mine: is a folder that dynflowdrive did not make", [t / "mine"]),
    "train over a finished run": lambda w, r, t: Case(
        ["train", "--data", str(w), "--out", str(_copy(r, t / "run")), "--quiet", *RUN], 2,
        "run: holds a finished run (last checkpoint at step 3); continue it with --resume", [t / "run"]),
    "train into a folder that holds no run": lambda w, r, t: Case(
        ["train", "--data", str(w), "--out", str(_precious(t / "mine")), "--quiet", *RUN], 2,
        "mine: is a folder that dynflowdrive did not make, where a training run would go", [t / "mine"]),
    "train while another process trains it": lambda w, r, t: Case(
        ["train", "--data", str(w), "--out", str(t / "locked"), "--quiet", *RUN], 2,
        "locked: another dynflowdrive process", [t / "locked"]),
    "train with --resume and --overwrite": lambda w, r, t: Case(
        ["train", "--data", str(w), "--out", str(_copy(r, t / "run")), "--quiet", "--resume", "--overwrite", *RUN],
        2, "--resume continues the run in --out and --overwrite starts it anew", [t / "run"]),
    "evaluate --out onto a file dynflowdrive did not write": lambda w, r, t: Case(
        ["evaluate", "--checkpoint", _ckpt(r), "--data", str(w), "--no-pdm", "--quiet", "--out",
         str(_precious(t / "mine") / "precious.txt")], 2, "precious.txt: exists and was not written by dynflowdrive",
        [t / "mine"]),
    "visualize into a folder dynflowdrive did not make": lambda w, r, t: Case(
        ["visualize", "--checkpoint", _ckpt(r), "--data", str(w), "--out", str(_precious(t / "mine"))], 2,
        "mine: is a folder that dynflowdrive did not make, where pictures would go", [t / "mine"]),
    "main into a folder dynflowdrive did not make": lambda w, r, t: Case(
        ["main", "--out", str(_precious(t / "mine")), "--quiet"], 2,
        "mine: is a folder that dynflowdrive did not make, where the main job's report and runs would go",
        [t / "mine"]),
    # silent wrong results
    "train on a dataset without train samples": lambda w, r, t: Case(
        ["train", "--data", str(_no_train(t)), "--out", str(t / "out"), "--quiet", *RUN], 2,
        "empty_train: the train split holds no samples", [t / "out"]),
    "evaluate a checkpoint on data of another image size": lambda w, r, t: Case(
        ["evaluate", "--checkpoint", _ckpt(r), "--data", str(_other_cameras(t)), "--no-pdm", "--quiet"], 2,
        "was trained on other inputs than", []),
    "evaluate a checkpoint on data of another camera count": lambda w, r, t: Case(
        ["evaluate", "--checkpoint", _ckpt(r), "--data", str(_six_cameras(t)), "--no-pdm", "--quiet"], 2,
        "was trained on other inputs than", []),
    "visualize a checkpoint on data of another image size": lambda w, r, t: Case(
        ["visualize", "--checkpoint", _ckpt(r), "--data", str(_other_cameras(t)), "--out", str(t / "pics")], 2,
        "image size (H, W) [32, 48] vs [32, 64]", []),
    "visualize --samples 0": lambda w, r, t: Case(
        ["visualize", "--checkpoint", _ckpt(r), "--data", str(w), "--out", str(t / "pics"), "--samples", "0"], 2,
        "argument --samples: must be >= 1, got 0", [t / "pics"]),
    "visualize --samples -3": lambda w, r, t: Case(
        ["visualize", "--checkpoint", _ckpt(r), "--data", str(w), "--out", str(t / "pics"), "--samples", "-3"], 2,
        "argument --samples: must be >= 1, got -3", [t / "pics"]),
    "evaluate on an empty split": lambda w, r, t: Case(
        ["evaluate", "--checkpoint", _ckpt(r), "--data", str(_no_train(t)), "--split", "train", "--quiet"], 2,
        "empty_train: the train split holds no samples", []),
    "evaluate on an empty split, --no-pdm": lambda w, r, t: Case(
        ["evaluate", "--checkpoint", _ckpt(r), "--data", str(_no_train(t)), "--split", "train", "--quiet",
         "--no-pdm"], 2, "empty_train: the train split holds no samples", []),
    "drive an unknown planner": lambda w, r, t: Case(
        ["drive", "--planner", "autopilot", "--data", str(w), "--split", "val", "--out", str(t / "drive")], 2,
        "argument --planner: invalid choice: 'autopilot'", []),
    "drive a checkpoint on data of another camera count": lambda w, r, t: Case(
        ["drive", "--checkpoint", _ckpt(r), "--data", str(_six_cameras(t)), "--split", "val", "--quiet",
         "--out", str(t / "drive")], 2, "was trained on other inputs than", []),
    "drive on a split without scene logs": lambda w, r, t: Case(
        ["drive", "--planner", "constant_velocity", "--data", str(_without(w, t, "val/scene_00000/log.npz")),
         "--split", "val", "--quiet", "--out", str(t / "drive")], 2, "val/scene_00000/log.npz", [t / "data"]),
    "drive longer than the scenes' logs": lambda w, r, t: Case(
        ["drive", "--planner", "constant_velocity", "--data", str(w), "--split", "val", "--seconds", "30", "--quiet",
         "--out", str(t / "drive")], 2, "--seconds 30: the scenes of", []),
    # tracebacks that are now one line
    "world keyframe_hz 0": lambda w, r, t: Case(
        ["generate", "--out", str(t / "d"), *GEN, *_config(t, "world:\n  keyframe_hz: 0\n")], 2,
        "world.yaml: world.keyframe_hz must be >= 1, got 0", [t / "d"]),
    "world sim_hz 0": lambda w, r, t: Case(
        ["generate", "--out", str(t / "d"), *GEN, *_config(t, "world:\n  sim_hz: 0\n")], 2,
        "world.yaml: world.sim_hz must be >= 1, got 0", [t / "d"]),
    "world scene_seconds inf": lambda w, r, t: Case(
        ["generate", "--out", str(t / "d"), *GEN, *_config(t, "world:\n  scene_seconds: .inf\n")], 2,
        "world.yaml: world.scene_seconds must be a finite number, got inf", [t / "d"]),
    "inspect a sample out of range": lambda w, r, t: Case(
        ["inspect", "--data", str(_copy(w, t / "data")), "--sample", "99999"], 2,
        "--sample must be in [0, 13] (the train split of", [t / "data"]),
    "stored images of another dtype": lambda w, r, t: Case(
        ["train", "--data", str(_float_images(w, t)), "--out", str(t / "out"), "--quiet", *RUN, "data.workers=1"],
        2, "train/scene_00000/images.npy: camera images are float32, the dataset format stores uint8", []),
    "generate --seed -1": lambda w, r, t: Case(
        ["generate", "--out", str(t / "d"), "--seed", "-1", *GEN], 2, "argument --seed: must be >= 0, got -1",
        [t / "d"]),
    "seed -1 in the config": lambda w, r, t: Case(
        ["generate", "--out", str(t / "d"), *GEN, *_config(t, "seed: -1\n")], 2, "world.yaml: seed must be >= 0",
        [t / "d"]),
}
HELD_LOCKS = {"generate while another process writes it": "locked", "train while another process trains it": "locked"}


@pytest.mark.parametrize("name", list(CASES))
def test_misuse_is_refused_in_one_line_and_changes_nothing(name, world, finished_run, tmp_path, monkeypatch, capsys):
    work = tmp_path / "work"
    work.mkdir()
    (work / "keep.txt").write_text("the working directory's own file\n")
    monkeypatch.chdir(work)  # "." and ".." name these, and no configs/ is found here
    case = CASES[name](world, finished_run, work)
    before = {path: tree_digest(path) for path in case.guarded}
    with output_lock(work / HELD_LOCKS[name]) if name in HELD_LOCKS else _nothing():
        status = main(case.args)
    if case.status == 2:
        assert status == 2
        err = one_line_error(capsys)
        assert case.message in err, err
    else:
        assert status == case.status
    assert {path: tree_digest(path) for path in case.guarded} == before
    assert not list(work.parent.glob("**/*.partial")), "a staging folder was left behind"


class _nothing:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc) -> None:
        return None


def test_the_count_of_misuse_classes_is_the_one_the_quickstart_states():
    readme = (Path(__file__).parents[1] / "docs" / "quickstart.md").read_text()
    classes = len(CASES) + len(INTERRUPT_CASES)
    assert f"{classes} classes of bad input and misuse" in readme, classes


def test_an_internal_fault_keeps_its_traceback_and_a_user_error_does_not(world, monkeypatch, capsys):
    import dynflowdrive.viz.inspect as inspect

    def broken(*args, **kwargs):
        raise ValueError("an internal fault")

    monkeypatch.setattr(inspect, "inspect_dataset", broken)
    with pytest.raises(ValueError, match="an internal fault"):  # not exit 2: a bug shows as one
        main(["inspect", "--data", str(world)])
    monkeypatch.undo()
    assert main(["inspect", "--data", str(world / "nowhere")]) == 2
    assert "nowhere: dataset folder does not exist" in one_line_error(capsys)


# --------------------------------------------------------------------------------------------------
# Overwriting on purpose, staging left by a killed writer


def test_overwrite_replaces_a_dataset_and_keeps_a_users_files_in_a_run_folder(world, finished_run, tmp_path, capsys):
    data = _copy(world, tmp_path / "data")
    args = ["generate", "--out", str(data), "--train-scenes", "1", "--overwrite", *GEN, *_config(tmp_path)]
    assert main(args) == 0
    assert json.loads((data / "manifest.json").read_text())["splits"]["train"]["scenes"] == 1
    run = _copy(finished_run, tmp_path / "run")
    (run / "notes.txt").write_text("mine\n")
    old_log = (run / "csv" / "metrics.csv").read_text()
    assert main(["train", "--data", str(world), "--out", str(run), "--quiet", "--overwrite", *RUN,
                 "train.max_steps=2"]) == 0
    assert (run / "notes.txt").read_text() == "mine\n"  # --overwrite removes the run's own parts only
    assert json.loads((run / "checkpoints" / "last.json").read_text())["step"] == 2
    assert (run / "csv" / "metrics.csv").read_text() != old_log
    assert json.loads((run / "run.json").read_text())["status"] == "complete"
    mine = _precious(tmp_path / "mine")
    (mine / "checkpoints").mkdir()
    (mine / "checkpoints" / "notes.txt").write_text("my own checkpoints folder\n")
    assert main(["train", "--data", str(world), "--out", str(mine), "--quiet", "--overwrite", *RUN]) == 0
    assert (mine / "checkpoints" / "notes.txt").is_file() and (mine / "precious.txt").is_file()  # nothing deleted
    assert (mine / "checkpoints" / "last.safetensors").is_file()


def test_stale_staging_of_a_killed_generate_is_cleaned_by_the_next_run(tmp_path):
    config = _config(tmp_path)
    out = tmp_path / "data"
    command = [sys.executable, "-m", "dynflowdrive.cli", "generate", "--out", str(out), "--quiet", "--workers", "2",
               "--train-scenes", "6", "--val-scenes", "0", *config]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    _wait_for_a_scene(tmp_path, process)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait(timeout=60)
    assert list(tmp_path.glob(".data.*.partial")) and not out.exists()
    assert main(["generate", "--out", str(out), "--quiet", "--workers", "1", "--train-scenes", "1", *config]) == 0
    assert not list(tmp_path.glob(".data.*")) and (out / "manifest.json").is_file()


def _default_interrupt() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_for_a_scene(folder: Path, process: subprocess.Popen, timeout: float = 120.0) -> None:
    """Until a worker has written a scene into the staging folder (so the pool and its workers are up)."""
    deadline = time.monotonic() + timeout
    while not list(folder.glob(".data.*.partial/train/scene_*/map.json")):
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, "no scene was written"
        time.sleep(0.1)


# --------------------------------------------------------------------------------------------------
# Interrupts


def test_ctrl_c_during_generate_is_one_line_and_leaves_nothing(tmp_path):
    config = _config(tmp_path)
    out = tmp_path / "data"
    # far more scenes than a loaded machine can write before the signal arrives (8 finished first once, under
    # parallel tests); the interrupt ends the job long before they are done
    command = [sys.executable, "-m", "dynflowdrive.cli", "generate", "--out", str(out), "--quiet", "--workers", "2",
               "--train-scenes", "40", *config]
    # SIGINT at its default in the child, as in a terminal's foreground command: an ignored signal stays ignored
    # across exec, so a worker process that an earlier test left ignoring it would hand that on. (The test
    # failed twice in one day's full runs under load with exit 0, the Ctrl-C unseen; whether this was the
    # cause is not known: a SIGINT-ignoring pytest did not reproduce it.)
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True, preexec_fn=_default_interrupt)
    _wait_for_a_scene(tmp_path, process)
    os.killpg(process.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the parent and both workers get it
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130
    assert err.strip() == f"generate interrupted; {out} is as it was before", err
    assert not out.exists() and not list(tmp_path.glob(".data.*"))


class InterruptAt(L.Callback):
    """Ctrl-C right after the first step of epoch ``epoch``, as a terminal would deliver it."""

    def __init__(self, epoch: int) -> None:
        self.epoch = epoch

    def on_train_batch_end(self, trainer: L.Trainer, *args) -> None:
        if trainer.current_epoch == self.epoch:
            raise KeyboardInterrupt


def test_ctrl_c_during_train_exits_130_marks_the_run_unfinished_and_resume_finishes_it(world, tmp_path,
                                                                                       monkeypatch, capsys):
    out = tmp_path / "run"
    args = ["train", "--data", str(world), "--out", str(out), "--quiet", *RUN, "train.max_steps=12"]
    monkeypatch.setattr(loop, "train", partial(loop.train, callbacks=[InterruptAt(1)]))
    assert main(args) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]  # Lightning prints its own notice before
    assert err == f"interrupted at step 5; continue with `dynflowdrive train --resume --out {out}` (from its last " \
                  "resume state)", err
    monkeypatch.undo()
    assert json.loads((out / "run.json").read_text())["status"] == "interrupted"
    sidecar = json.loads((out / "checkpoints" / "last.json").read_text())
    assert sidecar["complete"] is False and sidecar["step"] == 4  # epoch 0's checkpoint
    metrics = tmp_path / "metrics.json"
    evaluate = ["evaluate", "--checkpoint", _ckpt(out), "--data", str(world), "--no-pdm", "--quiet", "--out",
                str(metrics)]
    assert main(evaluate) == 0
    assert "comes from a run that did not finish (step 4)" in capsys.readouterr().out
    assert json.loads(metrics.read_text())["checkpoint_complete"] is False
    assert main(args) == 2 and "holds an unfinished run (last checkpoint at step 4), interrupted; continue it " \
        "with --resume" in one_line_error(capsys)
    assert main([*args, "--resume"]) == 0
    assert json.loads((out / "run.json").read_text())["status"] == "complete"
    assert json.loads((out / "checkpoints" / "last.json").read_text())["complete"] is True
    assert main(evaluate) == 0
    assert "did not finish" not in capsys.readouterr().out and "checkpoint_complete" not in metrics.read_text()


def test_an_interrupted_ablate_run_resumes_from_its_resume_state(tmp_path, monkeypatch):
    from dynflowdrive.experiments import runs, suites
    from dynflowdrive.train.resume import RESUME_FILE, read_resume_state

    root = tmp_path / "world"
    generate_dataset(root, dataclasses.replace(WORLD, train_scenes=1, test_scenes=1), seed=0, progress=False)
    variant, extra = suites.VARIANTS["vanilla"], ("train.max_steps=8", "train.resume_every=2",
                                                       "model.ego_status=true")

    def run(folder: Path) -> dict:
        return runs.run_one(variant, 0, "small", root, folder, pdm=False, extra=extra)

    reference = run(tmp_path / "reference")
    interrupted = tmp_path / "interrupted"
    monkeypatch.setattr(loop, "train", partial(loop.train, callbacks=[InterruptAt(1)]))
    with pytest.raises(KeyboardInterrupt):
        run(interrupted)
    monkeypatch.undo()
    saved = read_resume_state(interrupted / "checkpoints" / RESUME_FILE)["global_step"]
    assert 0 < saved < 8 and not (interrupted / "metrics.json").exists()
    resumed = run(interrupted)
    assert json.loads((interrupted / "run.json").read_text())["resumed"] is True  # not retrained from scratch
    assert (interrupted / "checkpoints" / "last.safetensors").read_bytes() == \
        (tmp_path / "reference" / "checkpoints" / "last.safetensors").read_bytes()
    assert resumed["val"] == reference["val"] and resumed["test"] == reference["test"]


INTERRUPT_CASES = ("Ctrl-C during generate", "SIGKILL during generate", "Ctrl-C during train",
                   "an interrupted ablate run")


def test_only_the_package_s_own_staging_folders_count_as_stale(tmp_path):
    from dynflowdrive.io.outputs import clean_stale_staging

    for name in ("data", ".data.abcd1234.partial", ".data.old-4242", ".data.mine.partial", ".data.old-copy"):
        (tmp_path / name).mkdir()  # data: the swap finished (tests/test_output_kinds.py: one that did not)
    (tmp_path / ".data.efgh5678.partial").write_text("a file, not a staging folder\n")
    removed = clean_stale_staging(tmp_path / "data")
    assert sorted(p.name for p in removed) == [".data.abcd1234.partial", ".data.old-4242"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".data.efgh5678.partial", ".data.mine.partial",
                                                           ".data.old-copy", "data"]
