"""Driving in the loop (``dynflowdrive drive``): scripted egos with known answers on a straight road, the world's
traffic reacting to the ego, the expert following its log, determinism and the command's files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from dynflowdrive.cli import main
from dynflowdrive.config import Config, WorldConfig, config_from_dict
from dynflowdrive.data.sample import PARKED, VEHICLE
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.data.synthetic.driving import AgentFrame, LogTraffic, ReactiveSimulator, kept_attempt
from dynflowdrive.data.synthetic.generate import scene_simulator
from dynflowdrive.data.synthetic.logs import LogMap
from dynflowdrive.data.synthetic.world.raster import drivable_raster
from dynflowdrive.evaluation import evaluate
from dynflowdrive.evaluation.drive import DriveOptions, SceneWorld, drive, drive_episode, open_traffic, score_episode
from dynflowdrive.metrics import driving

DT = 0.1
FRONT = 1.4 + 4.8 / 2  # the world's ego: rear axle to front bumper
START = 5  # key frame 1: the episode's first step


def straight_world(speed: float, road_end: float = 2000.0, seconds: float = 40.0) -> SceneWorld:
    """A straight two-lane road along +x; the logged expert drives its right lane (y = 0) at ``speed``."""
    steps = int(round(seconds / DT)) + 1
    ego = np.zeros((steps, 7))
    ego[:, 0] = speed * DT * np.arange(steps)
    ego[:, 3] = speed
    route = np.stack([np.arange(-50.0, 2000.0), np.zeros(2050)], axis=1)
    log = {"ego": ego, "ego_s": ego[:, 0] + 50.0, "keyframe_steps": np.arange(0, steps, 5),
           "intrinsics": np.eye(3, dtype=np.float32)[None], "extrinsics": np.eye(4, dtype=np.float32)[None],
           "ego_shape": np.array([4.8, 1.9, 1.4]), "ego_red_light": np.full((steps, 2), np.nan),
           "boxes": np.zeros((steps, 0, 9)), "present": np.zeros((steps, 0), bool), "types": np.zeros(0, np.int64),
           "colours": np.zeros((0, 3), np.uint8)}
    road = np.array([[-50.0, -3.75], [road_end, -3.75], [road_end, 5.25], [-50.0, 5.25]])
    lanes = (shapely.box(-50.0, -1.75, road_end, 1.75), shapely.box(-50.0, 1.75, road_end, 5.25))
    road_map = LogMap(lanes=(), lane_polygons=lanes, route_lanes=np.array([True, False]), route=(0,),
                      drivable_area=(shapely.Polygon(road),), intersections=(), centreline=route)
    mask, origin = drivable_raster([road], 0.5)

    def render(pose, frame):
        return np.zeros((1, 3, 16, 16), np.uint8), None

    return SceneWorld("test/straight", log, road_map, route, route[:, 0] + 50.0, mask, origin, render)


class ScriptedTraffic:
    """Vehicles that drive along +x at constant speeds, and a red light that never turns green (if given)."""

    def __init__(self, cars: list[tuple[float, float, float]], red: tuple[float, float] | None = None,
                 types: tuple[int, ...] | None = None) -> None:
        self.cars = np.array(cars, dtype=np.float64).reshape(-1, 3)  # x of the centre at step 0, y, speed
        self.types = np.array(types if types is not None else [VEHICLE] * len(self.cars), np.int64)
        self.red = np.array(red if red is not None else (np.nan, np.nan))
        self.step = 0

    def frame(self) -> AgentFrame:
        boxes = np.zeros((len(self.cars), 9))
        boxes[:, 0] = self.cars[:, 0] + self.cars[:, 2] * DT * self.step
        boxes[:, 1] = self.cars[:, 1]
        boxes[:, 3:6] = (4.5, 1.8, 1.5)
        boxes[:, 7] = self.cars[:, 2]
        return AgentFrame(boxes, self.types, np.full((len(boxes), 3), 128, np.uint8), np.arange(len(boxes)))

    def red_light(self) -> np.ndarray:
        return self.red.copy()

    def advance(self, ego: np.ndarray) -> None:
        self.step += 1


def run(world: SceneWorld, traffic: ScriptedTraffic, seconds: float = 20.0, planner=evaluate.constant_velocity):
    episode = drive_episode(world, planner, Config(), DriveOptions(seconds=seconds), traffic)
    return episode, score_episode(world, episode)


def test_an_ego_that_keeps_its_lane_behind_a_slower_car_has_no_infraction_and_its_share_of_the_route():
    world = straight_world(speed=5.0)
    world.log["ego"][START, 3] = 4.0  # the ego starts at the lead car's speed; the logged expert drove 5 m/s
    lead = START * DT * 5.0 + 25.0
    episode, record = run(world, ScriptedTraffic([(lead, 0.0, 4.0)]))
    assert episode.termination == "time_limit" and episode.events == []
    assert record["expert_progress_m"] == pytest.approx(100.0)
    assert record["progress_m"] == pytest.approx(80.0, abs=1e-6)  # 4 m/s for 20 s: the tracker holds it exactly
    assert record["route_completion"] == pytest.approx(80.0, abs=1e-6)
    assert record["driving_score"] == pytest.approx(80.0, abs=1e-6)
    assert record["ttc_violations"] == 0 and record["ttc_windows"] == 31 and record["comfort_violations"] == 0


def test_an_ego_that_rams_the_car_ahead_collides_at_fault_at_the_step_the_boxes_meet():
    world = straight_world(speed=8.0)
    ego_x = START * DT * 8.0
    gap = 10.2  # front bumper to rear bumper; closing at 5 m/s the boxes meet after 2.04 s
    episode, record = run(world, ScriptedTraffic([(ego_x + FRONT + gap + 2.25, 0.0, 3.0)]))
    assert episode.termination == "collision"
    [event] = [e for e in episode.events if e["kind"] == "collision"]
    assert event["time"] == pytest.approx(2.1) and event["at_fault"] and event["agent"] == "vehicle"
    assert record["at_fault_collisions"] == {"pedestrian": 0, "vehicle": 1, "parked": 0}
    completion = record["route_completion"] / 100.0
    assert completion == pytest.approx(2.1 / 20.0, abs=1e-6)  # 2.1 s of the expert's 20 at its speed
    assert record["driving_score"] == pytest.approx(100.0 * completion * 0.6)


def test_a_car_that_runs_into_the_stopped_ego_is_not_the_egos_fault():
    world = straight_world(speed=0.0)
    ego_x = 0.0
    behind = ego_x + 1.4 - 2.4 - 2.25 - 3.0  # its front bumper 3 m behind the ego's rear bumper, closing at 4 m/s
    episode, record = run(world, ScriptedTraffic([(behind, 0.0, 4.0)]), seconds=5.0)
    [event] = [e for e in episode.events if e["kind"] == "collision"]
    assert episode.termination == "collision" and not event["at_fault"]
    assert record["at_fault_collisions"] == {"pedestrian": 0, "vehicle": 0, "parked": 0}
    assert record["driving_score"] == pytest.approx(100.0 * record["route_completion"] / 100.0)


def test_an_ego_that_drives_off_the_road_leaves_it_at_the_step_its_front_passes_the_allowance():
    world = straight_world(speed=5.0, road_end=60.0)
    episode, record = run(world, ScriptedTraffic([]))
    x0 = START * DT * 5.0
    expected = int(np.floor((60.0 + driving.OFF_ROAD_TOLERANCE - x0 - FRONT) / 0.5)) + 1  # first step beyond it
    assert episode.termination == "off_road"
    assert record["off_road_time"] == pytest.approx(expected * DT)
    assert record["driving_score"] == pytest.approx(record["route_completion"] * driving.OFF_ROAD_PENALTY)


def test_an_ego_that_enters_a_junction_without_its_grant_runs_a_red_light_once():
    world = straight_world(speed=5.0)
    episode, record = run(world, ScriptedTraffic([], red=(50.0, 0.0)))
    x0 = START * DT * 5.0
    expected = int(np.floor((50.0 + driving.RED_LIGHT_MARGIN - x0 - FRONT) / 0.5)) + 1
    assert record["red_light_times"] == [pytest.approx(expected * DT)]
    assert episode.termination == "time_limit"
    assert record["driving_score"] == pytest.approx(100.0 * driving.RED_LIGHT_PENALTY, abs=1e-6)


def test_a_parked_car_counts_as_standing_and_its_penalty_is_the_parked_one():
    world = straight_world(speed=6.0)
    ego_x = START * DT * 6.0
    episode, record = run(world, ScriptedTraffic([(ego_x + FRONT + 5.0 + 2.25, 0.0, 0.0)], types=(PARKED,)))
    assert record["at_fault_collisions"]["parked"] == 1
    assert record["driving_score"] == pytest.approx(record["route_completion"] * 0.65)


# ------------------------------------------------------------------------------------------ the world's traffic


def _taken_over(world: WorldConfig) -> tuple[ReactiveSimulator, object]:
    """The tiny world's first train scene, warmed up, its ego handed over, and its fastest vehicle."""
    _, simulator = scene_simulator(world, 0, "train", 0, 0, ReactiveSimulator)
    simulator.warm_up()
    simulator.take_over()
    others = [v for v in simulator.vehicles if not v.is_ego]
    return simulator, max(others, key=lambda v: v.v)


def _speed_after(world: WorldConfig, cut_in: bool, steps: int = 15) -> float:
    simulator, car = _taken_over(world)
    if cut_in:  # the ego appears 14 m ahead of the car in its lane, slower than it
        x, y, yaw = car.path.pose(car.s + 14.0)
        simulator.place_ego(np.array([x - 1.4 * np.cos(yaw), y - 1.4 * np.sin(yaw), yaw, 1.0, 0.0]))
    else:  # far away
        simulator.place_ego(np.array([1e4, 1e4, 0.0, 0.0, 0.0]))
    for _ in range(steps):
        simulator.step()
    return car.v


def test_reactive_traffic_brakes_for_an_ego_that_cuts_in_and_log_traffic_does_not(tiny_dataset):
    root, manifest = tiny_dataset
    world = config_from_dict(manifest["world"], WorldConfig)
    simulator, car = _taken_over(world)
    assert car.v > 3.0, "the scene needs a moving car to cut in front of"
    undisturbed, braked = _speed_after(world, cut_in=False), _speed_after(world, cut_in=True)
    assert braked < undisturbed - 1.5, (braked, undisturbed)
    log = dict(np.load(root / "train" / "scene_00000" / "log.npz"))
    replay, moved = LogTraffic(log, 5), LogTraffic(log, 5)
    for _ in range(15):
        replay.advance(np.array([1e4, 1e4, 0.0, 0.0, 0.0]))
        moved.advance(np.array([0.0, 0.0, 0.0, 1.0, 0.0]))
    assert np.array_equal(replay.frame().boxes, moved.frame().boxes)


def test_the_reactive_world_rerun_meets_the_stored_log_and_the_expert_follows_its_log(tiny_dataset):
    root, _ = tiny_dataset
    config = Config()
    dataset = SyntheticDataset(root, "val", config.data)
    world = SceneWorld.from_dataset(dataset, 0)
    options = DriveOptions(seconds=4.0, traffic="reactive")
    traffic = open_traffic(dataset, 0, world, options)  # refuses a re-run that misses the log at its first step
    episode = drive_episode(world, evaluate.expert, config, options, traffic)
    logged = world.log["ego"][START : START + len(episode.states)]
    # NavSim's LQR tracks the plan's speed, not its position: the tracked expert lags or leads its log by up
    # to ~2 m over 20 s on the test split (results/closed_loop/closed_loop.md); over these 4 s, 0.77 m at most
    assert np.hypot(*(episode.states[:, :2] - logged[:, :2]).T).max() < 1.0
    assert episode.termination == "time_limit" and not [e for e in episode.events if e["kind"] == "collision"]


def test_the_same_planner_scenes_and_world_give_the_same_episodes_bit_for_bit(tiny_dataset):
    import torch

    from dynflowdrive.model.planner import build_planner

    root, _ = tiny_dataset
    config = Config()
    torch.manual_seed(0)
    planner = build_planner(config.model, config.data.num_future).eval()
    dataset = SyntheticDataset(root, "val", config.data)
    options = DriveOptions(seconds=3.0, traffic="reactive")
    kept_attempt.cache_clear()  # the first drive searches the kept attempt, the second reads it from the cache
    first = drive(dataset, planner.plan, config, options, None, progress=False)
    second = drive(dataset, planner.plan, config, options, None, progress=False)
    assert first[0] == second[0]
    assert all(np.array_equal(a.states, b.states) for a, b in zip(first[1], second[1], strict=True))


def test_drive_writes_a_record_per_scene_a_summary_and_videos(tiny_dataset, tmp_path, capsys):
    root, _ = tiny_dataset
    out = tmp_path / "drive"
    args = ["drive", "--planner", "constant_velocity", "--data", str(root), "--split", "val", "--seconds", "4",
            "--traffic", "log", "--out", str(out), "--video", "--quiet"]
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    scene = json.loads((out / "scenes" / "scene_00000.json").read_text())
    assert summary["format"] == scene["format"] == "dynflowdrive-drive-v1" and summary["episodes"] == 1
    assert summary["driving_score"] == pytest.approx(scene["driving_score"])
    assert summary["km"] == pytest.approx(scene["distance_m"] / 1000.0)
    frames = int(np.ceil(round(scene["seconds_driven"] / DT) / 5))
    from PIL import Image

    with Image.open(out / "videos" / "scene_00000.gif") as gif:
        assert gif.n_frames == frames
    assert "in the loop on" in capsys.readouterr().out
    assert main(args) == 0  # its own folder is written again
