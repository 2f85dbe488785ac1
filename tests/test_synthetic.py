"""The synthetic world: reproducibility, the expert's safety, commands, GT, the on-disk format."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely

from dynflowdrive import numpy_dispatch
from dynflowdrive.config import DataConfig
from dynflowdrive.data.sample import GO_STRAIGHT, TURN_LEFT, TURN_RIGHT, collate
from dynflowdrive.data.synthetic import generate as synthetic
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.data.synthetic.generate import ego_boxes, generate_dataset
from dynflowdrive.errors import DatasetError
from dynflowdrive.geometry import planar as geo

from .conftest import TINY


def _file_checksums(manifest: dict) -> dict:
    return {name: record["sha256"] for name, record in manifest["files"].items()}


def test_same_seed_same_files_other_seed_other_files(tiny_dataset, tmp_path):
    _, first = tiny_dataset
    again = generate_dataset(tmp_path / "again", TINY, seed=0, progress=False)
    other = generate_dataset(tmp_path / "other", TINY, seed=1, progress=False)
    assert _file_checksums(again) == _file_checksums(first)
    assert set(_file_checksums(other)) == set(_file_checksums(first))
    differing = [n for n, c in _file_checksums(other).items() if c != _file_checksums(first)[n]]
    assert len(differing) == len(first["files"])  # every file changes with the seed


UNCAPPED_GENERATE = """
import json, sys
import numpy  # before the package: this process's NumPy dispatches to AVX-512 where the CPU has it
from dynflowdrive import numpy_dispatch
from dynflowdrive.data.synthetic.generate import generate_dataset
from tests.conftest import TINY
manifest = generate_dataset(sys.argv[1], TINY, seed=0, progress=False)
print(json.dumps({"uncapped": numpy_dispatch.uncapped(), "files": manifest["files"]}))
"""


def test_the_world_is_the_same_files_whatever_numpy_dispatches_to(tiny_dataset, tmp_path):
    # NumPy's AVX-512 float64 functions differ from the others in the last bits, which traffic amplifies into
    # other scenes: a process whose NumPy was imported uncapped generates through capped workers
    environ = {k: v for k, v in os.environ.items() if k != numpy_dispatch.VARIABLE}
    done = subprocess.run([sys.executable, "-c", UNCAPPED_GENERATE, str(tmp_path / "data")], env=environ,
                          cwd=Path(__file__).parents[1], capture_output=True, text=True, timeout=300, check=True)
    child = json.loads(done.stdout.splitlines()[-1])
    if not child["uncapped"]:
        pytest.skip("this CPU has no AVX-512: NumPy dispatches alike with and without the cap")
    assert _file_checksums(child) == _file_checksums(tiny_dataset[1])
    assert numpy_dispatch.capped_environment({numpy_dispatch.VARIABLE: "AVX2,AVX512F"})[numpy_dispatch.VARIABLE] == (
        "AVX2 AVX512F " + " ".join(numpy_dispatch.AVX512_TARGETS[1:]))


def _scenes(root):
    for split in ("train", "val"):
        for folder in sorted((root / split).iterdir()):
            with np.load(folder / "log.npz") as log:
                yield folder, {k: log[k] for k in log.files}, json.loads((folder / "map.json").read_text())


def test_expert_never_overlaps_anyone_and_stays_on_the_road(default_subset):
    checked = 0
    for folder, log, road_map in _scenes(default_subset):
        ego = shapely.polygons(geo.box_corners(ego_boxes(log["ego"])))
        drivable = shapely.union_all([shapely.Polygon(p).buffer(0) for p in road_map["drivable_area"]])
        outside = ~shapely.contains(drivable.buffer(0.02), ego)
        assert not outside.any(), f"{folder}: ego leaves the drivable area at steps {np.nonzero(outside)[0]}"
        for k in range(len(ego)):
            boxes = log["boxes"][k, log["present"][k]][:, [0, 1, 3, 4, 6]]
            others = shapely.polygons(geo.box_corners(boxes.astype(np.float64)))
            hits = shapely.intersects(others, ego[k])
            assert not hits.any(), f"{folder}: ego overlaps a road user at step {k}"
            checked += 1
    assert checked == 12 * 241  # every 10 Hz step of every scene (24 s of log each)


def test_expert_is_kinematically_bounded(default_subset):
    for folder, log, _ in _scenes(default_subset):
        ego = log["ego"]
        speed, accel, kappa = ego[:, 3], ego[:, 4], ego[:, 6]
        assert speed.min() >= 0.0 and speed.max() <= 14.0, folder
        assert -6.0 - 1e-6 <= accel.min() and accel.max() <= 2.0 + 1e-6, folder
        jerk = np.diff(accel) * 10.0
        moving = (speed[1:] > 0.05) & (speed[:-1] > 0.05)  # coming to rest ends a braking phase at once
        assert np.abs(jerk[moving]).max() <= 10.0 + 1e-6, folder
        assert np.abs(kappa).max() < 0.25, folder  # a car's turning radius of about 4 m
        assert np.abs(speed**2 * kappa).max() < 3.5, folder  # lateral acceleration


def test_every_command_is_common_and_both_traffic_phases_occur(default_subset):
    dataset = SyntheticDataset(default_subset, "train")
    commands = np.array([dataset[i].command for i in range(len(dataset))])
    for command in (TURN_RIGHT, TURN_LEFT, GO_STRAIGHT):
        assert (commands == command).mean() >= 0.10, np.bincount(commands, minlength=3)
    speeds = np.concatenate([log["ego"][log["keyframe_steps"], 3] for _, log, _ in _scenes(default_subset)])
    assert (speeds < 0.5).mean() > 0.03  # stopped: lead vehicles, junctions, pedestrians
    assert (speeds > 8.0).mean() > 0.15  # free flow


def test_gt_trajectory_is_the_logged_ego_poses_in_the_ego_frame(default_subset):
    dataset = SyntheticDataset(default_subset, "val")
    log = dataset.scene(0).log
    for k in (0, 7, 30, 39):
        sample = dataset.compose(0, k)
        t = log["keyframe_steps"][k]
        pose = log["ego"][t]
        c, s = np.cos(pose[2]), np.sin(pose[2])
        for j in range(6):
            step = t + 5 * (j + 1)
            dx, dy = log["ego"][step, 0] - pose[0], log["ego"][step, 1] - pose[1]
            expected = (c * dx + s * dy, -s * dx + c * dy)
            np.testing.assert_allclose(sample.gt_trajectory[j, :2], expected, atol=1e-4)
            assert abs(geo.wrap_angle(sample.gt_trajectory[j, 2] - (log["ego"][step, 2] - pose[2]))) < 1e-5
        assert sample.gt_trajectory_mask.all()  # the log runs 4 s past the last key frame


def test_sample_fields_next_images_and_agents(default_subset):
    dataset = SyntheticDataset(default_subset, "train", DataConfig(delta=3))
    scene = dataset.scene(0)
    sample = dataset.compose(0, 5)
    np.testing.assert_array_equal(sample.images, scene.images[5])
    np.testing.assert_array_equal(sample.next_images, scene.images[8])
    assert sample.next_valid
    last = dataset.compose(0, 38)
    assert not last.next_valid and not last.next_images.any()  # no frame at 38 + 3: masked, not copied
    assert sample.agent_mask.sum() > 0
    distances = np.hypot(*sample.agent_boxes[sample.agent_mask, :2].T)
    assert (np.diff(distances) >= -1e-5).all()  # nearest first
    assert sample.drivable_area[32, 32]  # the ego stands on the road
    assert np.hypot(*sample.route[0]) < 1.0 and sample.route[-1, 0] > 20.0
    batch = collate([dataset[i] for i in range(4)])
    assert tuple(batch.images.shape) == (4, 6, 3, 64, 112)
    assert tuple(batch.agent_boxes_future.shape) == (4, 6, 48, 5)


def test_history_adds_the_previous_key_frame_and_drops_the_first(default_subset):
    plain = SyntheticDataset(default_subset, "train", DataConfig())
    dataset = SyntheticDataset(default_subset, "train", DataConfig(history=True))
    assert len(dataset) == len(plain) - 10  # ten scenes, each without its key frame 0
    scene = dataset.scene(0)
    first = dataset[0]
    assert first.meta["keyframe"] == 1
    np.testing.assert_array_equal(first.prev_images, scene.images[0])
    np.testing.assert_array_equal(first.images, plain[1].images)
    np.testing.assert_array_equal(first.gt_trajectory, plain[1].gt_trajectory)
    assert plain[1].prev_images is None
    assert tuple(collate([dataset[i] for i in range(3)]).prev_images.shape) == (3, 6, 3, 64, 112)
    with pytest.raises(IndexError, match="key frame 0 has no earlier frame"):
        dataset.compose(0, 0)


def test_interrupted_generate_leaves_nothing_that_looks_whole(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = synthetic.write_scene

    def failing(folder, scene):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(folder, scene)

    monkeypatch.setattr(synthetic, "write_scene", failing)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(tmp_path / "data", TINY, seed=0, progress=False)
    assert list(tmp_path.iterdir()) == []


@pytest.fixture()
def copy_of_tiny(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    shutil.copytree(root, tmp_path / "copy")
    return tmp_path / "copy"


def test_truncated_file_is_refused_naming_it(copy_of_tiny):
    images = copy_of_tiny / "train" / "scene_00000" / "images.npy"
    data = images.read_bytes()
    images.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=r"scene_00000/images.npy: truncated"):
        SyntheticDataset(copy_of_tiny, "train")


def test_corrupted_file_is_refused_naming_it(copy_of_tiny):
    log = copy_of_tiny / "train" / "scene_00000" / "log.npz"
    data = bytearray(log.read_bytes())
    data[len(data) // 2] ^= 0xFF
    log.write_bytes(bytes(data))
    dataset = SyntheticDataset(copy_of_tiny, "train")  # sizes are right ...
    with pytest.raises(DatasetError, match=r"scene_00000/log.npz: checksum mismatch"):
        dataset[0]  # ... the checksum is checked when the scene is first read
    with pytest.raises(DatasetError, match=r"log.npz: checksum mismatch"):
        SyntheticDataset(copy_of_tiny, "train", verify="full")


def test_missing_manifest_other_version_and_empty_folder(copy_of_tiny, tmp_path):
    manifest = copy_of_tiny / "manifest.json"
    data = json.loads(manifest.read_text())
    data["format_version"] = 99
    manifest.write_text(json.dumps(data))
    with pytest.raises(DatasetError, match=r"manifest.json: format_version must be 2, got 99"):
        SyntheticDataset(copy_of_tiny)
    manifest.unlink()
    with pytest.raises(DatasetError, match=r"manifest is missing"):
        SyntheticDataset(copy_of_tiny)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"empty: dataset folder is empty"):
        SyntheticDataset(tmp_path / "empty")
    with pytest.raises(DatasetError, match=r"does not exist"):
        SyntheticDataset(tmp_path / "nowhere")


def test_lidar_bev_is_stored_and_sees_the_road_users(tmp_path):
    world = dataclasses.replace(TINY, lidar=True, lidar_bev_size=64, val_scenes=0)
    generate_dataset(tmp_path / "lidar", world, seed=0, progress=False)
    dataset = SyntheticDataset(tmp_path / "lidar", "train")
    sample = dataset[3]
    assert sample.lidar_bev is not None and sample.lidar_bev.shape == (1, 64, 64)
    assert 0.0 <= sample.lidar_bev.min() and sample.lidar_bev.max() <= 1.0
    # returns pile up where road users stand: cells around the nearest agent (1 m cells, row 0 = +32 m ahead)
    x, y = sample.agent_boxes[0, :2]
    row, col = int(32 - x), int(32 - y)
    assert sample.lidar_bev[0, max(row - 3, 0):row + 4, max(col - 3, 0):col + 4].sum() > 0
    assert collate([sample, dataset[4]]).lidar_bev.shape == (2, 1, 64, 64)


def test_any_camera_count_with_the_ring_rig(tmp_path):
    world = dataclasses.replace(TINY, cameras="ring", num_cameras=4, val_scenes=0, scene_seconds=2.0)
    generate_dataset(tmp_path / "ring", world, seed=0, progress=False)
    sample = SyntheticDataset(tmp_path / "ring", "train")[0]
    assert sample.images.shape == (4, 3, 64, 112) and sample.intrinsics.shape == (4, 3, 3)
    # camera k looks along yaw 90k degrees: its optical axis (camera z) in the ego frame
    axes = sample.extrinsics[:, :3, 2]
    np.testing.assert_allclose(axes[:, :2], [[1, 0], [0, 1], [-1, 0], [0, -1]], atol=1e-6)
