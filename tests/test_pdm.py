"""The NavSim v1.1 PDM score (metrics/pdm.py, pdm_sim.py, pdm_reference.py) on cases known on paper.

Most scenes are hand-made: a straight one-lane road along +x (lane |y| < 1.75 m, 2 m shoulders, so the
drivable area is |y| < 3.75 m), the ego's rear axle at the origin heading +x, road users that keep a
constant velocity. Ego footprint: 5.176 x 2.297 m, centre 1.461 m ahead of the rear axle, so its front
bumper is 4.049 m ahead of the rear axle.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import shapely

from dynflowdrive.data.synthetic import logs
from dynflowdrive.metrics import pdm, pdm_reference
from dynflowdrive.metrics import pdm_sim as sim
from tests.fakes import constant_velocity_trajectory, expert_trajectory, score_trajectories

ROAD = shapely.box(-60.0, -3.75, 400.0, 3.75)
LANE = shapely.box(-60.0, -1.75, 400.0, 1.75)
TIMES = 0.5 * np.arange(1, 9)  # the 8 waypoint times


def straight_scene(speed: float = 10.0, agents: list[tuple] = (), speed_limit: float = 10.0,
                   drivable: tuple = (ROAD,), lanes: tuple = (LANE,)) -> pdm.PDMScene:
    """A straight road; agents are (x, y, yaw, length, width, vx, vy, static) at t = 0, moving uniformly."""
    t = np.arange(pdm.NUM_FRAMES) * sim.DT
    rows = np.array([a[:7] for a in agents], dtype=np.float64).reshape(-1, 7)
    boxes = np.repeat(rows[None, :, :5], pdm.NUM_FRAMES, axis=0)
    boxes[..., 0] += t[:, None] * rows[:, 5]
    boxes[..., 1] += t[:, None] * rows[:, 6]
    return pdm.PDMScene(
        ego_pose=np.zeros(3), ego_velocity=np.array([speed, 0.0]), ego_acceleration=np.zeros(2),
        agent_boxes=boxes, agent_velocity=np.repeat(rows[None, :, 5:7], pdm.NUM_FRAMES, axis=0),
        agent_present=np.ones((pdm.NUM_FRAMES, len(rows)), bool),
        agent_static=np.array([bool(a[7]) for a in agents], bool), drivable_area=tuple(drivable),
        lanes=tuple(lanes), route_lanes=np.ones(len(lanes), bool), intersections=(),
        centreline=np.array([[-60.0, 0.0], [400.0, 0.0]]), speed_limit=speed_limit)


def constant_speed(speed: float, y: float = 0.0) -> np.ndarray:
    """(1, 8, 3) straight along x at ``speed``, lateral offset ``y``."""
    return np.stack([speed * TIMES, np.full(8, y), np.zeros(8)], axis=1)[None]


def braking(speed: float, decel: float) -> np.ndarray:
    """(1, 8, 3) straight, braking at ``decel`` m/s^2 until standstill."""
    t = np.minimum(TIMES, speed / decel)
    return np.stack([speed * t - 0.5 * decel * t**2, np.zeros(8), np.zeros(8)], axis=1)[None]


def test_free_road_at_constant_speed_scores_one():
    scene = straight_scene(speed=10.0, speed_limit=10.0)
    scores = score_trajectories(scene, constant_speed(10.0))
    for key in ("nc", "dac", "ddc", "ttc", "c"):
        assert getattr(scores, key)[0] == 1.0, key
    # the reference (IDM at the 10 m/s limit, braking for 0.1 s at its first step) drives a little under 40 m,
    # so the plan's own 40 m are the batch's best: EP = 40 / 40
    assert scores.progress[0] == pytest.approx(40.0, abs=1e-6)
    assert 39.5 < scores.reference_progress < 40.0
    assert scores.ep[0] == 1.0 and scores.pdms[0] == 1.0


def test_driving_into_a_static_object_gives_half():
    barrier = (20.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, True)
    scores = score_trajectories(straight_scene(agents=[barrier]), constant_speed(10.0))
    assert scores.nc[0] == 0.5


def test_driving_into_a_stopped_car_gives_zero():
    car = (25.0, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)
    scores = score_trajectories(straight_scene(agents=[car]), constant_speed(10.0))
    assert scores.nc[0] == 0.0 and scores.pdms[0] == 0.0 and scores.ep[0] == 0.0


def test_collisions_the_ego_is_not_at_fault_for_are_ignored():
    rear_ender = (-8.0, 0.0, 0.0, 4.5, 1.9, 15.0, 0.0, False)  # hits the ego's back at 15 m/s
    overtaker = (1.0, 2.0, 0.0, 4.5, 1.9, 12.0, 0.0, False)  # grazes its left side by 0.1 m, then pulls ahead
    scores = score_trajectories(straight_scene(agents=[rear_ender]), constant_speed(10.0))
    assert scores.nc[0] == 1.0
    scores = score_trajectories(straight_scene(agents=[overtaker]), constant_speed(10.0))
    assert scores.nc[0] == 1.0  # lateral, and the ego is in one lane on the road
    # the same hit while the ego straddles two lanes is its fault
    two_lanes = (shapely.box(-60.0, -1.75, 400.0, 1.0), shapely.box(-60.0, 1.0, 400.0, 3.75))
    scores = score_trajectories(straight_scene(agents=[overtaker], lanes=two_lanes), constant_speed(10.0))
    assert scores.nc[0] == 0.0


def test_one_corner_off_the_road_fails_dac():
    _, corners = sim.ego_footprint(np.zeros((1, 7)))
    fl = corners[0, 0]  # (4.049, 1.1485)
    np.testing.assert_allclose(fl, [4.049, 1.1485])
    notch = ROAD.difference(shapely.box(fl[0] - 0.1, fl[1] - 0.1, fl[0] + 0.1, fl[1] + 0.1))
    standstill = np.zeros((1, 8, 3))
    assert score_trajectories(straight_scene(speed=0.0), standstill).dac[0] == 1.0
    assert score_trajectories(straight_scene(speed=0.0, drivable=(notch,)), standstill).dac[0] == 0.0
    # per corner: corners in two abutting polygons are on the road (a whole-box test would say no)
    halves = (shapely.box(-60.0, -3.75, 2.0, 3.75), shapely.box(2.0, -3.75, 400.0, 3.75))
    assert score_trajectories(straight_scene(speed=0.0, drivable=halves), standstill).dac[0] == 1.0
    # driving onto the verge: 3.0 m left puts the left corners at y = 4.15 > 3.75
    assert score_trajectories(straight_scene(), constant_speed(10.0, y=3.0)).dac[0] == 0.0


def test_standing_still_gets_full_progress_by_the_5m_rule():
    car = (8.0, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)  # its rear is 1.7 m ahead of the ego's front
    scores = score_trajectories(straight_scene(speed=0.0, agents=[car]), np.zeros((1, 8, 3)))
    assert scores.reference_progress < pdm.PROGRESS_THRESHOLD  # the IDM reference creeps up to the car
    assert scores.ep[0] == 1.0 and scores.nc[0] == 1.0 and scores.ttc[0] == 1.0
    assert scores.pdms[0] == 1.0


def test_normalised_progress_on_hand_values():
    progress = np.array([30.0, 30.0, 4.0, 4.0, 12.0])
    multiplier = np.array([1.0, 0.5, 1.0, 0.0, 0.0])
    best = np.maximum(progress * multiplier, np.array([40.0, 40.0, 3.0, 3.0, 3.0]))
    np.testing.assert_allclose(pdm.normalised_progress(progress, multiplier, best), [0.75, 0.375, 1.0, 0.0, 0.0])


def test_ego_progress_is_relative_to_the_reference():
    scene = straight_scene(speed=10.0, speed_limit=10.0)
    reference = pdm_reference.reference_trajectory(scene)
    slow = braking(10.0, 1.25)  # 40 - 0.5 * 1.25 * 16 = 30 m of rear-axle travel
    scores = score_trajectories(scene, np.concatenate([constant_speed(10.0), slow]), reference)
    np.testing.assert_allclose(scores.ep, np.minimum(scores.progress / scores.reference_progress, 1.0))
    assert scores.ep[0] == 1.0 and 0.7 < scores.ep[1] < 0.8
    # going faster than the reference is not rewarded beyond 1
    fast = score_trajectories(straight_scene(speed=12.0, speed_limit=10.0), constant_speed(12.0))
    assert fast.ep[0] == 1.0 and fast.progress[0] > fast.reference_progress


def test_ttc_fires_for_a_projection_into_a_stopped_car():
    # the ego's front reaches 44.05 m at 4 s; projected 0.6-0.9 s ahead at 10 m/s it reaches 50-53 m
    near = (50.3, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)  # rear at 48.05 m: only the projections touch it
    far = (57.3, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)  # rear at 55.05 m: out of reach
    scores = score_trajectories(straight_scene(agents=[near]), constant_speed(10.0))
    assert scores.nc[0] == 1.0 and scores.ttc[0] == 0.0
    assert scores.pdms[0] == pytest.approx((5 * scores.ep[0] + 0 + 2) / 12)
    assert score_trajectories(straight_scene(agents=[far]), constant_speed(10.0)).ttc[0] == 1.0


def _sliding(v_x: float, v_y: float, agents: list[tuple]) -> pdm.PDMScene:
    """A straight-road scene whose ego starts with the logged ego-frame velocity (v_x, v_y)."""
    return dataclasses.replace(straight_scene(agents=agents), ego_velocity=np.array([v_x, v_y]))


def test_the_ego_is_stopped_at_t0_only_when_its_full_speed_is_below_the_threshold():
    # a parked car's box overlaps the ego's front at t = 0; the plan stands still, so v_x stays near 0.02 m/s
    car = (6.0, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)  # rear at 3.75 m, the ego's front bumper at 4.049 m
    standstill = np.zeros((1, 8, 3))
    # v_x = 0.02 m/s alone reads "stopped" (not at fault); with v_y = 1 m/s the ego moves: hitting a stopped
    # track is its fault (NavSim: hypot(v_x, v_y) > 0.05)
    assert score_trajectories(_sliding(0.02, 0.0, [car]), standstill).nc[0] == 1.0
    assert score_trajectories(_sliding(0.02, 1.0, [car]), standstill).nc[0] == 0.0
    assert pdm.ego_speed(np.zeros((1, 3, 7)), np.array([0.02, 1.0]))[0].tolist() == [np.hypot(0.02, 1.0), 0, 0]


def test_ttc_projects_the_first_state_by_its_full_speed():
    # v_x = 0.004 m/s is below TTC's 5e-3 threshold; the car's rear is 0.6 m ahead of the front bumper, which
    # only a projection at 1 m/s for 0.6-0.9 s reaches
    car = (6.9, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)
    standstill = np.zeros((1, 8, 3))
    slow = score_trajectories(_sliding(0.004, 0.0, [car]), standstill)
    assert slow.nc[0] == 1.0 and slow.ttc[0] == 1.0
    sliding = score_trajectories(_sliding(0.004, 1.0, [car]), standstill)
    assert sliding.nc[0] == 1.0 and sliding.ttc[0] == 0.0


# ------------------------------------------------------------------ the EP reference: NavSim's PDM-Closed
def test_idm_step_on_hand_values():
    # v = 10 at the 10 m/s target, a leader 30 m ahead at 5 m/s: s* = 1 + 1.5 * 10 + 10 * 5 / (2 sqrt(1.5 * 3))
    # = 27.7851 m, a = 1.5 (1 - 1 - (27.7851 / 30)^2) = -1.28669 m/s^2
    leader = np.array([[30.0, 5.0, 0.0], [1e9, 0.0, 0.0], [0.5, -10.0, 0.0]])
    progress, v = pdm_reference.idm_step(np.zeros(3), np.array([10.0, 8.0, 0.2]), leader, np.full(3, 10.0))
    np.testing.assert_allclose(progress, [1.0, 0.8, 0.02])  # advanced at the old speed
    # free road: a = 1.5 (1 - 0.8^10) = 1.33894, exponent 10 (4 would give 0.886); an oncoming leader 0.5 m
    # ahead: the gap floors at 1 m, s* = 1 + 0.3 + 0.2 * 10.2 / 4.2426 = 1.7808, a = 1.5 (1 - 1.7808^2) = -3.26
    # clips at -3, and the speed goes below 0
    np.testing.assert_allclose(v, [10.0 - 0.128669, 8.0 + 0.133894, 0.2 - 0.3], atol=1e-6)


def test_the_reference_brakes_at_its_first_step_and_then_sees_the_path_end():
    poses = pdm_reference.idm_proposals(straight_scene(speed=10.0), pdm_reference.forecast_scene(straight_scene()))
    full = poses[4]  # the centreline at the full limit
    # step 1 sees no leader yet (a 1 m gap): -3 m/s^2 for 0.1 s. From step 2 the path's end (x = 400, 410 m
    # along a path that starts 10 m behind the ego) stands ahead: gap 410 - 11 - 5.176 / 2 = 396.412 m,
    # s* = 1 + 1.5 * 9.7 + 9.7^2 / 4.2426 = 37.727 m, a = 1.5 (1 - 0.97^10 - (37.727 / 396.412)^2) = 0.38028
    np.testing.assert_allclose(full[:4, 0], [0.0, 1.0, 1.97, 1.97 + 0.1 * (9.7 + 0.1 * 0.380277)], atol=1e-6)
    np.testing.assert_allclose(full[:, 1:], 0.0, atol=1e-9)
    standing = pdm_reference.idm_proposals(straight_scene(speed=0.0), pdm_reference.forecast_scene(straight_scene()))
    # standing: s* = 1 m against the 1 m gap, a = 0 at step 1; free after: 1.5 m/s^2
    np.testing.assert_allclose(standing[4, :4, 0], [0.0, 0.0, 0.0, 0.015], atol=1e-6)


def test_the_first_pose_is_the_rear_axle_projected_on_each_path():
    scene = dataclasses.replace(straight_scene(), ego_pose=np.array([0.0, 0.5, 0.1]))
    poses = pdm_reference.idm_proposals(scene, pdm_reference.forecast_scene(scene))
    np.testing.assert_allclose(poses[::5, 0], [[0.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0]], atol=1e-9)


def _idm_oracle(v: float, gap_at, lead_speed: float, target: float = 10.0, steps: int = 4) -> np.ndarray:
    """Rear-axle x of the centreline proposal on the straight road, restated from NavSim's IDM by hand.

    ``gap_at(x, step)`` is the box-to-box distance from an ego whose rear axle is at x to the leader at
    forecast frame ``step``; the leader is refreshed at even steps from the pose of the step before.
    """
    x, out, lead = 0.0, [0.0], (0.0, 0.0)  # step 1: the all-zero leader
    for step in range(1, steps):
        if step % 2 == 0:
            lead = (x + gap_at(x, step), lead_speed)
        s_star = 1.0 + 1.5 * v + v * (v - lead[1]) / (2 * np.sqrt(4.5))
        a = np.clip(1.5 * (1 - (v / target) ** 10 - (s_star / max(lead[0] - x, 1.0)) ** 2), -3.0, 1.5)
        x, v = x + 0.1 * v, v + 0.1 * a
        out.append(x)
    return np.array(out)


def test_the_leader_gap_is_box_to_box_and_its_speed_follows_its_heading():
    front = sim.EGO_FRONT
    stopped = straight_scene(speed=10.0, agents=[(30.0, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)])  # rear at 27.75
    poses = pdm_reference.idm_proposals(stopped, pdm_reference.forecast_scene(stopped))
    np.testing.assert_allclose(poses[4, :4, 0], _idm_oracle(10.0, lambda x, step: 27.75 - x - front, 0.0), atol=1e-6)
    # oncoming at 5 m/s (heading pi): its speed along the ego's heading is -5, and it closes 1 m per 0.2 s map
    oncoming = straight_scene(speed=10.0, agents=[(30.0, 0.0, np.pi, 4.5, 1.9, -5.0, 0.0, False)])
    poses = pdm_reference.idm_proposals(oncoming, pdm_reference.forecast_scene(oncoming))
    expected = _idm_oracle(10.0, lambda x, step: 27.75 - 5.0 * 0.1 * step - x - front, -5.0)
    np.testing.assert_allclose(poses[4, :4, 0], expected, atol=1e-6)
    assert expected[3] - expected[2] < _idm_oracle(10.0, lambda x, step: 27.75 - x - front, 0.0)[3] - 1.97 + 1e-9


def test_leaders_are_looked_for_within_5_s_at_the_limit_only():
    free = straight_scene(speed=10.0)
    reference = pdm_reference.idm_proposals(free, pdm_reference.forecast_scene(free))
    # the corridor runs 10 m/s * 5 s = 50 m ahead of the rear axle, plus its square cap of half the ego's width
    far = straight_scene(speed=10.0, agents=[(53.5, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)])  # rear at 51.25 m
    near = straight_scene(speed=10.0, agents=[(52.5, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)])  # rear at 50.25 m
    np.testing.assert_array_equal(pdm_reference.idm_proposals(far, pdm_reference.forecast_scene(far)), reference)
    braked = pdm_reference.idm_proposals(near, pdm_reference.forecast_scene(near))
    assert (braked[4::5, -1, 0] < reference[4::5, -1, 0] - 5.0).all()  # the full-limit proposals yield to it


def test_the_forecast_follows_headings_in_0_2_s_steps_and_keeps_what_navsim_keeps():
    agents = [(20.0, 0.0, 0.0, 4.5, 1.9, 5.0, 1.0, False),  # its velocity points off its heading
              (20.0, 5.0, 0.0, 4.5, 1.9, -2.0, 0.0, False),  # reversing
              (1.0, 0.0, 0.0, 4.5, 1.9, 10.0, 0.0, False),  # overlaps the ego at t = 0
              (150.0, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)]  # beyond 100 m of the ego's centre
    forecast = pdm_reference.forecast_scene(straight_scene(agents=agents))
    assert forecast.agent_boxes.shape[1] == 2
    boxes = forecast.agent_boxes
    np.testing.assert_allclose(boxes[1, :, :2], boxes[0, :, :2])  # frame 1 holds frame 0's map
    np.testing.assert_allclose(boxes[2, :, :2] - boxes[0, :, :2], [[0.2 * np.hypot(5.0, 1.0), 0.0], [-0.4, 0.0]])
    np.testing.assert_allclose(boxes[3], boxes[2])
    crowd = straight_scene(agents=[(10.0 + i, 6.0, 0.0, 0.5, 0.5, 0.0, 0.0, False) for i in range(30)])
    crowd = dataclasses.replace(crowd, agent_class=np.ones(30, int))  # pedestrians: the nearest 25 only
    np.testing.assert_allclose(pdm_reference.forecast_scene(crowd).agent_boxes[0, :, 0], 10.0 + np.arange(25))


def test_a_red_connector_stops_the_reference_unless_the_ego_stands_inside_it():
    free = straight_scene(speed=10.0, speed_limit=10.0)
    red = dataclasses.replace(free, red_lights=(shapely.box(30.0, -1.75, 50.0, 1.75),))  # its entry 30 m ahead
    go, stop = pdm_reference.reference_trajectory(free), pdm_reference.reference_trajectory(red)
    assert go[-1, 0] > 39.5
    front = stop[:, 0] + sim.EGO_FRONT
    assert front.max() <= 30.0 and stop[-1, 0] < 27.0  # it halts in front of the connector
    assert np.diff(stop[:, 0]).min() >= -1e-9  # no reversing
    # the ego that stops there too now earns full progress; the one that runs the light still does
    halt = braking(10.0, 2.0)  # stops after 25 m of rear-axle travel, its front bumper 1 m short of the entry
    scores = score_trajectories(red, np.concatenate([halt, constant_speed(10.0)]))
    assert scores.reference_progress < 27.0
    assert scores.ep[0] > 0.95 and scores.ep[1] == 1.0
    assert score_trajectories(free, halt).ep[0] < 0.7
    inside = dataclasses.replace(free, red_lights=(shapely.box(-5.0, -2.0, 30.0, 2.0),))  # holds the whole ego box
    np.testing.assert_array_equal(pdm_reference.reference_trajectory(inside), go)
    touching = dataclasses.replace(free, red_lights=(shapely.box(3.0, -2.0, 30.0, 2.0),))  # under the front bumper
    assert pdm_reference.reference_trajectory(touching)[-1, 0] < 20.0  # distance 0: the IDM brakes hard


def test_the_scene_ego_box_decides_a_close_pass():
    # a parked car whose near side is 1.05 m from the ego's centreline: NavSim's 2.297 m wide box touches
    # it, the synthetic world's 1.9 m box passes with 0.1 m to spare
    parked = (20.0, -2.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)
    navsim = straight_scene(agents=[parked])
    synthetic = dataclasses.replace(navsim, ego_shape=sim.EgoShape(4.8, 1.9, 1.4))
    assert score_trajectories(navsim, constant_speed(10.0)).nc[0] == 0.0
    assert score_trajectories(synthetic, constant_speed(10.0)).nc[0] == 1.0
    assert synthetic.ego_shape.front == pytest.approx(3.8)


def test_harsh_brake_and_fast_yaw_fail_comfort():
    scene = straight_scene(speed=10.0)
    assert score_trajectories(scene, braking(10.0, 2.0)).c[0] == 1.0
    assert score_trajectories(scene, braking(10.0, 8.0)).c[0] == 0.0  # -8 m/s^2 < -4.05
    yaw_rate = 1.5  # rad/s > 0.95, at 5 m/s: a circle of 3.3 m radius, within the steering limit
    t = np.r_[0.0, TIMES]
    yaw = yaw_rate * t
    circle = np.stack([np.sin(yaw) * 5.0 / yaw_rate, (1 - np.cos(yaw)) * 5.0 / yaw_rate, yaw], axis=1)[1:]
    states = sim.simulate(sim.interpolate_waypoints(circle[None], np.zeros(3)), np.array([0, 0, 0, 5.0, 0, 0, 0]))
    assert pdm.comfort(states)[0] == 0.0


def test_comfort_bounds_are_strict_on_exact_signals():
    t = np.arange(41) * sim.DT
    states = np.zeros((6, 41, 7))
    states[:, :, sim.X] = 10.0 * t
    states[0, :, sim.YAW] = 0.94 * t  # a linear heading: the filtered yaw rate is exactly 0.94
    states[1, :, sim.YAW] = 0.96 * t
    states[2, :, sim.AX] = -4.0  # constant: no jerk
    states[3, :, sim.AX] = -4.1
    states[4, :, sim.AX] = 2.39
    states[5, :, sim.AX] = 2.40  # the bound itself fails: the bounds are strict
    np.testing.assert_array_equal(pdm.comfort(states), [1.0, 0.0, 1.0, 0.0, 1.0, 0.0])


def test_pdm_score_formula_and_aggregation():
    assert pdm.pdm_score(0.5, 1.0, 0.8, 1.0, 0.0) == pytest.approx(0.5 * (4.0 + 5.0 + 0.0) / 12)
    assert pdm.pdm_score(1.0, 1.0, 1.0, 1.0, 1.0, ddc=0.0) == 1.0  # DDC weighs 0 in v1.1
    assert pdm.pdm_score(1.0, 0.0, 1.0, 1.0, 1.0) == 0.0
    rows = [{"pdms": 1.0, "nc": 1.0, "dac": 1.0, "ddc": 1.0, "ttc": 1.0, "ep": 1.0, "c": 1.0},
            {"pdms": 0.0, "nc": 0.0, "dac": 1.0, "ddc": 1.0, "ttc": 0.0, "ep": 0.0, "c": 1.0}]
    result = pdm.aggregate_pdm(rows)
    assert result == {"pdms": 50.0, "nc": 50.0, "dac": 100.0, "ddc": 100.0, "ttc": 50.0, "ep": 50.0, "c": 100.0,
                      "version": "v1.1", "scenes": 2}
    # the mean of per-scene PDMS, not the formula on mean sub-scores (navsim #116)
    assert result["pdms"] != pytest.approx(100 * pdm.pdm_score(0.5, 1.0, 0.5, 0.5, 1.0))
    with pytest.raises(ValueError, match="at least one scene"):
        pdm.aggregate_pdm([])


def test_interpolation_keeps_the_waypoints_and_unwraps_heading():
    waypoints = np.zeros((1, 8, 3))
    waypoints[0, :, 0] = np.arange(1, 9)
    waypoints[0, :, 2] = np.pi - 0.1 + 0.05 * np.arange(1, 9)  # crosses +pi
    waypoints[0, :, 2] = sim.wrap(waypoints[0, :, 2])
    start = np.array([0.0, 0.0, np.pi - 0.1])
    poses = sim.interpolate_waypoints(waypoints, start)
    assert poses.shape == (1, 41, 3)
    np.testing.assert_allclose(poses[0, 0], start)
    np.testing.assert_allclose(poses[0, 5::5, 0], waypoints[0, :, 0])
    np.testing.assert_allclose(sim.wrap(poses[0, 5::5, 2] - waypoints[0, :, 2]), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.diff(poses[0, :, 2]), 0.01, atol=1e-12)  # no jump of 2 pi


def test_the_navsim_regulariser_is_minus_identity_with_one_last_plus_one():
    # NavSim's _make_banded_difference_matrix(n): zeros (n, n + 1), the +1 band at [:, 1:], then the -1 band at
    # [:, :-1] written over it; n = 4 rows for 5 accelerations
    banded = np.zeros((4, 5))
    banded[:, 1:] = np.eye(4)
    banded[:, :-1] = -np.eye(4)
    by_hand = np.array([[-1.0, 0, 0, 0, 0],
                        [0, -1.0, 0, 0, 0],
                        [0, 0, -1.0, 0, 0],
                        [0, 0, 0, -1.0, 1.0]])
    np.testing.assert_array_equal(banded, by_hand)
    np.testing.assert_array_equal(sim.acceleration_regulariser(5, "navsim"), by_hand)
    a = np.array([1.0, 2.0, 3.0, 5.0, 8.0])
    assert np.sum((by_hand @ a) ** 2) == 1 + 4 + 9 + (8 - 5) ** 2  # the accelerations, then one difference
    np.testing.assert_array_equal(sim.acceleration_regulariser(5, "jerk") @ a, [1.0, 1.0, 2.0, 3.0])


def test_the_two_regularisers_simulate_a_plan_that_accelerates_and_brakes_differently():
    t = np.arange(41) * sim.DT
    # constant acceleration: the jerk penalty is 0 there and its fit exact; NavSim's shrinks the accelerations
    accelerating = np.stack([5.0 * t + 0.5 * t**2, np.zeros(41), np.zeros(41)], axis=1)[None]
    np.testing.assert_allclose(sim.fit_velocity_profile(accelerating, "jerk")[0], 5.0 + t[:-1] + 0.05, atol=1e-9)
    assert np.abs(sim.fit_velocity_profile(accelerating, "navsim")[0] - (5.0 + t[:-1] + 0.05)).max() > 1e-3
    # 6 m/s up to 12 in 2 s, then braking to 4: tracked states part by centimetres
    speed = np.interp(np.arange(41) * sim.DT, [0.0, 2.0, 4.0], [6.0, 12.0, 4.0])
    x = np.r_[0.0, np.cumsum(speed[:-1] * sim.DT)]
    plan = np.stack([x, np.zeros(41), np.zeros(41)], axis=1)
    start = np.array([0, 0, 0, 6.0, 3.0, 0, 0])
    states = {kind: sim.simulate(sim.interpolate_waypoints(plan[5::5][None], plan[0]), start, kind)[0]
              for kind in sim.VELOCITY_REGULARISERS}
    gap = np.abs(states["navsim"][:, sim.X] - states["jerk"][:, sim.X]).max()
    assert 0.01 < gap < 0.5, gap


@pytest.mark.parametrize("regulariser", sim.VELOCITY_REGULARISERS)
def test_profile_fits_equal_the_regularised_least_squares(regulariser):
    rng = np.random.default_rng(0)
    yaw = np.cumsum(np.r_[0.0, rng.uniform(-0.02, 0.04, 40)])
    speed = 6.0 + np.cumsum(np.r_[0.0, rng.uniform(-0.1, 0.1, 39)])
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(np.stack([np.cos(yaw[:-1]), np.sin(yaw[:-1])], 1)
                                                 * (speed * sim.DT)[:, None], axis=0)])
    poses = np.column_stack([xy, yaw])[None]
    velocity = sim.fit_velocity_profile(poses, regulariser)
    curvature = sim.fit_curvature_profile(poses, velocity)
    # the same problems written directly in (initial value, rates) and solved by pseudo-inverse
    basis = np.zeros((40, 40))
    basis[:, 0] = 1.0
    basis[:, 1:] = sim.DT * np.tril(np.ones((40, 39)), k=-1)
    design = np.zeros((80, 40))
    design[0::2] = sim.DT * np.cos(yaw[:-1])[:, None] * basis
    design[1::2] = sim.DT * np.sin(yaw[:-1])[:, None] * basis
    if regulariser == "jerk":
        band = np.diff(np.eye(39), axis=0)
    else:  # NavSim's banded matrix: -I, and +1 in the last row's last column
        band = -np.eye(38, 39)
        band[-1, -1] = 1.0
    penalty = np.zeros((40, 40))
    penalty[1:, 1:] = sim.JERK_PENALTY * band.T @ band
    z = np.linalg.pinv(design.T @ design + penalty) @ design.T @ np.diff(xy, axis=0).reshape(-1)
    np.testing.assert_allclose(velocity[0], basis @ z, atol=1e-9)
    design = (velocity[0] * sim.DT)[:, None] * basis
    penalty = np.diag(np.r_[sim.INITIAL_CURVATURE_PENALTY, np.full(39, sim.CURVATURE_RATE_PENALTY)])
    w = np.linalg.pinv(design.T @ design + penalty) @ design.T @ np.diff(yaw)
    np.testing.assert_allclose(curvature[0], basis @ w, atol=1e-9)


def test_tracker_follows_feasible_trajectories():
    t = np.arange(41) * sim.DT
    # straight at constant speed: exact
    straight = np.stack([10.0 * t, np.zeros(41), np.zeros(41)], axis=1)
    states = sim.simulate(sim.interpolate_waypoints(straight[5::5][None], straight[0]),
                          np.array([0, 0, 0, 10.0, 0, 0, 0]))
    assert np.abs(states[0, :, :2] - straight[:, :2]).max() < 1e-9
    # constant acceleration 1 m/s^2 from 5 m/s: the 1 s look-ahead P controller lags by < 0.5 m
    accelerating = np.stack([5.0 * t + 0.5 * t**2, np.zeros(41), np.zeros(41)], axis=1)
    states = sim.simulate(sim.interpolate_waypoints(accelerating[5::5][None], accelerating[0]),
                          np.array([0, 0, 0, 5.0, 1.0, 0, 0]))
    assert np.abs(states[0, :, 0] - accelerating[:, 0]).max() < 0.5
    # 8 m/s into a 50 m radius left turn (1.3 m/s^2), curvature ramped up over 1 s: within 0.3 m, 0.05 rad
    curvature = np.clip(t, 0.0, 1.0) / 50.0
    yaw = np.r_[0.0, np.cumsum(curvature[:-1] * 8.0 * sim.DT)]
    xy = np.r_[[[0.0, 0.0]], np.cumsum(np.stack([np.cos(yaw[:-1]), np.sin(yaw[:-1])], 1) * 8.0 * sim.DT, axis=0)]
    curve = np.column_stack([xy, yaw])
    states = sim.simulate(sim.interpolate_waypoints(curve[5::5][None], curve[0]), np.array([0, 0, 0, 8.0, 0, 0, 0]))
    assert np.hypot(*(states[0, :, :2] - curve[:, :2]).T).max() < 0.3
    assert np.abs(sim.wrap(states[0, :, 2] - curve[:, 2])).max() < 0.05
    assert np.abs(states[0, :, sim.AY][1:]).max() == 0.0  # NavSim's bicycle: no lateral acceleration


def test_shapes_are_checked():
    scene = straight_scene()
    with pytest.raises(ValueError, match=r"trajectories must be \(N, 8, 3\), got \(8, 3\)"):
        score_trajectories(scene, np.zeros((8, 3)))
    with pytest.raises(ValueError, match="agent_present must be"):
        dataclasses.replace(scene, agent_present=np.ones((40, 0), bool))
    with pytest.raises(ValueError, match="red_lights must be polygons"):
        dataclasses.replace(scene, red_lights=(shapely.Point(30.0, 0.0),))
    one = straight_scene(agents=[(20.0, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)])
    with pytest.raises(ValueError, match=r"agent_class must be \(1,\) indices"):
        dataclasses.replace(one, agent_class=np.array([3]))


@pytest.fixture(scope="module")
def val_scene(tiny_dataset):
    root, _ = tiny_dataset
    folder = root / "val" / "scene_00000"
    with np.load(folder / "log.npz") as log:
        arrays = {key: log[key] for key in log.files}
    return arrays, json.loads((folder / "map.json").read_text())


def test_references_planned_in_parallel_equal_those_planned_one_by_one(default_subset):
    from dynflowdrive.data.synthetic.dataset import SyntheticDataset

    root = default_subset
    dataset = SyntheticDataset(root, "val")  # two scenes: one task on each of two processes
    metas = [dataset[i].meta for i in range(len(dataset))]
    serial = logs.SyntheticLogs(root)
    expected = [serial.scene_and_reference(meta)[1] for meta in metas]
    logs.SyntheticLogs._references.clear()
    parallel = logs.SyntheticLogs(root)
    assert parallel.prefetch(dataset, workers=2) == len(metas)
    assert parallel.prefetch(dataset, workers=2) == 0  # all there now
    for meta, reference in zip(metas, expected, strict=True):
        np.testing.assert_array_equal(parallel._references[parallel._key(meta["scene"], meta["keyframe"])], reference)
        np.testing.assert_array_equal(parallel.scene_and_reference(meta)[1], reference)


def test_expert_on_the_synthetic_world(val_scene):
    log, map_data = val_scene
    step = int(log["keyframe_steps"][2])
    scene = logs.build_scene_from_log(log, map_data, step)
    assert scene.agent_boxes.shape == (pdm.NUM_FRAMES, log["boxes"].shape[1], 5)
    assert scene.route_lanes.any() and len(scene.drivable_area) > 0
    expert = expert_trajectory(log, step)
    scores = score_trajectories(scene, np.stack([expert, constant_velocity_trajectory(scene)]))
    assert scores.nc[0] == 1.0 and scores.dac[0] == 1.0
    for key in pdm.SCORE_KEYS:
        values = getattr(scores, key)
        assert values.dtype == np.float64 and ((values >= 0) & (values <= 1)).all(), key
    # the last key frame needs road users past the log's end: they move on at constant velocity
    last = logs.build_scene_from_log(log, map_data, int(log["keyframe_steps"][-1]))
    assert last.agent_present[-1].sum() == log["present"][-1].sum()


def test_vectorised_scoring_equals_one_by_one(val_scene):
    log, map_data = val_scene
    step = int(log["keyframe_steps"][1])
    scene = logs.build_scene_from_log(log, map_data, step)
    expert = expert_trajectory(log, step)
    rng = np.random.default_rng(0)
    trajectories = np.concatenate([expert[None], constant_velocity_trajectory(scene)[None],
                                   expert[None] * rng.uniform(0.3, 1.6, (10, 1, 1))
                                   + rng.normal(0.0, 1.5, (10, 8, 3)) * [1.0, 1.0, 0.1]])
    reference = pdm_reference.reference_trajectory(scene)
    batch = score_trajectories(scene, trajectories, reference)
    for i, trajectory in enumerate(trajectories):
        single = score_trajectories(scene, trajectory[None], reference)
        for key in (*pdm.SCORE_KEYS, "progress"):
            assert getattr(single, key)[0] == getattr(batch, key)[i], (i, key)
    assert len(set(batch.pdms.round(6))) > 3  # the batch exercises different outcomes


def test_the_synthetic_log_keeps_the_ego_box_and_its_red_lights(default_subset):
    seen = 0
    for folder in sorted((default_subset / "train").iterdir()):
        with np.load(folder / "log.npz") as log:
            ego, red, shape = log["ego"], log["ego_red_light"], log["ego_shape"]
        np.testing.assert_allclose(shape, [4.8, 1.9, 1.4])
        waiting = np.nonzero(np.isfinite(red[:, 0]))[0]
        seen += len(waiting)
        heading = np.stack([np.cos(ego[waiting, 2]), np.sin(ego[waiting, 2])], axis=1)
        ahead = ((red[waiting] - ego[waiting, :2]) * heading).sum(axis=1) - 3.8  # stop line to front bumper
        assert (ahead > -0.5).all(), folder.name  # the ego never runs a red light
        assert (np.isnan(red) == np.isnan(red[:, :1])).all()
        if len(waiting):  # NavSim's red light: the route connector behind the stop line
            with np.load(folder / "log.npz") as log:
                arrays = {key: log[key] for key in log.files}
            road = logs.LogMap.from_dict(json.loads((folder / "map.json").read_text()))
            scene = logs.build_scene_from_log(arrays, road, int(waiting[0]))
            (light,) = scene.red_lights
            index = road.lane_polygons.index(light)
            assert road.lanes[index]["junction"] >= 0 and road.lanes[index]["id"] in road.route
            assert shapely.distance(light, shapely.Point(red[waiting[0]])) < 5.5  # 1 m, or 5 m before a crosswalk
            np.testing.assert_array_equal(scene.agent_class, np.where(arrays["types"] == 1, 1, 0))
    assert seen > 0  # some junction made the ego wait


def test_the_log_pedestrian_type_is_the_data_contract_s():
    from dynflowdrive.data.sample import AGENT_TYPES

    assert AGENT_TYPES[pdm.LOG_PEDESTRIAN] == pdm.AGENT_CLASSES[1] == "pedestrian"


def test_expert_scores_at_least_90_pdms_on_the_synthetic_val_set(default_subset):
    # Seeded reference (tests/conftest.py DEFAULT_SUBSET, seed 0: 2 val scenes, 80 key frames, the logged
    # 8 poses, NavSim's velocity fit and PDM-Closed): PDMS 93.98, NC 100, DAC 100, TTC 96.25, EP 90.80, C 96.25
    # (94.24, EP 91.42 with the jerk fit and the EP reference before it followed PDM-Closed's code).
    rows = []
    for folder in sorted((default_subset / "val").iterdir()):
        with np.load(folder / "log.npz") as log:
            arrays = {key: log[key] for key in log.files}
        map_data = json.loads((folder / "map.json").read_text())
        for step in arrays["keyframe_steps"]:
            scene = logs.build_scene_from_log(arrays, map_data, int(step))
            rows.append(score_trajectories(scene, expert_trajectory(arrays, int(step))[None]).row(0))
    result = pdm.aggregate_pdm(rows)
    assert result["scenes"] == 80
    assert result["pdms"] >= 90.0 and result["nc"] == 100.0 and result["dac"] == 100.0
    assert result["pdms"] == pytest.approx(93.98, abs=0.01)


def _expert_rows_of_val_scene(index: int) -> list[dict]:
    """The expert's PDM sub-scores at every key frame of val scene ``index`` of the default world (seed 0)."""
    from dynflowdrive.config import WorldConfig
    from dynflowdrive.data.synthetic.generate import log_arrays, simulate_scene
    from dynflowdrive.data.synthetic.world.roads import map_to_dict

    world = WorldConfig()
    keyframes = np.arange(world.num_keyframes) * world.keyframe_every
    road_map, log, _ = simulate_scene(world, 0, "val", index)
    arrays, road = log_arrays(log, keyframes), logs.LogMap.from_dict(map_to_dict(road_map))
    return [score_trajectories(logs.build_scene_from_log(arrays, road, int(step)),
                                   expert_trajectory(arrays, int(step))[None]).row(0) for step in keyframes]


def test_expert_pdms_on_the_first_default_val_scenes():
    # The first 8 of the 20 val scenes of the default world (seed 0: data/synthetic's val split), simulated
    # without rendering, 320 key frames, scored in two processes (the scenes are independent), with NavSim's
    # velocity fit and PDM-Closed (the defaults): PDMS 90.16 (NC 100, DAC 99.4, TTC 98.1, EP 79.77, C 98.4) on an
    # AMD EPYC; all 20 scenes give 89.28 (EP 80.55), which bench/RESULTS.md records (8 scenes keep CI's time).
    # NumPy's float64 sin, cos, exp, ... take other code paths (SVML) on AVX-512, their last bits differ,
    # and the traffic simulation carries such bits into other decisions, so the same seed gives the same world
    # on the same kind of CPU only (the jerk fit and the old reference gave 90.66 on all 20 here, 90.83 on an
    # Intel CPU with AVX-512).
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(2) as pool:
        rows = [row for scene in pool.map(_expert_rows_of_val_scene, range(8)) for row in scene]
    result = pdm.aggregate_pdm(rows)
    assert result["scenes"] == 320
    assert result["pdms"] == pytest.approx(90.16, abs=0.3) and result["ep"] == pytest.approx(79.77, abs=0.3)
