"""The closed-loop reference rows (``dynflowdrive closed-loop``): paired differences against vanilla over seeds,
the computed verdict, and a suite run that drives the scripted rows, names the rows it cannot drive and resumes."""

from __future__ import annotations

import json

import pytest

from dynflowdrive.cli import main
from dynflowdrive.config import Config
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.errors import UserError
from dynflowdrive.experiments import closed_loop
from dynflowdrive.experiments.closed_loop import COLUMNS, closed_loop_suite, tabulate, verdict


def summary(score: float, collisions_per_km: float) -> dict:
    """A drive summary with the fields the table reads."""
    record = {key: 0.0 for key, *_ in COLUMNS}
    record.update(driving_score=score, route_completion=score, at_fault_collisions_per_km=collisions_per_km,
                  episodes=20, km=4.0, at_fault_collisions={"vehicle": 1, "pedestrian": 0, "parked": 2},
                  wall_seconds=60.0, simulated_seconds_per_wall_second=5.0)
    return record


def test_paired_differences_over_seeds_and_the_verdict_they_give():
    driven = {"log": {"vanilla/seed0": summary(50, 4.0), "vanilla/seed1": summary(60, 3.0),
                      "vanilla/seed2": summary(70, 2.0), "dfd_recommended/seed0": summary(55, 4.5),
                      "dfd_recommended/seed1": summary(66, 2.0), "dfd_recommended/seed2": summary(76, 2.5)},
              "reactive": {"expert": summary(99, 0.0)}}
    table = tabulate(driven, seeds=3)
    row = table["log"]["dfd_recommended"]
    assert row["driving_score"]["mean"] == pytest.approx(197 / 3)
    assert row["at_fault_collisions"] == {"vehicle": 3, "pedestrian": 0, "parked": 6} and row["km"] == 12.0
    paired = row["paired_vs_vanilla"]["driving_score"]
    # differences 5, 6, 6: mean 17/3, std 1/sqrt(3); t(0.975, 2) = 4.3027 -> half width 4.3027 / 3
    assert paired["mean"] == pytest.approx(17 / 3) and paired["seeds"] == [0, 1, 2]
    assert paired["ci95"] == pytest.approx([17 / 3 - 4.302653 / 3, 17 / 3 + 4.302653 / 3], abs=1e-5)
    collisions = row["paired_vs_vanilla"]["at_fault_collisions_per_km"]  # +0.5, -1.0, +0.5
    assert collisions["mean"] == pytest.approx(0.0) and collisions["ci95"][0] < 0 < collisions["ci95"][1]
    assert "paired_vs_vanilla" not in table["log"]["vanilla"] and table["reactive"]["expert"]["seeds"] == []
    assert verdict(table) == ["- log traffic, DynFlowDrive, recommended reading: DS better than vanilla (+5.67, "
                              "interval excludes 0); RC % better than vanilla (+5.67, interval excludes 0); at-fault "
                              "coll./km indistinguishable; off-road ep. indistinguishable."]


def test_episodes_pair_by_seed_and_scene_and_a_row_that_drove_as_vanilla_is_named_so():
    def with_episodes(score: float, scores: dict[str, float]) -> dict:
        return {**summary(score, 1.0), "episode_scores": scores}

    driven = {"log": {"vanilla/seed0": with_episodes(50, {"a": 40.0, "b": 60.0}),
                      "vanilla/seed1": with_episodes(60, {"a": 70.0, "b": 50.0}),
                      "dynflowdrive/seed0": with_episodes(55, {"a": 50.0, "b": 60.0}),
                      "dynflowdrive/seed1": with_episodes(60, {"a": 70.0, "b": 50.0, "c": 1.0}),
                      "dfd_recommended/seed0": with_episodes(50, {"a": 40.0, "b": 60.0}),
                      "dfd_recommended/seed1": with_episodes(60, {"a": 70.0, "b": 50.0})},
              "reactive": {}}
    table = tabulate(driven, seeds=2)
    by_episode = table["log"]["dynflowdrive"]["paired_vs_vanilla"]["driving_score_by_episode"]
    assert by_episode["pairs"] == 4 and by_episode["mean"] == pytest.approx(2.5)  # 10, 0, 0, 0; scene c unpaired
    assert verdict(table)[0] == "- log traffic, DynFlowDrive, recommended reading: the same episodes as vanilla on " \
                                "every seed."


def test_the_suite_drives_the_scripted_rows_names_the_missing_ones_and_resumes(tiny_dataset, tmp_path, monkeypatch):
    root, _ = tiny_dataset
    dataset = SyntheticDataset(root, "val", Config().data)
    out, results = tmp_path / "episodes", tmp_path / "results"
    path = closed_loop_suite(dataset, Config(), tmp_path / "no_runs", None, out, results, seeds=2, seconds=3.0,
                             videos=1, progress=False)
    table = json.loads((results / "closed_loop.json").read_text())
    assert set(table["rows"]["log"]) == set(table["rows"]["reactive"]) == {"expert", "constant_velocity"}
    assert "log: vanilla/seed1" in table["missing"] and "reactive: ego_mlp" in table["missing"]
    expert = json.loads((out / "reactive" / "expert" / "summary.json").read_text())
    assert table["rows"]["reactive"]["expert"]["driving_score"]["mean"] == pytest.approx(expert["driving_score"])
    assert (results / "closed_loop" / "expert-scene_00000.gif").is_file()  # a video row, reactive traffic
    assert not (out / "log" / "expert" / "videos").exists()
    text = path.read_text()
    assert "| Expert (logged future, LQR-tracked) |" in text and "Not yet driven" in text

    def refuse(*args, **kwargs):
        raise AssertionError("a finished row was driven again")

    monkeypatch.setattr(closed_loop, "drive", refuse)
    closed_loop_suite(dataset, Config(), tmp_path / "no_runs", None, out, results, seeds=2, seconds=3.0,
                      videos=1, progress=False)
    assert json.loads((results / "closed_loop.json").read_text())["rows"] == table["rows"]
    with pytest.raises(UserError, match="summary.json: driven with .*'seconds': 3.0"):
        closed_loop_suite(dataset, Config(), tmp_path / "no_runs", None, out, results, seeds=2, seconds=2.0,
                          videos=1, progress=False)  # other episodes than the finished folders hold


def test_closed_loop_refuses_a_missing_runs_folder_in_one_line(tiny_dataset, tmp_path, capsys):
    root, _ = tiny_dataset
    assert main(["closed-loop", "--data", str(root), "--runs", str(tmp_path / "nowhere"),
                 "--out", str(tmp_path / "o"), "--results", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--runs" in err and "nowhere" in err
