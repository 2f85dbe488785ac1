"""Every reader of a run's files against a run whose bound files were tampered with (train/bound_files.py).

The suite of this module: `dynflowdrive ablate --suite recommended --scale main --seeds 1` of tiny runs (the
sizes of tests/test_visualize.py, 6 steps) of two of its rows, run once in folder ``home``, which is the working
directory of every command: vanilla and the main job's flow row (dfd_recommended), both on the k-means anchors
``anchors.safetensors``, the flow row on the VAE ``runs/vae_main``, as the configs name them (relative to
``home``). Folder ``elsewhere`` holds another VAE and other anchors at the same relative paths, as another
project would.

Each case tampers with one file the flow run's sidecar binds, and puts it back afterwards:
- ``vae``: the VAE's weights replaced by another VAE's of the same architecture;
- ``world_weights``: ``last.world.safetensors`` replaced by another run's of the same config (the same tensors,
  other values);
- ``anchors``: the anchors file rewritten with other anchors of the same shape and record;
- ``config``: the run's ``config.yaml`` edited (train.max_steps 6 -> 8, a change a resume would take).

Every subcommand of ``cli.build_parser`` and the NavSim agent is here or said why not. These read a checkpoint or a
run's files: evaluate, drive, visualize, world-health, closed-loop (the seed runs of --runs), train --resume, ablate
(a suite's finished runs; --tables-only) and main (its finished rows, --runs), and the NavSim agent's AgentCore.
These read none: generate, inspect, anchors, pretrain-vae, train-ego-mlp and export-nuscenes read a dataset,
prepare-nuscenes raw nuScenes; train without --resume starts a new run from a config, where --config RUN/config.yaml
is the user's own file, edited or not (editing it is how a variant is trained), and a trunk donor
(model.trunk) is read for its planner weights, which its sidecar's SHA-256 checks, none of the files here.

A reader refuses a tampered file that it reads: exit 2, one line on stderr naming the file and the sidecar that
binds it, and nothing written. A file it does not read changes nothing: with every such file tampered at once
its output is the untampered run's. What each reads is :data:`READS`.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from dynflowdrive.cli import main
from dynflowdrive.config import ConfigError, WorldConfig
from dynflowdrive.data.synthetic.generate import generate_dataset
from dynflowdrive.errors import CheckpointError
from dynflowdrive.evaluation.navsim_agent import AgentCore
from dynflowdrive.experiments import runs
from dynflowdrive.experiments.main_job import FLOW_ROW, MAIN_SCALE
from dynflowdrive.io.files import read_safetensors, write_safetensors
from dynflowdrive.io.outputs import MARKER
from dynflowdrive.model.anchors import load_anchors, save_anchors
from dynflowdrive.model.planner import build_planner
from dynflowdrive.model.world_features import build_small_vae
from dynflowdrive.train.pretrain_vae import METRICS_NAME
from tests.test_visualize import TINY

pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.filterwarnings("ignore:You defined a `validation_step` but have no `val_dataloader`")]

WORLD = dataclasses.replace(WorldConfig(), train_scenes=1, val_scenes=1, test_scenes=1, scene_seconds=4.0, workers=1)
# the run's words: the tiny sizes, k-means anchors, the world above (so that `main` takes it as its own), NavSim's
# 8 poses and allow_untrained (the NavSim agent's real-data checks then reach the VAE and the anchors)
WORDS = [*[w for w in TINY if not w.startswith("world_model.vae_path")], "train.max_steps=6", "model.num_modes=4",
         "model.anchors=kmeans", "model.anchors_path=anchors.safetensors", "data.num_future=8",
         "allow_untrained=true", "world.train_scenes=1", "world.val_scenes=1", "world.test_scenes=1",
         "world.scene_seconds=4.0", "world.workers=1"]
KINDS = ("vae", "world_weights", "anchors", "config")
# what each reader reads of the bound files; the planner holds its anchors, so inference reads none of them
READS = {
    "evaluate": (),  # the planner's weights and its sidecar's config only
    "drive": (),
    "closed-loop": (),  # each seed run's planner, as drive
    "visualize": ("vae", "world_weights"),  # the flow figures rebuild the world model
    "world-health": ("vae", "world_weights"),
    "train --resume": ("vae", "anchors", "config"),  # the run's config.yaml and the files it names; the world
    # weights come from the resume state and are written anew at the next checkpoint
    "ablate": ("vae", "anchors"),  # a finished run is reused when its config names its files; its world-health
    # figures are read from its folder
    "main": ("vae", "anchors", "world_weights"),  # as ablate, and its pictures and health figures read the world
    "agent": ("vae", "anchors"),  # training builds the planner and its world model from the run's files
}


@pytest.fixture(scope="module")
def suite(one_thread, tmp_path_factory):
    home, elsewhere = tmp_path_factory.mktemp("home").resolve(), tmp_path_factory.mktemp("elsewhere").resolve()
    world = home / "world"
    generate_dataset(world, WORLD, seed=0, progress=False)
    words = [*WORDS, f"data.path={world}"]
    config = runs.run_config(FLOW_ROW, MAIN_SCALE, 0, extra=(*runs.data_rig(world), *words))
    shape = (3, config.model.num_modes, config.data.num_future, 3)
    for folder, seed, source in ((home, 1, "synthetic"), (elsewhere, 2, "navsim")):
        build_small_vae(config.vae, seed).save_pretrained(folder / config.world_model.vae_path,
                                                          safe_serialization=True)
        save_anchors(folder / "anchors.safetensors", np.random.default_rng(seed).normal(size=shape),
                     {"format": "dynflowdrive-anchors-v1", "source": source, "data": str(world)})
    (home / config.world_model.vae_path / METRICS_NAME).write_text(json.dumps({"data": str(world)}))  # pretrain-vae's
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(home)
        patch.setattr(runs, "HEALTH_SAMPLES", 4)  # the suite's world-health figures, on few samples
        patch.setattr(runs, "HEALTH_RENDERED", 0)
        assert main(["ablate", "--suite", "recommended", "--seeds", "1", "--scale", MAIN_SCALE, "--no-pdm",
                     "--only", "vanilla", "--only", FLOW_ROW, "--data", str(world), "--out", str(home / "suite"),
                     "--quiet", *words]) == 0
    folder = home / "suite" / "runs"
    return SimpleNamespace(home=home, elsewhere=elsewhere, world=world, words=words, vae=home / "runs" / "vae_main",
                           anchors=home / "anchors.safetensors", flow=folder / FLOW_ROW / "seed0",
                           vanilla=folder / "vanilla" / "seed0")


def checkpoint(run: Path) -> Path:
    return run / "checkpoints" / "last.safetensors"


# --- the tamperings ----------------------------------------------------------------------------------------

def tamper(kind: str, suite, run: Path) -> Path:
    """Tamper with the file of ``kind`` that ``run`` binds; returns the path a refusal names."""
    if kind == "vae":
        name = "diffusion_pytorch_model.safetensors"
        shutil.copy(suite.elsewhere / "runs" / "vae_main" / name, suite.vae / name)
        return suite.vae
    if kind == "world_weights":
        path = run / "checkpoints" / "last.world.safetensors"
        state, metadata = read_safetensors(path)
        write_safetensors(path, {name: tensor + 0.01 for name, tensor in state.items()}, metadata)
        return path
    if kind == "anchors":
        anchors, metadata = load_anchors(suite.anchors)
        save_anchors(suite.anchors, anchors + 0.5, metadata)
        return suite.anchors
    path = run / "config.yaml"
    text = path.read_text()
    assert text.count("max_steps: 6\n") == 1
    path.write_text(text.replace("max_steps: 6\n", "max_steps: 8\n"))
    return path


@contextmanager
def tampered(kinds, suite, run: Path):
    """The files of ``kinds`` tampered with for the block (yields kind -> the path a refusal names), then put
    back byte for byte."""
    files = [suite.vae / "diffusion_pytorch_model.safetensors", suite.anchors,
             run / "checkpoints" / "last.world.safetensors", run / "config.yaml"]
    kept = {path: path.read_bytes() for path in files}
    try:
        yield {kind: tamper(kind, suite, run) for kind in kinds}
    finally:
        for path, data in kept.items():
            path.write_bytes(data)


def snapshot(paths) -> dict:
    """Every byte under ``paths`` (files and folders; an absent path holds nothing)."""
    found = {}
    for path in paths:
        files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file()) if path.exists() \
            else []
        found.update({str(p): p.read_bytes() for p in files})
    return found


def without(value, words: tuple[str, ...]):
    """``value`` without the dictionary keys that hold one of ``words`` (wall times), at any depth."""
    if isinstance(value, dict):
        return {k: without(v, words) for k, v in value.items() if not any(w in k for w in words)}
    if isinstance(value, list):
        return [without(v, words) for v in value]
    return value


def table_lines(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if line.startswith("|")]


# --- the commands ----------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Command:
    """A reader run in folder ``out`` (fresh) on the flow run ``run``: its argv, what a refusal must leave as it
    was, and what of its output the untampered run's is compared with."""

    argv: Callable[[SimpleNamespace, Path, Path], list[str]]
    written: Callable[[SimpleNamespace, Path, Path], list[Path]]
    result: Callable[[SimpleNamespace, Path, Path], object]
    copies_run: bool = False  # works on its own copy of the flow run (it writes into the run)


def _data(s) -> list[str]:
    return ["--data", str(s.world), "--quiet"]


COMMANDS = {
    "evaluate": Command(
        lambda s, out, run: ["evaluate", "--checkpoint", str(checkpoint(run)), "--no-pdm", "--out",
                             str(out / "metrics.json"), *_data(s)],
        lambda s, out, run: [out / "metrics.json"],
        lambda s, out, run: json.loads((out / "metrics.json").read_text())),
    "drive": Command(
        lambda s, out, run: ["drive", "--checkpoint", str(checkpoint(run)), "--seconds", "1", "--out",
                             str(out / "drive"), *_data(s)],
        lambda s, out, run: [out / "drive"],
        lambda s, out, run: [without(json.loads(p.read_text()), ("wall",)) for p in
                             [out / "drive" / "summary.json", *sorted((out / "drive" / "scenes").iterdir())]]),
    "closed-loop": Command(
        lambda s, out, run: ["closed-loop", "--runs", str(run.parent.parent), "--seeds", "1", "--seconds", "1",
                             "--videos", "0", "--out", str(out / "episodes"), *_data(s), *s.words],
        lambda s, out, run: [out / "episodes"],
        lambda s, out, run: without(json.loads((out / "episodes" / "closed_loop.json").read_text())["rows"],
                                    ("wall",))),
    "visualize": Command(
        lambda s, out, run: ["visualize", "--checkpoint", str(checkpoint(run)), "--samples", "1", "--out",
                             str(out / "pictures"), *_data(s)],
        lambda s, out, run: [out / "pictures"],
        lambda s, out, run: {p.name: p.read_bytes() for p in sorted((out / "pictures").iterdir())
                             if p.name != MARKER}),
    "world-health": Command(
        lambda s, out, run: ["world-health", "--checkpoint", str(checkpoint(run)), "--limit", "4", "--out",
                             str(out / "health.json"), *_data(s)],
        lambda s, out, run: [out / "health.json"],
        lambda s, out, run: json.loads((out / "health.json").read_text())),
    "train --resume": Command(
        lambda s, out, run: ["train", "--resume", "--out", str(run), "--quiet", "train.max_steps=7"],  # a step on
        lambda s, out, run: [run],
        lambda s, out, run: {name: load_file(str(run / "checkpoints" / name)) for name in
                             ("last.safetensors", "last.world.safetensors")},
        copies_run=True),
    "ablate": Command(
        lambda s, out, run: ["ablate", "--suite", "recommended", "--seeds", "1", "--scale", MAIN_SCALE,
                             "--tables-only", "--no-pdm", "--out", str(s.home / "suite"), *_data(s), *s.words],
        lambda s, out, run: [s.home / "suite"],
        lambda s, out, run: table_lines(s.home / "suite" / "tables_recommended.md")),
    "main": Command(
        lambda s, out, run: ["main", "--runs", str(run.parent.parent), "--no-pdm", "--out", str(out / "main"),
                             "--quiet", *s.words],
        lambda s, out, run: [out / "main"],
        lambda s, out, run: without(json.loads((out / "main" / "main.json").read_text()), ("seconds",))),
}


def run_command(name: str, suite, out: Path, run: Path, capsys) -> tuple[int, str]:
    out.mkdir(parents=True)
    capsys.readouterr()
    code = main(COMMANDS[name].argv(suite, out, run))
    return code, capsys.readouterr().err.strip()


def assert_same(found, expected) -> None:
    """Equal outputs; tensors bit for bit."""
    if isinstance(expected, torch.Tensor):
        assert found.equal(expected)
    elif isinstance(expected, dict):
        assert found.keys() == expected.keys()
        for key in expected:
            assert_same(found[key], expected[key])
    else:
        assert found == expected


@pytest.mark.parametrize("name", list(COMMANDS))
def test_a_reader_refuses_every_tampered_file_it_reads_and_is_unchanged_by_the_others(name, suite, tmp_path, capsys,
                                                                                    monkeypatch):
    command = COMMANDS[name]
    monkeypatch.chdir(suite.home)

    def the_run(case: str) -> Path:  # the flow run a case reads: the suite's, or a copy of it
        if not command.copies_run:
            return suite.flow
        return Path(shutil.copytree(suite.flow, tmp_path / case / "run"))

    run = the_run("untampered")
    code, err = run_command(name, suite, tmp_path / "untampered" / "out", run, capsys)
    assert code == 0, err
    expected = command.result(suite, tmp_path / "untampered" / "out", run)
    for kind in READS[name]:
        run, out = the_run(kind), tmp_path / kind / "out"
        # the anchors are vanilla's too: ablate and main refuse them at vanilla, the first row they read
        sidecar = (suite.vanilla if kind == "anchors" and name in ("ablate", "main") else run) / "checkpoints" / \
            "last.json"
        with tampered([kind], suite, run) as named:
            before = snapshot(command.written(suite, out, run))
            code, err = run_command(name, suite, out, run, capsys)
            assert code == 2, f"{kind}: {err}"
            assert err.count("\n") == 0 and str(named[kind]) in err and str(sidecar) in err, f"{kind}: {err}"
            assert snapshot(command.written(suite, out, run)) == before and not any(out.iterdir()), \
                f"{kind}: something was written"
    unread = tuple(kind for kind in KINDS if kind not in READS[name])
    run = the_run("unread")
    with tampered(unread, suite, run):
        code, err = run_command(name, suite, tmp_path / "unread" / "out", run, capsys)
        assert code == 0, err
        assert_same(command.result(suite, tmp_path / "unread" / "out", run), expected)


# --- the NavSim agent ----------------------------------------------------------------------------------------

def agent_state(run: Path) -> dict[str, torch.Tensor]:
    """The state of the agent that trains on from the run's checkpoint (its planner, world model and VAE)."""
    torch.manual_seed(0)
    agent = AgentCore(checkpoint_path=str(checkpoint(run)), training=True)
    agent.initialize()
    return {k: v.clone() for k, v in agent.state_dict().items()}


def test_the_navsim_agent_refuses_every_tampered_file_it_reads_and_is_unchanged_by_the_others(suite, monkeypatch):
    monkeypatch.chdir(suite.home)
    expected = agent_state(suite.flow)
    for kind in READS["agent"]:
        with tampered([kind], suite, suite.flow) as named, pytest.raises(CheckpointError) as caught:
            AgentCore(checkpoint_path=str(checkpoint(suite.flow)), training=True)
        message = str(caught.value)
        assert "\n" not in message and str(named[kind]) in message and \
            str(suite.flow / "checkpoints" / "last.json") in message, message
    with tampered([kind for kind in KINDS if kind not in READS["agent"]], suite, suite.flow):
        found = agent_state(suite.flow)
    assert found.keys() == expected.keys() and all(found[k].equal(expected[k]) for k in expected)


def test_the_navsim_agent_reads_the_runs_vae_and_anchors_from_any_directory(suite, monkeypatch):
    monkeypatch.chdir(suite.elsewhere)  # another VAE and other (NavSim) anchors at the config's relative paths
    agent = AgentCore(checkpoint_path=str(checkpoint(suite.flow)), training=True)
    assert agent.config.world_model.vae_path == str(suite.vae) and agent.config.model.anchors_path == str(suite.anchors)
    vae = load_file(str(suite.vae / "diffusion_pytorch_model.safetensors"))
    state = agent.module.world_features.vae.state_dict()
    assert all(state[name].equal(tensor) for name, tensor in vae.items())
    config = agent.config
    for folder, same in ((suite.home, True), (suite.elsewhere, False)):  # the anchors of home, never of here
        planner = build_planner(dataclasses.replace(config.model, anchors_path=str(folder / "anchors.safetensors")),
                                config.data.num_future)
        assert agent.planner.decoder.anchor_units.equal(planner.decoder.anchor_units) == same
    # on real data the run's own files are checked: its anchors and VAE are the synthetic world's
    with pytest.raises(ConfigError, match=f"model.anchors_path {suite.anchors}: k-means anchors of the synthetic"):
        AgentCore(checkpoint_path=str(checkpoint(suite.flow)), real_data=True)
    with pytest.raises(ConfigError, match=f"world_model.vae_path {suite.vae}: a VAE that `dynflowdrive pretrain-vae`"):
        AgentCore(checkpoint_path=str(checkpoint(suite.flow)), training=True, real_data=True)


# --- the run's config.yaml -------------------------------------------------------------------------------------

def test_a_config_yaml_the_run_wrote_resumes_and_an_edited_one_is_refused(suite, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(suite.home)
    run = Path(shutil.copytree(suite.flow, tmp_path / "run"))
    path, sidecar = run / "config.yaml", run / "checkpoints" / "last.json"
    bound = sidecar.read_bytes()  # binds the config.yaml of 6 steps
    assert main(["train", "--resume", "--out", str(run), "--quiet", "train.max_steps=7"]) == 0
    assert "max_steps: 7\n" in path.read_text()  # written anew by the resume of a section.key word
    sidecar.write_bytes(bound)  # as if interrupted once config.yaml was written, before the next checkpoint
    assert main(["train", "--resume", "--out", str(run), "--quiet"]) == 0, capsys.readouterr().err  # run.json has it
    edited = path.read_text().replace("max_steps: 7\n", "max_steps: 9\n")
    path.write_text(edited)
    capsys.readouterr()
    assert main(["train", "--resume", "--out", str(run), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {path}: is not the resolved config that {sidecar} records (SHA-256 ") and \
        "it was edited after the run wrote it" in err and "\n" not in err, err
    sidecar.unlink()
    assert main(["train", "--resume", "--out", str(run), "--quiet"]) == 2
    assert f"{path}: is not the resolved config that {run / 'run.json'} records" in capsys.readouterr().err
    # told otherwise, a resume does not read the run's config.yaml: --config, as documented, here 2 more steps
    (tmp_path / "longer.yaml").write_text(edited)
    assert main(["train", "--resume", "--out", str(run), "--config", str(tmp_path / "longer.yaml"), "--data",
                 str(suite.world), "--quiet"]) == 0, capsys.readouterr().err
    assert json.loads(sidecar.read_text())["step"] == 9
