"""Outputs typed by kind: a command replaces only files of the kinds it writes, and ``--overwrite`` deletes only
what the package wrote.

A tree holds one file of every kind the package writes (``dynflowdrive.io.kinds.KINDS``), made once by tiny
real runs: a dataset (1 train, 1 val, 1 test scene of 3.5 s, one 32 x 48 camera), a flow run of 2 steps, its
metrics, predictions and world-health figures, anchors, a contact sheet, an ego-status MLP of 2 steps, a drive,
the pictures of one sample, a suite's tables, the nuScenes export of a six-camera scene and its cache. The
VAE's files are made without diffusers, and two kinds no output option can name are left out; why is written
beside them (:data:`MADE_HERE`, :data:`NOT_IN_TREE`). Every output option of every
subcommand (``--out``, ``--save-predictions``, ``--png``, ``--results``) is pointed at each file of another
kind than it writes, with and without ``--overwrite``: each is refused in one line with exit 2, and the
SHA-256 of every file of the tree is the same afterwards. Then ``train --overwrite`` into a finished run and
``generate --overwrite`` into a folder of someone else's keep every file the package did not write there.

Composing a config (Hydra) costs most of a refused command; the tests compose each distinct config once.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import save_file

from dynflowdrive import compose as composing
from dynflowdrive.cli import main
from dynflowdrive.data.synthetic.generate import generate_dataset
from dynflowdrive.io.kinds import KINDS, MARKER, file_kind
from dynflowdrive.io.outputs import claim_folder, record_files
from dynflowdrive.train.pretrain_vae import VAE_FILES
from tests.test_reliability import FLOW, TINY, WORLD

pytestmark = [pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.usefixtures("one_thread")]

RUN = [*TINY, *FLOW, "train.max_steps=2", "train.batch_size=4"]  # a flow run: it writes world weights too
WORLD_YAML = ("world:\n  train_scenes: 1\n  val_scenes: 1\n  test_scenes: 1\n  scene_seconds: 3.5\n  cameras: front\n"
              "  image_height: 32\n  image_width: 48\n  workers: 1\n")
# one file of each kind, relative to the tree
KIND_FILES = {
    "dataset_manifest": "data/manifest.json",
    "dataset_file": "data/train/scene_00000/map.json",
    "cache_manifest": "cache/manifest.json",
    "cache_file": "cache/train/scene-0061/frames.npz",  # the first scene name of v1.0-mini's train split
    "export_record": "export/dynflowdrive_export.json",
    "export_file": "export/v1.0-mini/scene.json",
    "checkpoint_weights": "run/checkpoints/last.safetensors",
    "checkpoint_sidecar": "run/checkpoints/last.json",
    "world_weights": "run/checkpoints/last.world.safetensors",
    "resume_state": "run/checkpoints/resume.safetensors",
    "run_record": "run/run.json",
    "run_config": "run/config.yaml",
    "training_log": "run/csv/metrics.csv",
    "pdm_labels": "run/pdm_labels/train.safetensors",
    "metrics": "metrics.json",
    "predictions": "predictions.npz",
    "anchors": "anchors.safetensors",
    "vae": "vae/diffusion_pytorch_model.safetensors",
    "ego_mlp": "ego_mlp/ego_mlp.safetensors",
    "world_health": "world_health.json",
    "episodes": "drive/summary.json",
    "table": "suite/tables.md",
    "figure": "sheet.png",
    "report": "pictures/index.md",
    "marker": "drive/.dynflowdrive.json",
}
# made here without the command that writes them, and why: the record each is known by is the same
MADE_HERE = {
    "vae": "pretraining loads diffusers (10 s and more); the folder holds a VAE's files under the names "
           "pretrain-vae writes, recorded as it records them (test_pretrain_vae checks a real one)",
}
NOT_IN_TREE = {
    "feature_cache": "written by training into world_model.latent_cache_dir or model.trunk_cache_dir, which no "
                     "output option names",
    "run_metrics": "the record of a suite's run (a whole `ablate` run: train, then score val and test)",
}


def file_options(tree: Path) -> dict[str, tuple[str, list[str]]]:
    """Option -> (the kind it writes, the command line with the target last)."""
    data, checkpoint = str(tree / "data"), str(tree / KIND_FILES["checkpoint_weights"])
    return {
        "evaluate --out": ("metrics", ["evaluate", "--checkpoint", checkpoint, "--data", data, "--no-pdm", "--quiet",
                                       "--out"]),
        "evaluate --save-predictions": ("predictions", ["evaluate", "--checkpoint", checkpoint, "--data", data,
                                                        "--no-pdm", "--quiet", "--save-predictions"]),
        "anchors --out": ("anchors", ["anchors", "--data", data, "--modes", "2", "--global", "--out"]),
        "world-health --out": ("world_health", ["world-health", "--checkpoint", checkpoint, "--data", data,
                                                "--limit", "1", "--quiet", "--out"]),
        "inspect --png": ("figure", ["inspect", "--data", data, "--png"]),
    }


def folder_options(tree: Path, work: Path) -> dict[str, list[str]]:
    """Option -> the command line with the target last (a folder output never replaces a file)."""
    data, checkpoint = str(tree / "data"), str(tree / KIND_FILES["checkpoint_weights"])
    config = ["--config", str(work / "world.yaml")]
    loop = ["closed-loop", "--runs", str(work / "runs"), "--data", data, "--seconds", "2", "--quiet"]
    return {
        "generate --out": ["generate", "--quiet", *config, "--out"],
        "train --out": ["train", "--data", data, "--quiet", *RUN, "--out"],
        "pretrain-vae --out": ["pretrain-vae", "--data", data, "--out"],
        "train-ego-mlp --out": ["train-ego-mlp", "--data", data, "--steps", "2", "--out"],
        "prepare-nuscenes --out": ["prepare-nuscenes", "--dataroot", str(tree / "export"), "--version", "v1.0-mini",
                                   "--out"],
        "export-nuscenes --out": ["export-nuscenes", "--data", str(tree / "six"), "--version", "v1.0-mini",
                                  "--out"],
        "visualize --out": ["visualize", "--checkpoint", checkpoint, "--data", data, "--samples", "1", "--quiet",
                            "--out"],
        "drive --out": ["drive", "--planner", "constant_velocity", "--data", data, "--split", "val", "--seconds", "2",
                        "--quiet", "--out"],
        "closed-loop --out": [*loop, "--out"],
        "closed-loop --results": [*loop, "--out", str(work / "episodes"), "--results"],
        "main --out": ["main", "--quiet", "--out"],
        "ablate --out": ["ablate", "--tables-only", "--data", data, "--quiet", "--out"],
    }


@pytest.fixture(scope="module")
def composed_once():
    """Compose each distinct config once for the module (Hydra takes most of a refused command's time)."""
    original = composing.compose
    cached = functools.cache(lambda words, rest, named: original(list(words), *rest, **dict(named)))
    composing.compose = lambda words, *rest, **named: cached(tuple(words), rest, tuple(sorted(named.items())))
    yield
    composing.compose = original


def _run(*args: str) -> None:
    assert main(list(args)) == 0, args


@pytest.fixture(scope="module")
def tree(tmp_path_factory, composed_once) -> Path:
    root = tmp_path_factory.mktemp("kinds") / "tree"
    generate_dataset(root / "data", dataclasses.replace(WORLD, train_scenes=1, test_scenes=1), seed=0, progress=False)
    data = str(root / "data")
    _run("train", "--data", data, "--out", str(root / "run"), "--quiet", *RUN,  # the PDM head: its labels
         "model.pdm_head=true", "train.pdm_stride=10", "train.pdm_epochs=1")
    checkpoint = str(root / KIND_FILES["checkpoint_weights"])
    _run("evaluate", "--checkpoint", checkpoint, "--data", data, "--no-pdm", "--quiet", "--out",
         str(root / "metrics.json"), "--save-predictions", str(root / "predictions.npz"))
    _run("anchors", "--data", data, "--modes", "2", "--global", "--out", str(root / "anchors.safetensors"))
    _run("world-health", "--checkpoint", checkpoint, "--data", data, "--limit", "1", "--quiet", "--out",
         str(root / "world_health.json"))
    _run("inspect", "--data", data, "--png", str(root / "sheet.png"))
    _run("train-ego-mlp", "--data", data, "--out", str(root / "ego_mlp"), "--steps", "2")
    _run("drive", "--planner", "constant_velocity", "--data", data, "--split", "val", "--seconds", "2", "--quiet",
         "--out", str(root / "drive"))
    _run("visualize", "--checkpoint", checkpoint, "--data", data, "--samples", "1", "--quiet", "--out",
         str(root / "pictures"))
    _run("ablate", "--tables-only", "--data", data, "--out", str(root / "suite"), "--quiet")
    six = root / "six"  # an export needs the six cameras of the nuScenes rig
    generate_dataset(six, dataclasses.replace(WORLD, train_scenes=1, val_scenes=0, cameras="nuscenes"), seed=0,
                     progress=False)
    _run("export-nuscenes", "--data", str(six), "--out", str(root / "export"), "--version", "v1.0-mini")
    _run("prepare-nuscenes", "--dataroot", str(root / "export"), "--version", "v1.0-mini", "--out", str(root / "cache"),
         "nuscenes.image_height=32", "nuscenes.image_width=48")
    _vae(root / "vae")
    return root


def _vae(folder: Path) -> None:
    """A VAE's files as pretrain-vae names and records them (MADE_HERE)."""
    import torch
    from PIL import Image

    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"_class_name": "AutoencoderKL", "latent_channels": 4}))
    save_file({"encoder.conv_in.weight": torch.zeros(8, 3, 3, 3)}, str(folder / "diffusion_pytorch_model.safetensors"),
              metadata={"format": "pt"})  # as diffusers writes it: nothing of the package's
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(folder / "reconstructions.png")
    (folder / "pretrain_vae.json").write_text(json.dumps({"steps": 2}))
    record_files(folder, "pretrain-vae", VAE_FILES)


def digests(root: Path) -> dict[str, str]:
    """SHA-256 of every file under ``root`` (and every folder's name, as ``/``)."""
    return {p.relative_to(root).as_posix(): "/" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*"))}


def stats(root: Path) -> dict[str, tuple]:
    """Every name under ``root``, a file's with its inode, size and mtime: any write or rename changes one (a
    folder's mtime changes with the lock file a writer holds beside its output)."""
    return {p.relative_to(root).as_posix(): (p.stat().st_ino,) if p.is_dir() else
            (p.stat().st_ino, p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


@pytest.fixture()
def work(tmp_path, monkeypatch) -> Path:
    """The working directory of a command: default output paths (runs/...) land here, not in the tree."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "world.yaml").write_text(WORLD_YAML)
    (tmp_path / "runs").mkdir()
    return tmp_path


def test_every_file_of_the_tree_records_its_kind(tree):
    assert {kind: file_kind(tree / rel) for kind, rel in KIND_FILES.items()} == {kind: kind for kind in KIND_FILES}
    assert set(KIND_FILES) | set(NOT_IN_TREE) == set(KINDS)
    unknown = [p.relative_to(tree).as_posix() for p in tree.rglob("*") if p.is_file() and file_kind(p) is None]
    assert not unknown  # every file a command wrote here (export JPEGs, TensorBoard events, drive scenes, ...)


def _refusals(options: dict[str, list[str]], targets: dict[str, str], tree: Path, overwrite: bool,
              capsys) -> dict[str, str]:
    """Run every option onto every target; what went wrong, by case ({} when each was refused in one line and
    changed nothing)."""
    wrong, before = {}, stats(tree)
    for name, command in options.items():
        for rel in targets.values():
            status = main([*command, str(tree / rel), *(["--overwrite"] if overwrite else [])])
            err = capsys.readouterr().err.strip()
            case = f"{name} {rel}{' --overwrite' if overwrite else ''}"
            after = stats(tree)
            if status != 2 or not err.startswith("error: ") or "\n" in err or rel not in err:
                wrong[case] = f"exit {status}: {err[-300:]}"
            elif after != before:
                wrong[case] = "changed the tree"
            before = after
    return wrong


@pytest.mark.parametrize("overwrite", [False, True], ids=["", "--overwrite"])
def test_no_file_output_replaces_a_file_of_another_kind(tree, work, overwrite, capsys):
    before = digests(tree)
    wrong = {}
    for name, (writes, command) in file_options(tree).items():
        others = {kind: rel for kind, rel in KIND_FILES.items() if kind != writes}
        wrong.update(_refusals({name: command}, others, tree, overwrite, capsys))
    assert not wrong
    assert digests(tree) == before


@pytest.mark.parametrize("overwrite", [False, True], ids=["", "--overwrite"])
def test_no_folder_output_replaces_a_file(tree, work, overwrite, capsys):
    before = digests(tree)
    assert not _refusals(folder_options(tree, work), KIND_FILES, tree, overwrite, capsys)
    assert digests(tree) == before
    assert sorted(p.name for p in work.iterdir()) == ["runs", "world.yaml"]  # nothing made beside, either


def test_a_refusal_names_the_file_its_kind_and_what_the_option_writes(tree, work, capsys):
    target = tree / KIND_FILES["checkpoint_weights"]
    assert main(["anchors", "--data", str(tree / "data"), "--modes", "2", "--out", str(target), "--overwrite"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: {target}: holds checkpoint weights written by dynflowdrive, and --out writes anchor trajectories; "
        "a file of another kind is never replaced, not even with --overwrite: choose another --out")
    target = tree / KIND_FILES["dataset_manifest"]
    assert main(["evaluate", "--planner", "expert", "--data", str(tree / "data"), "--no-pdm", "--quiet",
                 "--out", str(target)]) == 2
    assert f"{target}: holds a synthetic dataset's manifest written by dynflowdrive, and --out writes a metrics " \
        "JSON" in capsys.readouterr().err


def test_an_output_replaces_a_file_of_its_own_kind_and_someone_else_s_only_with_overwrite(tree, work, capsys):
    metrics = work / "metrics.json"
    shutil.copy(tree / KIND_FILES["metrics"], metrics)
    evaluate = ["evaluate", "--planner", "constant_velocity", "--data", str(tree / "data"), "--no-pdm", "--quiet",
                "--out", str(metrics)]
    assert main(evaluate) == 0 and json.loads(metrics.read_text())["planner"] == "constant_velocity"
    mine = work / "mine.json"
    mine.write_text("{}")
    evaluate[-1] = str(mine)
    assert main(evaluate) == 2 and mine.read_text() == "{}"
    assert "mine.json: exists and was not written by dynflowdrive" in capsys.readouterr().err
    assert main([*evaluate, "--overwrite"]) == 0 and file_kind(mine) == "metrics"


# the names a folder output writes, where a file of another kind is: refused before any work, --overwrite or not
COLLISIONS = {
    "prepare-nuscenes into a dataset (manifest.json)": (
        lambda t: ["prepare-nuscenes", "--dataroot", str(t / "export"), "--version", "v1.0-mini", "--out",
                   str(t / "data")], "data/manifest.json: holds a synthetic dataset's manifest"),
    "generate into a nuScenes cache (manifest.json)": (
        lambda t: ["generate", "--quiet", "--config", "world.yaml", "--out", str(t / "cache")],
        "cache/manifest.json: holds a nuScenes cache's manifest"),
    "drive into a suite's tables (summary.json)": (
        lambda t: ["drive", "--planner", "constant_velocity", "--data", str(t / "data"), "--split", "val",
                   "--seconds", "2", "--quiet", "--out", str(t / "suite")], "suite/summary.json: holds a table"),
    "ablate into a drive (summary.json)": (
        lambda t: ["ablate", "--tables-only", "--data", str(t / "data"), "--quiet", "--out", str(t / "drive")],
        "drive/summary.json: holds closed-loop episodes"),
}


@pytest.mark.parametrize("name", list(COLLISIONS))
def test_a_folder_output_never_replaces_a_file_of_another_kind_at_a_name_it_writes(name, tree, work, capsys):
    command, message = COLLISIONS[name]
    before = digests(tree)
    assert main([*command(tree), "--overwrite"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "never replaced" in err and "\n" not in err, err
    assert digests(tree) == before


def _user_files(folder: Path, names: tuple[str, ...]) -> dict[str, str]:
    for rel in names:
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        (folder / rel).write_text(f"the user's own {rel}\n")
    return {rel: f"the user's own {rel}\n" for rel in names}


def test_train_overwrite_removes_only_the_files_the_run_wrote(tree, work):
    run = work / "run"
    shutil.copytree(tree / "run", run)
    backup = run / "checkpoints" / "best_backup.safetensors"  # a package file, but not the run's at this name
    shutil.copy(run / "checkpoints" / "best.safetensors", backup)
    mine = _user_files(run, ("README.md", "checkpoints/notes.md", "csv/analysis.csv", "tensorboard/notes.txt"))
    (run / "tensorboard" / "mine").mkdir()
    old_events = {p.name for p in (run / "tensorboard").glob("events.out.tfevents.*")}
    recorded = json.loads((run / "run.json").read_text())["files"]
    assert set(recorded) == {p.relative_to(run).as_posix() for p in run.rglob("*") if p.is_file()} - \
        {"checkpoints/best_backup.safetensors", *mine}
    assert main(["train", "--data", str(tree / "data"), "--out", str(run), "--quiet", "--overwrite", *RUN,
                 "train.max_steps=1"]) == 0
    assert {rel: (run / rel).read_text() for rel in mine} == mine and (run / "tensorboard" / "mine").is_dir()
    assert backup.read_bytes() == (tree / "run" / "checkpoints" / "best.safetensors").read_bytes()
    assert json.loads((run / "checkpoints" / "last.json").read_text())["step"] == 1
    events = {p.name for p in (run / "tensorboard").glob("events.out.tfevents.*")}
    assert len(events) == 1 and not events & old_events  # the old run's event file went, the new one is listed
    files = json.loads((run / "run.json").read_text())["files"]
    assert f"tensorboard/{events.pop()}" in files and not set(files) & {*mine, "checkpoints/best_backup.safetensors"}


def test_generate_overwrite_keeps_every_file_the_dataset_does_not_list(tree, work, capsys):
    mine = work / "mine"
    kept = _user_files(mine, ("precious.txt", "notes/draft.md", "train/readme.txt"))
    (mine / "empty").mkdir()
    config = ["--quiet", "--config", "world.yaml"]
    assert main(["generate", *config, "--out", str(mine)]) == 2  # someone else's folder: only with --overwrite
    assert "mine: is a folder that dynflowdrive did not make" in capsys.readouterr().err
    assert main(["generate", *config, "--out", str(mine), "--overwrite"]) == 0
    assert {rel: (mine / rel).read_text() for rel in kept} == kept and (mine / "empty").is_dir()
    assert file_kind(mine / "manifest.json") == "dataset_manifest"
    # regenerated with one scene less: that scene's files go, the user's file in a scene folder stays
    extra = _user_files(mine, ("test/scene_00000/mine.txt",))
    assert main(["generate", *config, "--out", str(mine), "--test-scenes", "0", "--overwrite"]) == 0
    assert not (mine / "test" / "scene_00000" / "log.npz").exists() and (mine / "test" / "scene_00000").is_dir()
    assert {rel: (mine / rel).read_text() for rel in {**kept, **extra}} == {**kept, **extra}
    assert not list(work.glob(".mine.*"))  # no staging folder left


def test_generate_overwrite_refuses_a_file_of_another_kind_where_the_dataset_puts_one(tree, work, capsys):
    mine = work / "mine"
    sidecar = mine / "train" / "scene_00000" / "map.json"
    sidecar.parent.mkdir(parents=True)
    shutil.copy(tree / KIND_FILES["checkpoint_sidecar"], sidecar)
    before = digests(mine)
    assert main(["generate", "--quiet", "--config", "world.yaml", "--out", str(mine), "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert f"{sidecar}: holds a checkpoint sidecar written by dynflowdrive, where a dataset puts a file" in err
    assert digests(mine) == before and not list(work.glob(".mine.*"))


def test_a_marker_records_the_names_its_command_writes(tree):
    marker = json.loads((tree / "drive" / MARKER).read_text())
    assert marker == {"format": "dynflowdrive-output-v1", "command": "drive", "files": {"summary.json": "episodes"}}
    suite = {p.name: file_kind(p) for p in (tree / "suite").iterdir()}
    assert suite.items() >= {"summary.json": "table", "tables.md": "table", MARKER: "marker"}.items()


def test_folders_written_before_their_records_listed_files_are_still_read(tree, work):
    run = work / "run"
    shutil.copytree(tree / "run", run)
    record = json.loads((run / "run.json").read_text())
    listed = record.pop("files")
    (run / "run.json").write_text(json.dumps(record))  # a run record of before: its files are the layout's
    assert {rel: file_kind(run / rel) for rel in listed} == listed
    (run / "metrics.json").write_text(json.dumps({"variant": "vanilla", "seed": 0, "val": {}}))  # ablate's record
    assert file_kind(run / "metrics.json") == "run_metrics"
    vae = work / "vae"  # a VAE folder of before markers: its pretrain_vae.json marks it
    vae.mkdir()
    for name in ("config.json", "pretrain_vae.json"):
        (vae / name).write_text("{}")
    assert file_kind(vae / "config.json") is None
    claim_folder(vae, "pretrain-vae", False, "a VAE", legacy=("pretrain_vae.json",), writes=VAE_FILES)
    assert file_kind(vae / "config.json") == "vae" and file_kind(vae / MARKER) == "marker"


def test_a_swap_killed_between_its_renames_loses_nothing(work):
    from dynflowdrive.io.outputs import clean_stale_staging

    old = work / ".data.old-4242"  # the folder a killed writer had moved aside; its new one never came
    _user_files(old, ("manifest.json", "mine.txt"))
    (work / ".data.abcd1234.partial").mkdir()
    assert [p.name for p in clean_stale_staging(work / "data")] == [".data.abcd1234.partial"]
    assert sorted(p.name for p in (work / "data").iterdir()) == ["manifest.json", "mine.txt"]
    assert not list(work.glob(".data.*"))
