"""Configs and their errors through the command line: a key written twice in any YAML the package reads, the
override word an error comes from, a foreign ``configs/`` folder, the command a table records, and the
one-line refusals of a machine without a GPU, a folder given as a file, a path that cannot be written.

Every refusal is exit status 2 and one line on stderr, without a traceback.
"""

from __future__ import annotations

import logging
import shlex
from pathlib import Path

import pytest
import torch
import yaml

from dynflowdrive.cli import main
from dynflowdrive.compose import CONFIG_DIR, compose, compose_config
from dynflowdrive.config import ConfigError, UniqueKeyLoader, config_from_dict, read_yaml
from dynflowdrive.data.synthetic.generate import generate_dataset
from dynflowdrive.experiments import suites
from tests.test_compose import REFERENCE, digest
from tests.test_reliability import TINY, WORLD

pytestmark = [pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.usefixtures("one_thread")]

RUN = [*TINY, "train.max_steps=1", "train.batch_size=4"]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("config_errors") / "world"
    generate_dataset(root, WORLD, seed=0, progress=False)
    return root


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    return err[len("error: "):]


# --------------------------------------------------------------------------------------------------
# A key written twice


TWICE = [
    ("train:\n  batch_size: 4\ntrain:\n  lr: 0.5\n", "train", 3, 1),  # a section twice: YAML kept only lr
    ("train:\n  batch_size: 4\n  lr: 0.1\n  batch_size: 16\n", "train.batch_size", 4, 2),
    ("world:\n  cameras: front\nmodel:\n  width: 32\n  heads: 2\n  width: 64\n", "model.width", 6, 4),
    ("world_model:\n  grid: [4, 7]\n  grid: [4, 7]\n", "world_model.grid", 3, 2),  # even with the same value
]


@pytest.mark.parametrize(("text", "key", "line", "first"), TWICE)
def test_a_key_written_twice_in_ones_file_is_one_line_naming_both_lines(tmp_path, capsys, text, key, line, first):
    mine = tmp_path / "mine.yaml"
    mine.write_text(text)
    expected = f"{mine}:{line}: {key} is written twice, first at {mine}:{first}; YAML would keep only the last"
    with pytest.raises(ConfigError) as error:
        compose(config_file=mine)
    assert str(error.value).startswith(expected)
    assert main(["train", "--config", str(mine), "--out", str(tmp_path / "run"), "--quiet"]) == 2
    assert one_line_error(capsys).startswith(expected)
    assert not (tmp_path / "run").exists()


def test_a_runs_config_yaml_with_a_key_written_twice_is_refused_by_resume(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("# The resolved config of this run.\nseed: 0\ntrain:\n  lr: 0.1\nseed: 3\n")
    assert main(["train", "--resume", "--out", str(run), "--quiet"]) == 2  # it reads run/config.yaml
    assert one_line_error(capsys).startswith(f"{run / 'config.yaml'}:5: seed is written twice, first at "
                                             f"{run / 'config.yaml'}:2")


def test_a_group_file_with_a_key_written_twice_is_refused_through_hydra_naming_both_lines(tmp_path, capsys):
    from omegaconf import OmegaConf

    folder = tmp_path / "groups"
    (folder / "world_model").mkdir(parents=True)
    wide = folder / "world_model" / "wide.yaml"
    wide.write_text("kind: flow\nfeatures: grid\nwidth: 96\nheads: 4\nwidth: 32\n")
    with pytest.raises(yaml.YAMLError, match="found duplicate key width"):  # Hydra's loader refuses it too
        OmegaConf.load(wide)
    with pytest.raises(ConfigError) as error:
        compose(["world_model=wide"], config_dirs=(folder,))
    assert str(error.value).startswith(f"{wide.resolve()}:5: width is written twice, first at {wide.resolve()}:3")
    assert main(["train", "world_model=wide", "--config-dir", str(folder), "--out", str(tmp_path / "run")]) == 2
    assert "width is written twice" in one_line_error(capsys)


def test_the_package_reads_every_yaml_refusing_keys_written_twice(tmp_path):
    shipped = sorted(CONFIG_DIR.rglob("*.yaml"))
    assert len(shipped) > 60  # every group file, config.yaml and suites.yaml
    for path in shipped:  # none holds a key twice
        yaml.load(path.read_text(), Loader=UniqueKeyLoader)
    table = tmp_path / "suites.yaml"
    table.write_text((CONFIG_DIR / "suites.yaml").read_text() + "tables:\n  main: {}\n")
    with pytest.raises(ConfigError, match=rf"^{table}:\d+: tables is written twice, first at {table}:\d+"):
        suites.read_suites(table)
    with pytest.raises(ConfigError, match=r"^override train=\{lr: 1, lr: 2\}: the value writes lr twice"):
        compose(["train={lr: 1, lr: 2}"])


# --------------------------------------------------------------------------------------------------
# The word an error comes from


def test_an_error_in_a_command_line_value_names_the_override_not_the_file(tmp_path, capsys):
    mine = tmp_path / "world.yaml"
    mine.write_text("world:\n  cameras: front\n")
    assert main(["train", "--config", str(mine), "train.lr=abc", "--out", str(tmp_path / "run")]) == 2
    assert one_line_error(capsys) == "override train.lr=abc: train.lr must be a number, got 'abc'"
    mine.write_text("train:\n  lr: abc\n")  # the file's own value: the file is named
    assert main(["train", "--config", str(mine), "seed=2", "--out", str(tmp_path / "run")]) == 2
    assert one_line_error(capsys) == f"{mine}: train.lr must be a number, got 'abc'"
    assert main(["train", "scale=small", "train.batch_size=3", "train.devices=2", "--out", str(tmp_path / "run")]) == 2
    assert one_line_error(capsys).startswith("override train.devices=2: train.batch_size must be a multiple of")
    with pytest.raises(ConfigError, match=r"^override train.lr=\[1: YAML syntax error in the value at column 3"):
        compose(["train.lr=[1"])


# --------------------------------------------------------------------------------------------------
# A foreign configs/ folder in the working directory


@pytest.fixture()
def foreign(tmp_path, monkeypatch) -> Path:
    """A working directory whose configs/ holds files of the package's names with other values."""
    work = tmp_path / "work"
    for rel in ("config.yaml", "vanilla.yaml", "experiment/vanilla.yaml", "experiment/dfd_recommended.yaml",
                "scale/main.yaml", "scale/default.yaml", "world/synthetic.yaml"):
        (work / "configs" / rel).parent.mkdir(parents=True, exist_ok=True)
        (work / "configs" / rel).write_text("train:\n  lr: 9.0\nmodel:\n  width: 8\n")
    monkeypatch.chdir(work)
    return work


def test_a_foreign_configs_folder_changes_nothing_for_train_main_and_ablate(foreign, world, tmp_path, monkeypatch,
                                                                             capsys):
    from dynflowdrive.experiments.main_job import FLOW_ROW, MAIN_ROWS, MAIN_SCALE

    here = compose_config(["experiment=vanilla", "train.max_steps=3"])  # train's composition
    for key in ("vanilla", FLOW_ROW, "dynflowdrive"):  # ablate's rows at its default scale, the main job's at its own
        for scale in ("default", MAIN_SCALE):
            assert digest(suites.run_config(key, scale, 0)) == REFERENCE[f"{key}@{scale}"]
    assert {key for _, key in MAIN_ROWS} == {"vanilla", FLOW_ROW}
    argv = ["ablate", "--suite", "cost", "--seeds", "1", "--tables-only", "--no-pdm", "--data", str(world),
            "--out", "suite", "--quiet"]
    assert main(argv) == 0
    written = config_from_dict(read_yaml(foreign / "suite" / "tables_cost.config.yaml"))
    monkeypatch.chdir(tmp_path)  # a working directory without configs/
    assert written == compose_config() and here == compose_config(["experiment=vanilla", "train.max_steps=3"])
    assert here.train.lr == 1e-4 and here.model.width != 8


# --------------------------------------------------------------------------------------------------
# The command a table records


def test_a_suites_table_records_its_whole_command_and_the_resolved_config_beside_it(tmp_path, world, capsys,
                                                                                      monkeypatch):
    monkeypatch.chdir(tmp_path)
    mine = tmp_path / "my config.yaml"
    mine.write_text("pdm:\n  velocity_regulariser: navsim\n")
    argv = ["ablate", "--suite", "cost", "--seeds", "1", "--tables-only", "--no-pdm", "--data", str(world),
            "--config", str(mine), "--out", "suite", "train.lr=2e-4", "--quiet"]
    assert main(argv) == 0
    text = (tmp_path / "suite" / "tables_cost.md").read_text()
    line = next(line for line in text.splitlines() if line.startswith("Command: "))
    assert shlex.split(line.removeprefix("Command: ").strip("`")) == ["dynflowdrive", *argv]  # every word, quoted
    assert "'" + str(mine) + "'" in line
    written = (tmp_path / "suite" / "tables_cost.config.yaml").read_text()
    assert written.startswith(f"# The resolved config of `{shlex.join(['dynflowdrive', *argv])}`")
    config = config_from_dict(yaml.safe_load(written))
    assert config == compose_config(["train.lr=2e-4"], config_file=mine)
    assert (config.train.lr, config.pdm.velocity_regulariser) == (2e-4, "navsim")


def test_the_main_jobs_report_records_its_whole_command(tmp_path, monkeypatch):
    import dynflowdrive.experiments.main_job as main_job

    seen = {}

    def fake(*args, **kwargs):
        seen.update(kwargs)
        report = tmp_path / "report.md"
        report.write_text("| a |\n")
        return report

    monkeypatch.setattr(main_job, "main_job", fake)
    argv = ["main", "--out", str(tmp_path / "out"), "--no-pdm", "train.lr=2e-4", "--quiet"]
    assert main(argv) == 0
    assert seen["command"] == shlex.join(["dynflowdrive", *argv])


# --------------------------------------------------------------------------------------------------
# The machine, the paths, the output


def test_a_gpu_the_machine_lacks_is_one_line_before_any_work(world, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    args = ["train", "--data", str(world), "--out", str(out), "--quiet", *RUN]
    assert main([*args, "train.accelerator=gpu"]) == 2
    assert one_line_error(capsys).startswith("train.accelerator=gpu: torch sees no CUDA GPU on this machine")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert main([*args, "train.accelerator=gpu", "train.devices=2"]) == 2
    assert one_line_error(capsys).startswith("train.devices=2: this machine has 1 CUDA GPU(s)")
    assert not out.exists()


def test_train_quiet_prints_no_lightning_banner_or_tip(world, tmp_path, capfd, caplog):
    # Lightning prints through its logger (to stderr in a terminal; under pytest its records reach caplog)
    caplog.set_level(logging.INFO, logger="lightning.pytorch")
    assert main(["train", "--data", str(world), "--out", str(tmp_path / "run"), *RUN]) == 0
    assert "GPU available" in caplog.text and "Tip" in caplog.text  # without --quiet
    caplog.clear()
    assert main(["train", "--data", str(world), "--out", str(tmp_path / "run"), "--overwrite", "--quiet", *RUN]) == 0
    printed = capfd.readouterr()
    text = printed.out + printed.err + caplog.text
    assert "GPU available" not in text and "Tip" not in text and "litlogger" not in text
    assert text.strip().splitlines()[-1] == f"checkpoint: {tmp_path / 'run' / 'checkpoints' / 'last.safetensors'}"


def test_a_folder_as_config_and_an_unwritable_out_are_one_line_naming_the_path(world, tmp_path, capsys):
    assert main(["train", "--config", str(tmp_path), "--out", str(tmp_path / "run")]) == 2
    assert one_line_error(capsys) == f"{tmp_path}: is a folder; a YAML config file was expected"
    blocker = tmp_path / "a file"
    blocker.write_text("")
    for out in [blocker / "run", *([Path("/proc/x")] if Path("/proc/self").is_dir() else [])]:  # /proc: no new files
        assert main(["train", "--data", str(world), "--out", str(out), "--quiet", *RUN]) == 2
        err = one_line_error(capsys)
        assert err.startswith(f"--out {out}: ") and "Errno" not in err, err
        assert err.endswith("was expected"), err


def test_a_refused_pretrain_vae_leaves_no_out_folder(tmp_path, capsys):
    out = tmp_path / "vae"
    assert main(["pretrain-vae", "--data", str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "dataset folder does not exist" in one_line_error(capsys)
    assert not out.exists()


def test_export_nuscenes_refuses_a_world_without_the_six_cameras_up_front(world, tmp_path, capsys):
    out = tmp_path / "export"
    assert main(["export-nuscenes", "--data", str(world), "--out", str(out)]) == 2
    assert one_line_error(capsys) == (
        f"{world}: its world has 1 camera(s) (world.cameras=front); a nuScenes export needs the six of the nuScenes "
        "rig (CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT, CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT), which "
        "prepare-nuscenes reads: generate the world with world.cameras=nuscenes")
    assert not out.exists() and not list(tmp_path.glob(".export*"))


def test_help_states_whole_sentences(capsys):
    assert main(["--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "validates it and calls one library function." in text
