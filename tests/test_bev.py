"""The BEV world state (data/bev.py): the raster of a hand-built scene, and what it says of a trajectory."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dynflowdrive.data.bev import CHANNELS, BevSpec, bev_from_scene, pooled
from dynflowdrive.model.bev_world_model import footprints, step_safety
from tests.test_pdm import straight_scene

SPEC = BevSpec()  # 8 m behind to 64 m ahead, 16 m each side, 1 m cells, 0 to 4 s at 2 Hz
DRIVABLE, BOUNDARY, VEHICLE, PEDESTRIAN = (CHANNELS.index(name) for name in CHANNELS)


def cell_centres_of(mask: np.ndarray) -> np.ndarray:
    """(n, 2) the ego-frame centres of the cells set in an (H, W) mask."""
    return SPEC.centres()[mask > 0.5]


def test_the_map_layers_are_the_road_and_its_lane_boundaries_in_the_ego_frame():
    bev = bev_from_scene(straight_scene())
    assert bev.shape == (9, 4, 72, 32) and bev.dtype == np.float32
    # the road is 7.5 m wide around y = 0: the 8 cells whose centres lie within |y| < 3.75, on every row
    road = cell_centres_of(bev[0, DRIVABLE])
    assert set(np.round(np.unique(road[:, 1]), 2)) == {-3.5, -2.5, -1.5, -0.5, 0.5, 1.5, 2.5, 3.5}
    assert len(road) == 72 * 8
    # the lane's boundaries at y = +-1.75 lie within half a cell of the centres at y = +-1.5 only
    assert set(np.round(np.unique(cell_centres_of(bev[0, BOUNDARY])[:, 1]), 2)) == {-1.5, 1.5}
    assert np.array_equal(bev[0, :2], bev[8, :2])  # the map does not move


def test_road_users_are_their_boxes_at_each_step_and_pedestrians_have_their_own_layer():
    car = (20.0, 0.0, 0.0, 4.0, 2.0, 5.0, 0.0, False)  # 5 m/s ahead of the ego
    walker = (10.0, 6.0, 0.0, 1.2, 1.2, 0.0, -1.0, False)  # crossing toward the road at 1 m/s
    scene = dataclasses.replace(straight_scene(agents=[car, walker]), agent_class=np.array([0, 1]))
    bev = bev_from_scene(scene)
    for k in range(SPEC.steps):
        occupied = cell_centres_of(bev[k, VEHICLE])
        assert len(occupied) > 0 and np.allclose(occupied.mean(axis=0), [20.0 + 2.5 * k, 0.0]), k
        assert np.abs(occupied[:, 0] - (20 + 2.5 * k)).max() <= 2.0 and np.abs(occupied[:, 1]).max() <= 1.0
        person = cell_centres_of(bev[k, PEDESTRIAN])
        assert np.allclose(person.mean(axis=0), [10.0, 6.0 - 0.5 * k]), k
    assert bev[:, VEHICLE].sum() > 0 and not (bev[:, VEHICLE] * bev[:, PEDESTRIAN]).any()


def test_a_reactive_simulation_s_boxes_replace_the_logged_ones():
    car = (20.0, 0.0, 0.0, 4.0, 2.0, 5.0, 0.0, False)
    scene = straight_scene(agents=[car])
    stopped = np.repeat(scene.agent_boxes[:1], len(scene.agent_boxes), axis=0)  # the car waits where it was
    bev = bev_from_scene(scene, agent_boxes=stopped, agent_present=scene.agent_present)
    assert all(np.allclose(cell_centres_of(bev[k, VEHICLE]).mean(axis=0), [20.0, 0.0]) for k in range(SPEC.steps))


def trajectory_safety(bev: np.ndarray, trajectory: np.ndarray, pool: int = 1) -> dict[str, np.ndarray]:
    """step_safety of one trajectory (8, 3) on a logged raster (K + 1, C, H, W), per future step."""
    future = torch.from_numpy(pooled(bev, pool)[1:])
    reading = step_safety(future, torch.from_numpy(trajectory).float(), SPEC, pool).numpy()
    return {"collision": reading[:, 0], "off_road": reading[:, 1]}


def test_the_safety_reading_sees_a_collision_and_leaving_the_road():
    stopped_car = (25.0, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)
    bev = bev_from_scene(straight_scene(agents=[stopped_car]))
    times = 0.5 * np.arange(1, 9)
    into_the_car = np.stack([10.0 * times, np.zeros(8), np.zeros(8)], axis=1)  # 10 m/s along the lane
    reading = trajectory_safety(bev, into_the_car)
    # the ego's front reaches the car's rear (22.75 m) once the rear axle passes about 19 m, at 2 s; replayed,
    # the plan drives through the car and is clear of it again from 3 s on
    assert (reading["collision"][:3] == 0).all() and (reading["collision"][3:5] > 0).all()
    assert (reading["collision"][5:] == 0).all()
    assert (reading["off_road"] == 0).all()
    off = np.stack([5.0 * times, 2.0 * times, np.full(8, 0.38)], axis=1)  # drifting left, off the road
    reading = trajectory_safety(bev_from_scene(straight_scene()), off)
    assert reading["off_road"][0] == 0 and reading["off_road"][-1] == 1.0
    assert np.all(np.diff(reading["off_road"]) >= 0) and (reading["collision"] == 0).all()


def test_a_pooled_raster_reads_the_same_danger_and_footprints_hold_the_whole_box():
    stopped_car = (25.0, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, False)
    bev = bev_from_scene(straight_scene(agents=[stopped_car]))
    assert pooled(bev, 2).shape == (9, 4, 36, 16)
    np.testing.assert_allclose(pooled(bev, 2).mean(axis=(-2, -1)), bev.mean(axis=(-2, -1)), rtol=1e-6)
    times = 0.5 * np.arange(1, 9)
    into_the_car = np.stack([10.0 * times, np.zeros(8), np.zeros(8)], axis=1)
    coarse = trajectory_safety(bev, into_the_car, pool=2)
    assert (coarse["collision"][:2] == 0).all() and (coarse["collision"][3:5] > 0).all()
    prints = footprints(torch.from_numpy(into_the_car).float(), SPEC, 2)  # (8, 36, 16)
    torch.testing.assert_close(prints.sum(dim=(-2, -1)), torch.ones(8))  # every point of the box is inside
    rows = prints.sum(-1).argmax(-1)  # the row of the box's centre moves 5 m (2.5 cells of 2 m) a step
    assert (rows.diff() >= 2).all() and (rows.diff() <= 3).all()


def test_a_horizon_beyond_the_scene_and_a_spec_without_cells_are_errors():
    with pytest.raises(ValueError, match="needs frame 60; the scene has 51"):
        bev_from_scene(straight_scene(), BevSpec(horizon=6.0))
    with pytest.raises(ValueError, match="BevSpec needs cell > 0"):
        BevSpec(cell=0.0)
    with pytest.raises(ValueError, match="does not pool by 5"):
        pooled(bev_from_scene(straight_scene()), 5)
