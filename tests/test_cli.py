"""The console command: help lists the subcommands, bad input gives one line and exit status 2."""

from __future__ import annotations

import subprocess
import sys

from dynflowdrive.cli import main


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "dynflowdrive.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for command in ("generate", "inspect", "train", "evaluate", "anchors", "pretrain-vae", "train-ego-mlp"):
        assert command in out.stdout


def test_bad_config_is_one_line_and_status_2(tmp_path, capsys):
    config = tmp_path / "bad.yaml"
    config.write_text("world:\n  trian_scenes: 3\n")
    assert main(["generate", "--config", str(config), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "bad.yaml: unknown key world.trian_scenes" in err
    assert not (tmp_path / "d").exists()


def test_inspect_missing_data_is_one_line(tmp_path, capsys):
    assert main(["inspect", "--data", str(tmp_path / "missing")]) == 2
    assert "missing: dataset folder does not exist" in capsys.readouterr().err


def test_generate_then_cached_then_inspect(tmp_path, capsys):
    args = ["generate", "--out", str(tmp_path / "d"), "--train-scenes", "1", "--val-scenes", "1", "--quiet",
            "--workers", "1", "--config", str(_short_config(tmp_path))]
    assert main(args) == 0
    assert f"wrote {tmp_path / 'd'}" in capsys.readouterr().out
    assert main(args) == 0
    assert "already holds this dataset" in capsys.readouterr().out
    assert main(["inspect", "--data", str(tmp_path / "d")]) == 0
    out = capsys.readouterr().out
    assert "[train] 1 scenes, 8 key frames" in out and (tmp_path / "d" / "inspect.png").stat().st_size > 10_000


def _short_config(tmp_path):
    path = tmp_path / "short.yaml"
    path.write_text("world:\n  scene_seconds: 4.0\n")
    return path


def test_reference_rows_and_ego_mlp_through_the_cli(tiny_dataset, tmp_path, capsys):
    import json

    root, _ = tiny_dataset
    out = tmp_path / "expert.json"
    assert main(["evaluate", "--planner", "expert", "--data", str(root), "--out", str(out), "--quiet"]) == 0
    metrics = json.loads(out.read_text())
    vad = metrics["open_loop"]["vad"]
    assert vad["l2_avg"] == 0.0 and vad["collision_avg"] == 0.0 and vad["samples"] == metrics["samples"] > 0
    assert metrics["planner"] == "expert" and metrics["data"]["split"] == "val"
    assert set(metrics["open_loop"]) == {"vad", "stp3", "polygon"}
    out_cv = tmp_path / "cv.json"
    assert main(["evaluate", "--planner", "constant_velocity", "--data", str(root), "--out", str(out_cv),
                 "--quiet"]) == 0
    assert json.loads(out_cv.read_text())["open_loop"]["vad"]["l2_avg"] > 0.0
    assert main(["evaluate", "--planner", "ego_mlp", "--data", str(root)]) == 2
    assert "--planner ego_mlp needs --checkpoint" in capsys.readouterr().err
    assert main(["train-ego-mlp", "--data", str(root), "--out", str(tmp_path / "ego"), "--steps", "50"]) == 0
    weights = tmp_path / "ego" / "ego_mlp.safetensors"
    assert main(["evaluate", "--planner", "ego_mlp", "--checkpoint", str(weights), "--data", str(root),
                 "--out", str(tmp_path / "ego.json"), "--quiet"]) == 0
    assert json.loads((tmp_path / "ego.json").read_text())["planner"] == "ego_mlp"


def test_evaluate_scores_with_the_configs_velocity_regulariser_and_records_it(tiny_dataset, tmp_path):
    import json

    root, _ = tiny_dataset
    recorded = {}
    for kind in ("jerk", "navsim"):
        config, out = tmp_path / f"{kind}.yaml", tmp_path / f"{kind}.json"
        config.write_text(f"pdm:\n  velocity_regulariser: {kind}\n")
        assert main(["evaluate", "--planner", "constant_velocity", "--data", str(root), "--config", str(config),
                     "--out", str(out), "--quiet"]) == 0
        recorded[kind] = json.loads(out.read_text())["closed_loop"]
    assert {kind: value["velocity_regulariser"] for kind, value in recorded.items()} == {"jerk": "jerk",
                                                                                        "navsim": "navsim"}
    assert recorded["jerk"]["scenes"] == recorded["navsim"]["scenes"] > 0
