"""Every artifact is bound to the files that made it (train/bound_files.py): a checkpoint's sidecar records the
SHA-256 of the VAE, the world weights and the resolved config its run read or wrote, paths never relative to the
working directory; world-health, visualize, a resumed or reused run, closed-loop's finished folders and the NavSim
agent check what they read, and a dataset's manifest is checked against the logs it describes.

The run of this module: a tiny DynFlowDrive run (the sizes of tests/test_visualize.py, 6 steps) trained in folder
``a`` with ``world_model.vae_path=runs/vae``, where ``a/runs/vae`` is a small VAE drawn from seed 1; folder ``b``
holds another ``runs/vae`` (seed 2), as another project beside it would.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dynflowdrive.cli import main
from dynflowdrive.compose import compose_config
from dynflowdrive.config import Config, WorldConfig
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.data.synthetic.generate import generate_dataset
from dynflowdrive.errors import CheckpointError, DatasetError, UserError
from dynflowdrive.evaluation import navsim_agent
from dynflowdrive.evaluation.world_health import world_health_of_checkpoint
from dynflowdrive.experiments import runs
from dynflowdrive.experiments.closed_loop import closed_loop_suite
from dynflowdrive.io.files import read_safetensors, sha256, write_safetensors
from dynflowdrive.model.ego_mlp import MlpRecipe, train_ego_mlp_on
from dynflowdrive.model.planner import build_planner
from dynflowdrive.model.world_features import build_small_vae
from dynflowdrive.train.bound_files import file_digest
from dynflowdrive.train.checkpoint import checkpoint_record, save_checkpoint, world_weights_path
from dynflowdrive.train.loop import train
from dynflowdrive.viz.figures import visualize_checkpoint
from tests.test_visualize import TINY

pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.filterwarnings("ignore:You defined a `validation_step` but have no `val_dataloader`")]

FLOW = ["experiment=dynflowdrive", "setting=plain", *[w for w in TINY if not w.startswith("world_model.vae_path")],
        "world_model.vae_path=runs/vae", "train.max_steps=6"]
# two val scenes (drive's earlier output) and a test split (closed-loop reads it)
WORLD = dataclasses.replace(WorldConfig(), train_scenes=1, val_scenes=2, test_scenes=1, scene_seconds=4.0, workers=1)


def one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    return err


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("binding") / "world"
    generate_dataset(root, WORLD, seed=0, progress=False)
    return root


@pytest.fixture(scope="module")
def run(one_thread, tiny_dataset, tmp_path_factory):
    root, _ = tiny_dataset
    a, b = tmp_path_factory.mktemp("home_a"), tmp_path_factory.mktemp("home_b")
    config = compose_config(FLOW)
    for home, seed in ((a, 1), (b, 2)):
        build_small_vae(config.vae, seed).save_pretrained(home / "runs" / "vae", safe_serialization=True)
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(a)
        path = train(config, a / "run", SyntheticDataset(root, "train", config.data), None, verbose=False)
    return SimpleNamespace(root=root, a=a, b=b, config=config, path=path)


def health_from(folder, run, monkeypatch) -> str:
    monkeypatch.chdir(folder)
    health = world_health_of_checkpoint(run.path, run.root, limit=4, batch_size=4, progress=False)
    return json.dumps(health, sort_keys=True)


# --- the VAE and the world weights -----------------------------------------------------------------------

def test_the_sidecar_binds_the_vae_the_world_weights_and_the_config_never_by_the_working_directory(run):
    files = checkpoint_record(run.path)["files"]
    vae = (run.a / "runs" / "vae").resolve()
    assert files["vae"] == {"path": str(vae), "sha256": file_digest(vae)}  # absolute: read from where it was
    assert files["world_weights"] == {"path": "last.world.safetensors", "sha256": sha256(world_weights_path(run.path))}
    assert files["config"] == {"path": "../config.yaml", "sha256": sha256(run.a / "run" / "config.yaml")}
    assert set(files) == {"vae", "world_weights", "config"}  # learned anchors, no prior MLP, trunk or backbone file


def test_world_health_and_visualize_read_the_runs_vae_from_any_directory(run, tmp_path, monkeypatch):
    here = health_from(run.a, run, monkeypatch)
    assert health_from(run.b, run, monkeypatch) == here  # b's runs/vae is another VAE, never read
    pictures = {}
    for home in (run.a, run.b):
        monkeypatch.chdir(home)
        shown = visualize_checkpoint(run.path, run.root, tmp_path / home.name, samples=1, progress=False)
        assert not shown.notes
        pictures[home] = json.dumps(shown.health, sort_keys=True)
    assert pictures[run.a] == pictures[run.b]


def test_a_replaced_vae_is_refused_in_one_line_naming_it_and_the_sidecar(run, tmp_path, capsys, monkeypatch):
    weights = run.a / "runs" / "vae" / "diffusion_pytorch_model.safetensors"
    kept = tmp_path / "kept.safetensors"
    shutil.copy(weights, kept)
    shutil.copy(run.b / "runs" / "vae" / weights.name, weights)  # the same architecture, other weights
    monkeypatch.chdir(run.a)
    try:
        pictures = ["visualize", "--samples", "1", "--out", str(tmp_path / "p")]
        for command in (["world-health", "--limit", "2"], pictures):
            assert main([*command, "--checkpoint", str(run.path), "--data", str(run.root), "--quiet"]) == 2
            err = one_line(capsys)
            assert f"{(run.a / 'runs' / 'vae').resolve()}: is not the VAE (world_model.vae_path) that " in err
            assert str(run.path.with_suffix(".json")) in err and "recorded" in err
    finally:
        shutil.copy(kept, weights)


def test_world_weights_copied_from_another_run_are_refused(run, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(run.a)  # where the run's runs/vae is
    for suffix in (".safetensors", ".json"):
        shutil.copy(run.path.with_suffix(suffix), tmp_path / f"copy{suffix}")
    copy = tmp_path / "copy.safetensors"
    state, metadata = read_safetensors(world_weights_path(run.path))
    name = sorted(state)[0]
    other = {**state, name: state[name] + 0.01}  # another run of the same config: the same tensors, other values
    write_safetensors(world_weights_path(copy), other, metadata)
    assert main(["world-health", "--checkpoint", str(copy), "--data", str(run.root), "--limit", "2", "--quiet"]) == 2
    err = one_line(capsys)
    assert f"{world_weights_path(copy)}: is not the world weights that {tmp_path / 'copy.json'} records" in err
    shutil.copy(world_weights_path(run.path), world_weights_path(copy))  # its own world weights are read
    assert world_health_of_checkpoint(copy, run.root, limit=2, progress=False)["samples"] == 2
    module_free = save_checkpoint(tmp_path / "bare", build_planner(run.config.model, run.config.data.num_future),
                                  run.config)  # a sidecar that binds no world weights
    shutil.copy(world_weights_path(run.path), world_weights_path(module_free))
    with pytest.raises(CheckpointError, match="bare.world.safetensors: lies beside .*bare.json, which records no "
                                              "world weights"):
        world_health_of_checkpoint(module_free, run.root, limit=2, progress=False)


def test_resuming_from_a_directory_whose_runs_vae_is_another_one_is_refused(run, monkeypatch):
    monkeypatch.chdir(run.b)
    longer = compose_config([*FLOW, "train.max_steps=8"])
    before = {p.name: p.read_bytes() for p in (run.a / "run" / "checkpoints").iterdir()}
    with pytest.raises(CheckpointError, match=r"runs/vae: is not the VAE \(world_model.vae_path\) of .*last.json, "
                                              f"which records {(run.a / 'runs' / 'vae').resolve()}"):
        train(longer, run.a / "run", SyntheticDataset(run.root, "train", longer.data), None, verbose=False,
              resume=True)
    assert {p.name: p.read_bytes() for p in (run.a / "run" / "checkpoints").iterdir()} == before


def test_a_finished_suite_run_is_reused_only_with_its_files_and_weights(tmp_path):
    config = compose_config([*FLOW, f"world_model.vae_path={tmp_path / 'vae'}"])
    build_small_vae(config.vae, 1).save_pretrained(tmp_path / "vae", safe_serialization=True)
    folder = tmp_path / "run"
    weights = save_checkpoint(folder / "checkpoints" / "last", build_planner(config.model, config.data.num_future),
                              config)
    record = {"checkpoint": str(weights), "checkpoint_sha256": sha256(weights)}
    runs.check_same_config(folder, record, config)  # the same run
    with pytest.raises(UserError, match="metrics.json: was computed from other weights than .*last.safetensors"):
        runs.check_same_config(folder, {**record, "checkpoint_sha256": "0" * 64}, config)
    build_small_vae(config.vae, 2).save_pretrained(tmp_path / "vae", safe_serialization=True)  # pretrained again
    with pytest.raises(CheckpointError, match=f"{tmp_path / 'vae'}: is not the VAE .* reusing the finished run"):
        runs.check_same_config(folder, record, config)


# --- closed loop and drive -------------------------------------------------------------------------------

def test_closed_loop_names_a_missing_ego_mlp_in_one_line(world, tmp_path, capsys):
    (tmp_path / "runs").mkdir()
    missing = tmp_path / "nowhere" / "ego_mlp.safetensors"
    assert main(["closed-loop", "--data", str(world), "--runs", str(tmp_path / "runs"), "--ego-mlp", str(missing),
                 "--out", str(tmp_path / "out"), "--seconds", "1", "--quiet"]) == 2
    assert f"--ego-mlp {missing}: no such file" in one_line(capsys)
    assert not (tmp_path / "out").exists()  # refused before any work


def test_closed_loop_reads_no_finished_folder_whose_weights_or_data_changed(world, tmp_path):
    world = shutil.copytree(world, tmp_path / "world")
    config = dataclasses.replace(Config(), data=dataclasses.replace(Config().data, workers=0))
    dataset = SyntheticDataset(world, "val", config.data)
    recipe = MlpRecipe(steps=3, batch_size=4, hidden=8)
    mlp = train_ego_mlp_on(config, world, tmp_path / "mlp", recipe)
    out, results = tmp_path / "episodes", tmp_path / "results"
    options = {"seeds": 1, "seconds": 1.0, "scenes": 1, "videos": 0, "progress": False}
    closed_loop_suite(dataset, config, tmp_path / "runs", mlp, out, results, **options)
    summary = json.loads((out / "log" / "ego_mlp" / "summary.json").read_text())
    assert summary["weights"] == {"path": str(mlp.resolve()), "sha256": sha256(mlp)}
    first = json.loads((results / "closed_loop.json").read_text())["rows"]
    closed_loop_suite(dataset, config, tmp_path / "runs", mlp, out, results, **options)  # the same weights: read
    assert json.loads((results / "closed_loop.json").read_text())["rows"] == first
    manifest = (world / "manifest.json").read_text()
    (world / "manifest.json").write_text(manifest.replace('"generate_seconds": ', '"generate_seconds": 1'))
    with pytest.raises(UserError, match=r"expert/summary.json: driven with .* \(other manifest\)"):
        closed_loop_suite(SyntheticDataset(world, "val", config.data), config, tmp_path / "runs", mlp, out, results,
                          **options)  # the world generated again where it was
    (world / "manifest.json").write_text(manifest)
    train_ego_mlp_on(dataclasses.replace(config, seed=1), world, tmp_path / "mlp", recipe)  # other weights there
    with pytest.raises(UserError, match=r"ego_mlp/summary.json: driven with .* \(other weights .*ego_mlp\.safetensors"):
        closed_loop_suite(dataset, config, tmp_path / "runs", mlp, out, results, **options)


def test_drive_into_its_earlier_output_keeps_only_the_new_episodes_and_others_files(world, tmp_path):
    out = tmp_path / "drive"
    args = ["drive", "--planner", "constant_velocity", "--data", str(world), "--split", "val", "--seconds", "1",
            "--traffic", "log", "--out", str(out), "--quiet"]
    assert main([*args, "--video"]) == 0
    assert sorted(p.name for p in (out / "scenes").iterdir()) == ["scene_00000.json", "scene_00001.json"]
    (out / "scenes" / "notes.txt").write_text("mine")
    (out / "videos" / "mine.gif").write_bytes(b"GIF89a")
    assert main([*args, "--scenes", "1"]) == 0
    assert sorted(p.name for p in (out / "scenes").iterdir()) == ["notes.txt", "scene_00000.json"]
    assert sorted(p.name for p in (out / "videos").iterdir()) == ["mine.gif"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 1 and summary["weights"] is None  # a scripted planner: no weights
    assert summary["data"]["manifest_sha256"] == sha256(world / "manifest.json")


# --- the NavSim agent ------------------------------------------------------------------------------------

NAVSIM = ["experiment=navsim", "model.anchors=learned", "model.num_modes=4", "model.width=32", "model.feedforward=64",
          "model.scene_queries=4", "model.encoder_layers=1", "model.decoder_layers=1", "model.heads=2"]


def test_the_navsim_agent_plans_under_its_checkpoints_config_and_refuses_another(tmp_path):
    config = compose_config(NAVSIM)
    torch.manual_seed(0)
    weights = save_checkpoint(tmp_path / "planner", build_planner(config.model, config.data.num_future), config)
    assert navsim_agent.AgentCore(checkpoint_path=str(weights)).config == config
    navsim_agent.AgentCore(config, checkpoint_path=str(weights)).initialize()  # its own config
    other = compose_config([*NAVSIM, "model.trajectory_scale=5", "world.image_height=48"])  # shapes that fit
    with pytest.raises(CheckpointError, match=r"planner.json: the checkpoint was trained under another config than "
                                              r"the agent's \(differs in model.trajectory_scale, world.image_height\)"):
        navsim_agent.AgentCore(other, checkpoint_path=str(weights))


def test_the_navsim_agents_checkpoint_errors_are_one_line_user_errors(tmp_path):
    config = compose_config(NAVSIM)
    weights = save_checkpoint(tmp_path / "planner", build_planner(config.model, config.data.num_future), config)
    empty = tmp_path / "empty.ckpt"
    empty.write_bytes(b"")
    wide = build_planner(compose_config([*NAVSIM, "model.width=64", "model.feedforward=128"]).model, 8)
    another = tmp_path / "another.ckpt"  # a NavSim run of this agent under another width
    torch.save({"state_dict": {f"agent.planner.{k}": v for k, v in wide.state_dict().items()}}, another)
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {"agent.other.weight": torch.zeros(2)}}, foreign)
    weights.with_name("truncated.safetensors").write_bytes(weights.read_bytes()[:100])
    shutil.copy(weights.with_suffix(".json"), tmp_path / "truncated.json")
    cases = {tmp_path / "missing.safetensors": "missing.json does not exist",
             tmp_path / "truncated.safetensors": "truncated.safetensors: SHA-256 differs",
             tmp_path / "missing.ckpt": "missing.ckpt does not exist", empty: "empty.ckpt: not a readable weight file",
             another: "another.ckpt: the weights do not fit the agent's config (",
             foreign: "foreign.ckpt: not a checkpoint of this agent"}
    for path, expected in cases.items():
        with pytest.raises(UserError) as caught:
            navsim_agent.AgentCore(config, checkpoint_path=str(path)).initialize()
        assert expected in str(caught.value) and "\n" not in str(caught.value), str(caught.value)


# --- a dataset's manifest against its logs ---------------------------------------------------------------

@pytest.mark.parametrize(("field", "value", "expected"), [
    ("sim_hz", 20, "world.sim_hz 20, keyframe_hz 2 and scene_seconds 4.0 give 8 key frames 10 log steps apart; "),
    ("keyframe_hz", 1, "world.sim_hz 10, keyframe_hz 1 and scene_seconds 4.0 give 4 key frames 10 log steps apart"),
    ("scene_seconds", 3.0, "give 6 key frames 5 log steps apart; "),
    ("future_seconds", 2.0, "world.scene_seconds 4.0 + future_seconds 2.0 at sim_hz 10 give 61 log steps; "),
    ("num_cameras", 3, "world.cameras 'ring' (num_cameras 3) is a rig of 3 cameras; "),
    ("lidar", True, "world.lidar is True but train/scene_00000 lacks a lidar.npy"),
])
def test_a_manifest_field_that_contradicts_the_logs_is_refused(tiny_dataset, tmp_path, field, value, expected):
    root = tmp_path / "edited"
    shutil.copytree(tiny_dataset[0], root)
    manifest = json.loads((root / "manifest.json").read_text())
    if manifest["world"]["cameras"] != "ring" and field == "num_cameras":
        manifest["world"]["cameras"] = "ring"
    manifest["world"][field] = value
    (root / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError) as caught:
        SyntheticDataset(root, "train")[0]
    message = str(caught.value)
    assert message.startswith(f"{root / 'manifest.json'}: ") and expected in message and "\n" not in message, message


def test_the_unedited_manifest_reads_as_before(tiny_dataset):
    sample = SyntheticDataset(tiny_dataset[0], "train")[0]
    np.testing.assert_allclose(sample.gt_trajectory[0, :2], [1.5960373, 0.0], atol=1e-6)


def test_a_missing_recorded_vae_is_named(run, tmp_path, monkeypatch):
    config = compose_config([*FLOW, f"world_model.vae_path={tmp_path / 'gone'}"])
    build_small_vae(config.vae, 1).save_pretrained(tmp_path / "gone", safe_serialization=True)
    weights = save_checkpoint(tmp_path / "model", build_planner(config.model, config.data.num_future), config,
                              written={"world_weights": world_weights_path(run.path)})
    shutil.copy(world_weights_path(run.path), world_weights_path(weights))
    shutil.rmtree(tmp_path / "gone")
    with pytest.raises(UserError, match=f"model.json: its run read the VAE .* {tmp_path / 'gone'}, which does not "
                                        "exist any more"):
        world_health_of_checkpoint(weights, run.root, limit=2, progress=False)


def test_a_nuscenes_cache_manifest_that_contradicts_a_scenes_frames_is_refused(tmp_path):
    from dynflowdrive.data.nuscenes.cache import check_frames

    folder = tmp_path / "cache" / "train" / "scene-0001"
    frames = {"offsets": np.zeros((3, 6, 2)), "gt_trajectory": np.zeros((3, 6, 3)), "agent_boxes": np.zeros((3, 8, 5)),
              "route": np.zeros((3, 10, 2)), "drivable_area": np.zeros((3, 100, 100))}
    settings = {"num_future": 6, "max_agents": 8, "route_points": 10, "drivable_cells": 100}
    manifest = {"settings": settings, "scenes": {"scene-0001": {"samples": 3}}}
    check_frames(folder, frames, manifest)  # as prepared
    for field, edited in (("num_future", {**manifest, "settings": {**settings, "num_future": 8}}),
                          ("samples", {**manifest, "scenes": {"scene-0001": {"samples": 4}}})):
        with pytest.raises(DatasetError, match=f"cache/manifest.json: .*{field} is .*, .*scene-0001/frames.npz holds"):
            check_frames(folder, frames, edited)
