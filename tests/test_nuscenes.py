"""nuScenes: a synthetic dataset exported as nuScenes v1.0, read back by the real devkit through our loader.

The round trip must give back the synthetic dataset's own samples: GT trajectories and agent boxes to
1e-4 m (float32 through JSON doubles), calibration to 1e-5, commands, masks and agent types exactly, images
within JPEG error (mean absolute error < 2.5 levels, PSNR > 33 dB at quality 95), the drivable raster on
>= 97 % of its cells (two rasterisations of the same polygons). The VAD rules are pinned on hand-built
cases: commands at the +-2 m thresholds, the LIDAR_TOP origin and ego status on a circular drive, the
GT-box filters against the devkit's own boxes, the vad_compat category-index sets in both table orders.
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from dynflowdrive.compose import compose_config
from dynflowdrive.config import DataConfig, NuScenesConfig, WorldConfig
from dynflowdrive.data.nuscenes import cache as nuscenes_cache
from dynflowdrive.data.nuscenes.cache import NuScenesCacheDataset, make_nuscenes_dataset, prepare_nuscenes
from dynflowdrive.data.nuscenes.export import (
    BASE_UTIME,
    LIDAR_TRANSLATION,
    SCENE_GAP_US,
    category_records,
    export_nuscenes,
    write_category_table,
    yaw_quaternion,
)
from dynflowdrive.data.nuscenes.reader import NuScenesDataset, ego_status_from_poses, load_nuscenes, vad_command
from dynflowdrive.data.sample import GO_STRAIGHT, PARKED, PEDESTRIAN, TURN_LEFT, TURN_RIGHT, VEHICLE
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.data.synthetic.generate import generate_dataset
from dynflowdrive.errors import DatasetError

pytest.importorskip("nuscenes")

VERSION = "v1.0-trainval"
KEYFRAMES = 12  # 6 s at 2 Hz
NATIVE = dict(image_height=0, image_width=0)  # keep the exported 64 x 112 images
EXACT = NuScenesConfig(**NATIVE, origin="rear_axle", box_filter="none")  # the synthetic dataset's conventions


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A tiny synthetic dataset (2 train and 1 val scenes of 6 s) and its nuScenes export."""
    tmp = tmp_path_factory.mktemp("nuscenes")
    generate_dataset(tmp / "d", WorldConfig(train_scenes=2, val_scenes=1, scene_seconds=6.0, workers=1), seed=0,
                     progress=False)
    record = export_nuscenes(tmp / "d", tmp / "ns", VERSION, progress=False)
    return tmp / "d", tmp / "ns", record


def _linked(src, dst, skip=(), copy=()):
    """A dataroot of symlinks to ``src`` except ``skip``ped entries and ``copy``-ed folders."""
    dst.mkdir()
    for entry in src.iterdir():
        if entry.name in skip:
            continue
        if entry.name in copy:
            shutil.copytree(entry, dst / entry.name)
        else:
            (dst / entry.name).symlink_to(entry)
    return dst


def _close_images(a, b):
    error = np.abs(a.astype(np.float64) - b)
    psnr = 10 * np.log10(255.0**2 / max((error**2).mean(), 1e-12))
    return error.mean() < 2.5 and psnr > 33.0


# ------------------------------------------------------------------------------------------------ export


def test_the_devkit_reads_every_part_of_the_export(exported):
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box
    from nuscenes.utils.splits import create_splits_scenes

    _, root, record = exported
    nusc = load_nuscenes(root, VERSION)
    assert (len(nusc.scene), len(nusc.sample)) == (3, 3 * KEYFRAMES)
    official = create_splits_scenes()
    assert all(s["name"] in official[s["split"]] for s in record["scenes"])
    sample = nusc.sample[KEYFRAMES + 4]
    assert len(sample["data"]) == 7  # 6 cameras + LIDAR_TOP
    path, boxes, intrinsic = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
    assert path.endswith(".jpg") and intrinsic.shape == (3, 3) and boxes
    assert np.isfinite(nusc.box_velocity(sample["anns"][0])).all()
    # num_lidar_pts counts the returns of the key frame's point cloud inside the box
    _, lidar_boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    cloud = LidarPointCloud.from_file(nusc.get_sample_data_path(sample["data"]["LIDAR_TOP"]))
    assert cloud.points.shape[0] == 4 and cloud.points.shape[1] > 100
    for box in lidar_boxes:
        inside = points_in_box(box, cloud.points[:3], wlh_factor=1.1).sum()
        assert (nusc.get("sample_annotation", box.token)["num_lidar_pts"] > 0) == (inside > 0)
    sweeps = [sd for sd in nusc.sample_data if not sd["is_key_frame"]]
    assert len(sweeps) == 3 * 4 * (KEYFRAMES - 1)  # 10 Hz LiDAR between the 2 Hz key frames
    for location in ("boston-seaport", "singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown"):
        NuScenesMap(str(root), location)
    layers = NuScenesMap(str(root), nusc.log[0]["location"])
    x, y = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])[
        "translation"][:2]
    near = layers.get_records_in_radius(x, y, 30.0, ["drivable_area", "lane", "lane_connector"])
    assert near["drivable_area"] and (near["lane"] or near["lane_connector"])
    can = NuScenesCanBus(str(root))
    assert len(can.get_messages(record["scenes"][0]["name"], "pose")) == 5 * (KEYFRAMES - 1) + 1


def test_a_minimal_mini_export_loads_without_sweeps_can_bus_or_expansion(exported, tmp_path):
    data_dir, _, _ = exported
    record = export_nuscenes(data_dir, tmp_path / "mini", "v1.0-mini", sweeps=False, can_bus=False,
                             map_expansion=False, progress=False)
    assert [s["name"] for s in record["scenes"]] == ["scene-0061", "scene-0553", "scene-0103"]  # mini_train, mini_val
    assert sorted(p.name for p in (tmp_path / "mini").iterdir()) == ["dynflowdrive_export.json", "maps", "samples",
                                                                     "v1.0-mini"]
    ours = NuScenesDataset(tmp_path / "mini", "v1.0-mini", "val", options=EXACT)
    synthetic = SyntheticDataset(data_dir, "val")
    assert len(ours) == KEYFRAMES and ours._map_source(ours.nusc.log[0])[0] == "mask"
    for i in (2, 5):  # ego status from the key frames alone: central differences over +-0.5 s
        assert abs(ours[i].ego_status[0] - synthetic[i].ego_status[0]) < 0.3
        assert (ours[i].drivable_area == synthetic[i].drivable_area).mean() >= 0.97
    with pytest.raises(DatasetError, match="can_bus: Error: CAN bus directory not found"):
        NuScenesDataset(tmp_path / "mini", "v1.0-mini", "val", options=dataclasses.replace(EXACT, can_bus=True))[0]


# ------------------------------------------------------------------------------------------------ round trip


def _compare(synthetic, ours, full_future: bool):
    """Assert that a loader sample equals the synthetic one (the GT only on the steps the export keeps)."""
    valid = ours.gt_trajectory_mask
    assert valid.all() == full_future
    np.testing.assert_allclose(ours.gt_trajectory[valid], synthetic.gt_trajectory[valid], atol=1e-4)
    assert not ours.gt_trajectory[~valid].any()
    if full_future:
        assert ours.command == synthetic.command
    np.testing.assert_allclose(ours.intrinsics, synthetic.intrinsics, atol=1e-5)
    np.testing.assert_allclose(ours.extrinsics, synthetic.extrinsics, atol=1e-5)
    assert _close_images(ours.images, synthetic.images)
    assert ours.next_valid == synthetic.next_valid
    if ours.next_valid:
        assert _close_images(ours.next_images, synthetic.next_images)
    np.testing.assert_array_equal(ours.agent_mask, synthetic.agent_mask)
    np.testing.assert_array_equal(ours.agent_types, synthetic.agent_types)
    boxes = ours.agent_boxes.copy()
    boxes[:, 4] = synthetic.agent_boxes[:, 4] + np.angle(np.exp(1j * (boxes[:, 4] - synthetic.agent_boxes[:, 4])))
    np.testing.assert_allclose(boxes, synthetic.agent_boxes, atol=1e-4)
    np.testing.assert_array_equal(ours.agent_future_mask, synthetic.agent_future_mask & valid[:, None])
    mask = ours.agent_future_mask
    np.testing.assert_allclose(ours.agent_boxes_future[mask][:, :4], synthetic.agent_boxes_future[mask][:, :4],
                               atol=1e-4)
    assert (ours.drivable_area == synthetic.drivable_area).mean() >= 0.97


def test_round_trip_recovers_the_synthetic_samples(exported):
    data_dir, root, _ = exported
    for split in ("train", "val"):
        synthetic = SyntheticDataset(data_dir, split)
        ours = NuScenesDataset(root, VERSION, split, options=EXACT)
        assert len(ours) == len(synthetic)
        for i in range(len(ours)):
            a, b = synthetic[i], ours[i]
            k = b.meta["keyframe"]
            assert k == a.meta["keyframe"]
            # the nuScenes scene ends at its last key frame; the synthetic log runs 4 s further
            _compare(a, b, full_future=k < KEYFRAMES - 6)
            # ego status by finite differences of the 10 Hz poses; one-sided at the ends (no acceleration,
            # and the speed of the half step beside: |a| <= 6 m/s^2 times 0.05 s)
            interior = 0 < k < KEYFRAMES - 1
            assert abs(b.ego_status[0] - a.ego_status[0]) < (0.1 if interior else 0.3)
            if interior:
                assert abs(b.ego_status[2] - a.ego_status[2]) < 0.6
                np.testing.assert_allclose(b.ego_status[[1, 3, 4]], a.ego_status[[1, 3, 4]], atol=0.05)
            # the logged path ahead lies on the synthetic route as far as the scene goes
            logged = np.linalg.norm(np.diff(b.route, axis=0), axis=1).sum()
            along = 2.0 * np.arange(len(b.route)) <= logged
            np.testing.assert_allclose(b.route[along], a.route[along], atol=0.05)


def test_can_bus_gives_the_logged_ego_status_and_route(exported, tmp_path):
    data_dir, root, _ = exported
    synthetic = SyntheticDataset(data_dir, "val")
    can = dataclasses.replace(EXACT, can_bus=True)
    ours = NuScenesDataset(root, VERSION, "val", options=can)
    for i in range(len(ours)):
        np.testing.assert_allclose(ours[i].ego_status, synthetic[i].ego_status, atol=1e-5)
        # ours starts at the ego's projection on the route, the synthetic one at its logged arc length
        np.testing.assert_allclose(ours[i].route, synthetic[i].route, atol=0.05)
    # scene-0161 is a train scene the CAN bus expansion has no data of: poses and the logged path instead
    renamed = _linked(root, tmp_path / "renamed", copy=(VERSION,))
    scenes = json.loads((renamed / VERSION / "scene.json").read_text())
    scenes[1]["name"] = "scene-0161"
    (renamed / VERSION / "scene.json").write_text(json.dumps(scenes))
    with_can = NuScenesDataset(renamed, VERSION, "train", options=can)
    without = NuScenesDataset(renamed, VERSION, "train", options=EXACT)
    assert with_can[20].meta["scene"] == "scene-0161"
    np.testing.assert_array_equal(with_can[20].ego_status, without[20].ego_status)
    np.testing.assert_array_equal(with_can[20].route, without[20].route)
    assert not np.array_equal(with_can[3].ego_status, without[3].ego_status)  # scene-0001 has CAN data


def test_validity_flags_and_next_images_at_scene_ends(exported):
    _, root, _ = exported
    ours = NuScenesDataset(root, VERSION, "train", DataConfig(delta=3), EXACT)
    fully_valid = 0
    for i in range(len(ours)):
        sample = ours[i]
        k = sample.meta["keyframe"]
        assert sample.gt_trajectory_mask.tolist() == [j < KEYFRAMES - 1 - k for j in range(6)]
        fully_valid += bool(sample.gt_trajectory_mask.all())
        assert sample.next_valid == (k + 3 < KEYFRAMES)
        if sample.next_valid:
            np.testing.assert_array_equal(sample.next_images, ours[i + 3].images)
        else:
            assert not sample.next_images.any()
    assert fully_valid == 2 * (KEYFRAMES - 6)  # the last 6 samples of every scene are not fully valid (VAD)


def test_lidar_origin_shifts_everything_by_the_mount(exported):
    _, root, _ = exported
    rear = NuScenesDataset(root, VERSION, "val", options=EXACT)
    lidar = NuScenesDataset(root, VERSION, "val", options=dataclasses.replace(EXACT, origin="lidar"))
    mount = np.asarray(LIDAR_TRANSLATION)
    for i in (0, 5):
        a, b = rear[i], lidar[i]
        yaw = a.gt_trajectory[:, 2]  # the val scene drives straight: the future yaw stays 0
        expected = a.gt_trajectory[:, :2] + mount[0] * np.stack([np.cos(yaw) - 1, np.sin(yaw)], axis=1)
        np.testing.assert_allclose(b.gt_trajectory[:, :2], expected, atol=1e-4)
        np.testing.assert_allclose(b.extrinsics[:, :3, 3], a.extrinsics[:, :3, 3] - mount, atol=1e-5)
        np.testing.assert_allclose(b.extrinsics[:, :3, :3], a.extrinsics[:, :3, :3], atol=1e-6)
        def rows(boxes):  # nearest first from another origin is another order
            return boxes[np.lexsort(boxes[:, :2].T[::-1])]

        assert b.agent_mask.sum() == a.agent_mask.sum()
        shifted = a.agent_boxes[a.agent_mask] - np.array([*mount[:2], 0, 0, 0], np.float32)
        np.testing.assert_allclose(rows(b.agent_boxes[b.agent_mask]), rows(shifted), atol=1e-4)


# ------------------------------------------------------------------------------------------------ hand-built


def test_vad_command_rule():
    valid = np.ones(6, bool)

    def path(y_last):
        return np.stack([np.linspace(1, 6, 6), np.linspace(0, y_last, 6)], axis=1)

    assert vad_command(path(-2.0), valid) == TURN_RIGHT  # VAD: x_lidar >= 2 is "Turn Right"
    assert vad_command(path(-1.999), valid) == GO_STRAIGHT
    assert vad_command(path(2.0), valid) == TURN_LEFT
    assert vad_command(path(1.999), valid) == GO_STRAIGHT
    truncated = np.array([True, True, False, False, False, False])
    xy = np.array([[1, 0.5], [2, 2.5], [0, 0], [0, 0], [0, 0], [0, 0]])
    assert vad_command(xy, truncated) == TURN_LEFT  # the last available step decides
    assert vad_command(np.zeros((6, 2)), np.zeros(6, bool)) == GO_STRAIGHT  # no future: the current position


def _circle(root, dst, sign):
    """A copy of the dataroot whose ego drives a circle of radius 20 m at 10 m/s (left if sign > 0)."""
    fresh = _linked(root, dst, copy=(VERSION,))
    poses = json.loads((fresh / VERSION / "ego_pose.json").read_text())
    for pose in poses:
        t = ((pose["timestamp"] - BASE_UTIME) % SCENE_GAP_US) * 1e-6
        phi = 0.5 * t
        pose["translation"] = [20 * np.sin(phi), sign * 20 * (1 - np.cos(phi)), 0.0]
        pose["rotation"] = yaw_quaternion(sign * phi)
    (fresh / VERSION / "ego_pose.json").write_text(json.dumps(poses))
    return fresh


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_frames_command_and_ego_status_on_a_circular_drive(exported, tmp_path, sign):
    root = _circle(exported[1], tmp_path / "circle", sign)
    radius, rate, lever = 20.0, 0.5, LIDAR_TRANSLATION[0]
    for origin in ("rear_axle", "lidar"):
        ours = NuScenesDataset(root, VERSION, "val", options=dataclasses.replace(EXACT, origin=origin))
        for k in (1, 6, 10):
            sample = ours[k]
            steps = np.arange(1, 7)[sample.gt_trajectory_mask]
            turned = rate * 0.5 * steps
            expected = np.stack([radius * np.sin(turned), sign * radius * (1 - np.cos(turned))], axis=1)
            if origin == "lidar":  # the LIDAR_TOP is 0.94 m ahead of the rear axle and turns with it
                expected += lever * np.stack([np.cos(turned) - 1, sign * np.sin(turned)], axis=1)
            np.testing.assert_allclose(sample.gt_trajectory[:len(steps), :2], expected, atol=1e-4)
            np.testing.assert_allclose(sample.gt_trajectory[:len(steps), 2], sign * turned, atol=1e-6)
            # 3 s ahead the ego is 18.6 m to the side; with one step left (k = 10) only 0.6 m: straight
            turn = TURN_LEFT if sign > 0 else TURN_RIGHT
            assert sample.command == (turn if k < 10 else GO_STRAIGHT)
            # central differences over +-0.1 s: v = 10 m/s, a_y = v^2 / R = 5 m/s^2, yaw rate 0.5 rad/s
            np.testing.assert_allclose(sample.ego_status, [10.0, 0.0, 0.0, sign * 5.0, sign * rate], atol=0.02)


def test_ego_status_from_poses_at_the_ends():
    times = np.array([0.0, 0.1, 0.2])
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[:, 0, 3] = [0.0, 1.0, 2.2]
    np.testing.assert_allclose(ego_status_from_poses(times, poses, 1), [11.0, 0, 20.0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(ego_status_from_poses(times, poses, 0), [10.0, 0, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(ego_status_from_poses(times, poses, 2), [12.0, 0, 0, 0, 0], atol=1e-9)
    assert not ego_status_from_poses(times[:1], poses[:1], 0).any()


# ------------------------------------------------------------------------------------------------ agents


def test_vad_box_filters_match_the_devkit_boxes(exported):
    from nuscenes.eval.detection.utils import category_to_detection_name

    _, root, _ = exported
    ours = NuScenesDataset(root, VERSION, "train", options=NuScenesConfig(**NATIVE))
    nusc = ours.nusc
    dropped = {"window": 0, "points": 0}
    for i in range(len(ours)):
        sample = ours[i]
        record = nusc.get("sample", sample.meta["token"])
        _, boxes, _ = nusc.get_sample_data(record["data"]["LIDAR_TOP"])  # the devkit's own LIDAR_TOP boxes
        expected = []
        for box in boxes:
            ann = nusc.get("sample_annotation", box.token)
            inside = abs(box.center[0]) < 15.0 and abs(box.center[1]) < 30.0
            points = ann["num_lidar_pts"] >= 1
            dropped["window"] += not inside
            dropped["points"] += inside and not points
            if inside and points and category_to_detection_name(ann["category_name"]):
                yaw = box.orientation.yaw_pitch_roll[0] - np.pi / 2  # lidar x right -> our x forward
                expected.append([box.center[1], -box.center[0], box.wlh[1], box.wlh[0], np.angle(np.exp(1j * yaw))])
        expected = np.array(sorted(expected, key=lambda b: np.hypot(b[0], b[1]))).reshape(-1, 5)
        kept = sample.agent_boxes[sample.agent_mask]
        assert len(kept) == len(expected)
        kept[:, 4] = np.angle(np.exp(1j * kept[:, 4]))
        np.testing.assert_allclose(kept, expected, atol=1e-4)
        assert (np.abs(kept[:, 1]) < 15).all() and (np.abs(kept[:, 0]) < 30).all()
    assert dropped["window"] > 50 and dropped["points"] >= 1  # both filters act on this data


def test_vad_compat_reproduces_the_category_index_sets(exported, tmp_path):
    _, root, _ = exported
    by_name = NuScenesDataset(root, VERSION, "train", options=EXACT)
    v1 = NuScenesDataset(root, VERSION, "train", options=dataclasses.replace(EXACT, categories="vad_compat"))
    lidarseg_root = _linked(root, tmp_path / "lidarseg", copy=(VERSION,))
    write_category_table(lidarseg_root, VERSION, "lidarseg")
    seg = NuScenesDataset(lidarseg_root, VERSION, "train", options=dataclasses.replace(EXACT, categories="vad_compat"))
    names = [r["name"] for r in category_records("lidarseg")]
    assert all(n.startswith("human.") for n in names[2:9]) and all(n.startswith("vehicle.") for n in names[14:24])
    counted = {"cars": 0, "dropped": 0}
    for i in (0, 7, 13, 20):
        a, b, c = by_name[i], v1[i], seg[i]
        boxes, types = a.agent_boxes[a.agent_mask], a.agent_types[a.agent_mask]
        # v1.0 list order: vehicle.car is index 8 (the "human" set), trucks (13) and adults (0) fall out
        car = (types == PARKED) | ((types == VEHICLE) & (boxes[:, 2] < 6.0))  # the export's trucks are >= 6 m
        np.testing.assert_allclose(b.agent_boxes[b.agent_mask], boxes[car], atol=1e-6)
        assert (b.agent_types[b.agent_mask] == PEDESTRIAN).all()
        counted["cars"] += int(car.sum())
        counted["dropped"] += int((~car).sum())
        # lidarseg index order: the sets mean what VAD intended, parked cars are plain vehicles
        np.testing.assert_allclose(c.agent_boxes[c.agent_mask], boxes, atol=1e-6)
        np.testing.assert_array_equal(c.agent_types[c.agent_mask], np.where(types == PARKED, VEHICLE, types))
    assert counted["cars"] > 10 and counted["dropped"] > 10


def test_drivable_area_from_the_map_mask_without_the_expansion(exported, tmp_path):
    _, root, _ = exported
    bare = _linked(root, tmp_path / "bare", skip=("maps",))
    (bare / "maps").mkdir()
    for png in (root / "maps").glob("*.png"):
        (bare / "maps" / png.name).symlink_to(png)
    with_layers = NuScenesDataset(root, VERSION, "val", options=EXACT)
    masks_only = NuScenesDataset(bare, VERSION, "val", options=EXACT)
    for i in (0, 6, 11):
        assert (with_layers[i].drivable_area == masks_only[i].drivable_area).mean() >= 0.97
    assert masks_only._map_source(masks_only.nusc.log[0])[0] == "mask"


def test_resized_images_scale_the_intrinsics(exported):
    data_dir, root, _ = exported
    small = NuScenesDataset(root, VERSION, "val", options=dataclasses.replace(EXACT, image_height=32, image_width=56))
    sample, reference = small[2], SyntheticDataset(data_dir, "val")[2]
    assert sample.images.shape == (6, 3, 32, 56)
    np.testing.assert_allclose(sample.intrinsics[:, :2], reference.intrinsics[:, :2] * 0.5, atol=1e-4)


# ------------------------------------------------------------------------------------------------ cache


def test_cache_resumes_after_an_interruption_and_matches_the_loader(exported, tmp_path, monkeypatch):
    _, root, _ = exported
    options = NuScenesConfig(**NATIVE)
    clean = prepare_nuscenes(root, VERSION, tmp_path / "clean", options=options, progress=False)
    assert clean["devkit"] == "nuscenes-devkit 1.2.0"
    assert set(clean["source"]["tables"]) >= {"sample", "sample_annotation", "ego_pose"}
    assert {s: v["samples"] for s, v in clean["splits"].items()} == {"train": 24, "val": 12}

    written = []
    original = nuscenes_cache.write_scene

    def interrupted(*args, **kwargs):
        if written:
            raise KeyboardInterrupt
        written.append(args[1])
        return original(*args, **kwargs)

    monkeypatch.setattr(nuscenes_cache, "write_scene", interrupted)
    with pytest.raises(KeyboardInterrupt):
        prepare_nuscenes(root, VERSION, tmp_path / "resumed", options=options, progress=False)
    assert not (tmp_path / "resumed" / "manifest.json").exists()
    finished = [p for p in (tmp_path / "resumed").glob("*/*") if (p / "scene.json").is_file()]
    assert len(finished) == 1 and not list((tmp_path / "resumed").glob("*/.*partial"))

    counted = []
    monkeypatch.setattr(nuscenes_cache, "write_scene", lambda *a, **k: counted.append(1) or original(*a, **k))
    resumed = prepare_nuscenes(root, VERSION, tmp_path / "resumed", options=options, progress=False)
    assert len(counted) == 2  # the finished scene is skipped
    assert resumed == clean

    cached = NuScenesCacheDataset(tmp_path / "clean", "train", DataConfig(delta=2))
    loader = NuScenesDataset(root, VERSION, "train", DataConfig(delta=2), options)
    assert len(cached) == len(loader) == 24
    for i in (0, 9, 11, 12):
        a, b = loader[i], cached[i]
        for name in ("gt_trajectory", "gt_trajectory_mask", "agent_boxes", "agent_types", "agent_mask",
                     "agent_boxes_future", "agent_future_mask", "intrinsics", "extrinsics", "ego_status",
                     "drivable_area", "route"):
            np.testing.assert_array_equal(getattr(b, name), getattr(a, name))
        assert (b.command, b.next_valid, b.meta["token"]) == (a.command, a.next_valid, a.meta["token"])
        assert _close_images(b.images, a.images)
        if b.next_valid:
            np.testing.assert_array_equal(b.next_images, cached[i + 2].images)
    past_cached = NuScenesCacheDataset(tmp_path / "clean", "train", DataConfig(history=True))
    past_loader = NuScenesDataset(root, VERSION, "train", DataConfig(history=True), options)
    assert len(past_cached) == len(past_loader) == 24 - len(cached.scene_names)  # no key frame 0
    position = {cached[j].meta["token"]: j for j in range(len(cached))}
    for i in (0, 5, 12):
        a, b = past_loader[i], past_cached[i]
        assert a.meta["token"] == b.meta["token"] and a.meta["keyframe"] >= 1
        assert _close_images(b.prev_images, a.prev_images)
        np.testing.assert_array_equal(b.prev_images, cached[position[b.meta["token"]] - 1].images)
    short = NuScenesCacheDataset(tmp_path / "clean", "train", DataConfig(num_future=2, max_agents=4))[3]
    assert short.gt_trajectory.shape == (2, 3) and short.agent_boxes_future.shape == (2, 4, 5)
    assert short.command == vad_command(short.gt_trajectory[:, :2], short.gt_trajectory_mask)
    with pytest.raises(DatasetError, match="other settings"):
        prepare_nuscenes(root, VERSION, tmp_path / "clean", options=dataclasses.replace(options, jpeg_quality=80),
                         progress=False)
    with pytest.raises(DatasetError, match="drivable_cells = 32 differs"):
        NuScenesCacheDataset(tmp_path / "clean", "train", DataConfig(drivable_cells=32))


# ------------------------------------------------------------------------------------------------ errors


def _one_line(error):
    message = str(error.value)
    assert "\n" not in message
    return message


def test_clear_errors_for_missing_data(exported, tmp_path):
    _, root, _ = exported
    with pytest.raises(DatasetError) as error:
        load_nuscenes(tmp_path / "nowhere", VERSION)
    assert "nowhere: nuScenes dataroot does not exist" in _one_line(error)
    with pytest.raises(DatasetError) as error:
        load_nuscenes(root, "v1.0-mini")
    assert "no nuScenes version 'v1.0-mini'" in _one_line(error) and "found: v1.0-trainval" in str(error.value)
    no_table = _linked(root, tmp_path / "no_table", copy=(VERSION,))
    (no_table / VERSION / "sample_annotation.json").unlink()
    with pytest.raises(DatasetError) as error:
        load_nuscenes(no_table, VERSION)
    assert "sample_annotation.json: nuScenes table 'sample_annotation' is missing" in _one_line(error)
    no_image = _linked(root, tmp_path / "no_image", copy=("samples",))
    missing = sorted((no_image / "samples" / "CAM_BACK").iterdir())[0]
    missing.unlink()
    dataset = NuScenesDataset(no_image, VERSION, "train", options=EXACT)
    with pytest.raises(DatasetError) as error:
        dataset[0]
    assert f"{missing}: camera image is missing (CAM_BACK of sample" in _one_line(error)
    no_map = _linked(root, tmp_path / "no_map", skip=("maps",))
    with pytest.raises(DatasetError) as error:
        load_nuscenes(no_map, VERSION)
    assert "map mask of map" in _one_line(error)
    with pytest.raises(DatasetError) as error:
        NuScenesDataset(root, VERSION, "test")
    assert "v1.0-trainval has no split 'test' (valid: train, val)" in _one_line(error)
    with pytest.raises(DatasetError) as error:
        make_nuscenes_dataset(NuScenesConfig(dataroot=str(root), cache=str(tmp_path / "cache")), DataConfig(), "val")
    assert "run `dynflowdrive prepare-nuscenes --dataroot" in _one_line(error)
    with pytest.raises(DatasetError) as error:
        NuScenesCacheDataset(tmp_path / "cache", "val")
    assert "nuScenes cache does not exist" in _one_line(error)
    with pytest.raises(DatasetError, match="dataset folder does not exist"):
        export_nuscenes(tmp_path / "no_synthetic", tmp_path / "out", progress=False)


def test_paper_configs_load_with_the_paper_settings():
    for name, backbone in (("nuscenes_ssr", "resnet50"), ("nuscenes_law", "swin_t")):
        config = compose_config([f"experiment={name}"])
        assert config.data_source == "nuscenes" and config.model.backbone == backbone
        assert (config.nuscenes.image_width, config.nuscenes.image_height) == (640, 360)
        assert (config.train.lr, config.train.max_epochs, config.train.batch_size) == (1e-4, 12, 8)
        assert (config.train.devices, config.train.num_nodes, config.train.batch_size // config.train.world_size) == (
            8, 1, 1)  # 8 GPUs with a batch of 1 each
        assert (config.loss.score_weight, config.world_model.rec_weight, config.world_model.flow_weight) == (
            0.5, 0.2, 0.1)
        assert config.world_model.kind == "flow" and config.selection.criterion == "l2_rec_stability"


def test_train_and_evaluate_read_nuscenes_when_the_config_says_so(exported, tmp_path, capsys):
    from dynflowdrive.cli import main

    _, root, _ = exported
    prepare_nuscenes(root, VERSION, tmp_path / "cache", options=NuScenesConfig(**NATIVE), progress=False)
    config = tmp_path / "ns.yaml"
    config.write_text(f"data_source: nuscenes\nnuscenes:\n  dataroot: {root}\n  cache: {tmp_path / 'cache'}\n"
                      "  image_height: 0\n  image_width: 0\ndata:\n  workers: 0\n")
    tiny = ["model.width=32", "model.scene_queries=4", "model.heads=2", "model.feedforward=64", "train.max_steps=2",
            "train.batch_size=2", "train.val_every=100", "train.max_epochs=100"]
    train = ["train", "--config", str(config), "--out", str(tmp_path / "run"), "--quiet", *tiny]
    assert main(train) == 2  # the small CNN from random weights on real data: said explicitly, or refused
    assert capsys.readouterr().err.strip() == (
        f"error: model.backbone_weights is 'none': on nuScenes ({tmp_path / 'cache'}) the small_cnn backbone would "
        "train from random weights; name a local ImageNet state dict (.pth / .safetensors), or allow_untrained=true "
        "to start from random weights on purpose")
    assert not (tmp_path / "run").exists()  # refused before the run folder is claimed
    assert main([*train, "allow_untrained=true"]) == 0
    checkpoint = tmp_path / "run" / "checkpoints" / "last.safetensors"
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--quiet",  # the cache of the checkpoint's config
                 "--out", str(tmp_path / "m.json")]) == 0
    metrics = json.loads((tmp_path / "m.json").read_text())
    val = NuScenesCacheDataset(tmp_path / "cache", "val", DataConfig())
    assert metrics["samples"] == sum(bool(val[i].gt_trajectory_mask.all()) for i in range(len(val)))
    assert "closed_loop" not in metrics and "PDM score skipped" in metrics["closed_loop_note"]
    capsys.readouterr()


def test_a_download_with_only_some_splits_is_prepared_and_the_rest_named(tmp_path, capsys):
    import types

    from dynflowdrive.cli import main
    from dynflowdrive.data.nuscenes.cache import present_splits

    generate_dataset(tmp_path / "d", WorldConfig(train_scenes=1, val_scenes=0, scene_seconds=3.0, workers=1), seed=0,
                     progress=False)
    export_nuscenes(tmp_path / "d", tmp_path / "ns", VERSION, sweeps=False, progress=False)
    prepare = ["prepare-nuscenes", "--dataroot", str(tmp_path / "ns"), "--version", VERSION]
    assert main([*prepare, "--out", str(tmp_path / "cache")]) == 0
    printed = capsys.readouterr().out
    assert f"note: split val skipped: none of its 150 official scenes is in {tmp_path / 'ns' / VERSION}" in printed
    manifest = json.loads((tmp_path / "cache" / "manifest.json").read_text())
    assert list(manifest["splits"]) == ["train"] and manifest["splits"]["train"]["samples"] == 6
    assert main([*prepare, "--out", str(tmp_path / "val"), "--splits", "val"]) == 2  # asked for by name: refused
    err = capsys.readouterr().err.strip()
    assert err == f"error: {tmp_path / 'ns' / VERSION}: none of the 150 scenes of the official val split is " \
                  "present (--splits val)" and not (tmp_path / "val").exists()
    with pytest.raises(DatasetError, match="none of the scenes of the official splits .train, val. is present"):
        present_splits(types.SimpleNamespace(scene=[{"name": "scene-9999"}]), tmp_path, VERSION, None)


# ------------------------------------------------------------------------------------------------ the journey
# The documented commands shrunk to seconds on the export (words added after the subcommand): the exported 64 x 112
# images kept, the small scale's planner for 2 steps on a CPU, no progress bars.
JOURNEY = {
    "prepare-nuscenes": ["nuscenes.image_height=0", "nuscenes.image_width=0"],
    "train": ["scale=small", "train.max_steps=2", "train.batch_size=1", "train.devices=1", "train.accelerator=cpu",
              "--quiet"],
    "evaluate": ["--quiet"],
}


def test_the_documented_nuscenes_journey_runs_on_the_export(exported, tmp_path, monkeypatch, capsys):
    """docs/nuscenes.md's commands, prepare, train and evaluate on val, verbatim but for JOURNEY's words, with
    stand-ins of the pretrained weights they name (ResNet-50's and an AutoencoderKL's layouts, random weights)."""
    import torch
    import torchvision

    from dynflowdrive.cli import main
    from dynflowdrive.config import VaeConfig
    from dynflowdrive.model.world_features import build_small_vae
    from dynflowdrive.train.checkpoint import read_checkpoint
    from tests.documented import documented_commands, shrunk

    _, root, _ = exported
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "nuscenes").symlink_to(root)
    (tmp_path / "weights").mkdir()
    torch.save(torchvision.models.resnet50().state_dict(), tmp_path / "weights" / "resnet50_imagenet.pth")
    build_small_vae(VaeConfig(), seed=0).save_pretrained(tmp_path / "weights" / "sd_vae")
    commands = documented_commands("nuscenes.md")
    assert [words[0] for words in commands] == ["prepare-nuscenes", "train", "evaluate"]
    for words in commands:
        assert main(shrunk(words, JOURNEY)) == 0, words
    _, record = read_checkpoint(tmp_path / "runs" / "ssr" / "checkpoints" / "last.safetensors")
    trained = record["config"]
    assert (trained["data_source"], trained["model"]["backbone"], trained["world_model"]["kind"]) == (
        "nuscenes", "resnet50", "flow")
    assert (trained["model"]["backbone_weights"], trained["world_model"]["vae_path"]) == (
        "weights/resnet50_imagenet.pth", "weights/sd_vae")
    metrics = json.loads((tmp_path / "runs" / "ssr" / "val_metrics.json").read_text())
    assert metrics["data"] == {"path": "data/nuscenes_cache", "split": "val"}
    assert metrics["samples"] == KEYFRAMES - 6  # the val scene's last 6 key frames have no full 3 s future
    assert set(metrics["open_loop"]) == {"vad", "stp3", "polygon"}
    assert "closed_loop" not in metrics and "PDM score skipped" in metrics["closed_loop_note"]
    capsys.readouterr()


def test_data_folders_are_read_by_their_manifest(exported, tmp_path, monkeypatch, capsys):
    """--data is a synthetic dataset or a prepared nuScenes cache whatever the config's data_source; a folder that
    holds neither is refused in one line."""
    from dynflowdrive.cli import main
    from dynflowdrive.data.sources import data_source_of, open_split

    synthetic, root, _ = exported
    cache = tmp_path / "prepared" / "anywhere"
    prepare_nuscenes(root, VERSION, cache, options=NuScenesConfig(**NATIVE), progress=False)
    monkeypatch.chdir(tmp_path)  # the config's nuscenes.cache (data/nuscenes_cache) is not here
    default, paper = compose_config(), compose_config(["experiment=nuscenes_ssr"])
    assert (data_source_of(default, cache), data_source_of(paper, synthetic)) == ("nuscenes", "synthetic")
    assert isinstance(open_split(default, "val", cache), NuScenesCacheDataset)
    assert isinstance(open_split(paper, "val", synthetic), SyntheticDataset)
    assert len(open_split(default, "train", cache)) == 2 * KEYFRAMES

    out = tmp_path / "expert.json"
    assert main(["evaluate", "--planner", "expert", "--data", str(cache), "--split", "val", "--quiet",
                 "--out", str(out)]) == 0
    metrics = json.loads(out.read_text())
    assert metrics["samples"] == KEYFRAMES - 6
    assert metrics["open_loop"]["vad"]["l2_avg"] == 0.0 and metrics["open_loop"]["vad"]["collision_avg"] == 0.0
    anchors = tmp_path / "anchors.safetensors"
    assert main(["anchors", "--data", str(cache), "--modes", "2", "--global", "--out", str(anchors)]) == 0
    from dynflowdrive.model.anchors import load_anchors

    assert load_anchors(anchors)[1]["source"] == "nuscenes"
    capsys.readouterr()
    assert main(["pretrain-vae", "--data", str(cache), "--out", str(tmp_path / "vae")]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: {cache}: holds a prepared nuScenes cache; pretrain-vae trains the small VAE on the synthetic "
        "world's images: on nuScenes point world_model.vae_path at a pretrained AutoencoderKL (e.g. an SD VAE)")

    other = tmp_path / "other"
    other.mkdir()
    (other / "manifest.json").write_text(json.dumps({"format": "somebody-else"}))
    for command in (["evaluate", "--planner", "expert"], ["train", "--out", str(tmp_path / "run")]):
        assert main([*command, "--data", str(other), "--quiet"]) == 2
        assert capsys.readouterr().err.strip() == (
            f"error: {other / 'manifest.json'}: format 'somebody-else' is neither a synthetic dataset "
            "('dynflowdrive-synthetic', `dynflowdrive generate`) nor a prepared nuScenes cache "
            "('dynflowdrive-nuscenes-cache', `dynflowdrive prepare-nuscenes`)")
    assert main(["evaluate", "--planner", "expert", "--data", str(tmp_path / "nowhere"), "--quiet"]) == 2
    assert "nowhere: dataset folder does not exist" in capsys.readouterr().err
