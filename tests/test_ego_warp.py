"""The ego-motion warp of the latent grid (model/ego_warp.py) and the flow's rollout from it (world_model.ego_warp).

Known answers: the warp to the pose at t is the identity; a turn by exactly one camera spacing of a ring moves the
sky (directions at infinity) one camera over; a forward move samples a ground cell where the numpy projection of
geometry/cameras.py sees the same ground point from t; a field that outputs nothing rolls out to the warp, of the
grid's cells or of the finer latent pooled afterwards (``warp_source: latent``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dynflowdrive.config import WorldModelConfig
from dynflowdrive.geometry.cameras import back_project, make_rig, project_points
from dynflowdrive.geometry.planar import local_to_world
from dynflowdrive.model.ego_warp import EgoMotionWarp
from dynflowdrive.model.flow_world_model import FlowWorldModel

GRID = (4, 7)
WIDTH = 5

pytestmark = pytest.mark.usefixtures("one_thread")


def _in_the_frame_at_t(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points (..., 3) of the ego frame at ``pose`` (x, y, yaw in the frame at t), in the frame at t."""
    xy = local_to_world(np.concatenate([points[..., :2], np.zeros_like(points[..., :1])], -1), pose)[..., :2]
    return np.concatenate([xy, points[..., 2:]], -1)


def test_the_warp_to_the_pose_at_t_is_the_identity():
    rig = make_rig("nuscenes", 64, 112)
    warp = EgoMotionWarp(rig)
    z = torch.randn(3, 6 * 28, WIDTH)
    assert torch.allclose(warp(z, torch.zeros(3, 3), GRID), z, atol=1e-5)  # float round-off of the round trip


def test_a_turn_by_one_camera_spacing_moves_the_sky_one_camera_over():
    # 8 ring cameras 45 degrees apart, level, with the same intrinsics: turned left by 45 degrees, a direction above
    # the horizon that camera v sees at the new pose is where camera v+1 (the next one to the left) saw it at t, at
    # the same cell (a camera that sees it nearer its centre may sample it instead)
    rig = make_rig("ring", 64, 112, num_cameras=8)
    warp = EgoMotionWarp(rig)
    z = torch.randn(1, 8 * 28, WIDTH)
    warped = warp(z, torch.tensor([[0.0, 0.0, np.pi / 4]]), GRID).reshape(8, 4, 7, WIDTH)
    cells = z.reshape(8, 4, 7, WIDTH)
    view, _, seen = warp.sources(torch.tensor([[0.0, 0.0, np.pi / 4]]), GRID)
    view = view.reshape(8, 4, 7)
    moved = 0
    for v in range(8):
        for column in range(7):
            for row in (0, 1):  # the rows above the horizon (the principal point is the image centre)
                if view[v, row, column] == (v + 1) % 8:
                    assert torch.allclose(warped[v, row, column], cells[(v + 1) % 8, row, column], atol=1e-4)
                    moved += 1
    assert seen.all() and moved >= 8 * 2 * 3


def test_a_forward_move_samples_the_ground_where_the_cameras_at_t_saw_it():
    rig = make_rig("nuscenes", 64, 112)
    warp = EgoMotionWarp(rig)
    pose = np.array([4.0, 0.5, 0.1])  # x, y, yaw at t + delta in the frame at t
    view, cell, seen = warp.sources(torch.tensor(pose[None], dtype=torch.float32), GRID)
    # the bottom row's cell centres hit the ground; trace them with the numpy geometry
    columns = np.arange(7) + 0.5
    uv = np.stack([columns * 112 / 7, np.full(7, 3.5 * 64 / 4)], -1)  # (7, 2) pixel centres of row 3
    origins, directions = back_project(rig, np.broadcast_to(uv, (6, 7, 2)))
    reach = -origins[:, None, 2:3] / directions[..., 2:3]
    ground = origins[:, None] + reach * directions  # (6, 7, 3) at t + delta
    at_t = _in_the_frame_at_t(ground, pose)
    checked = 0
    for v in range(6):
        pixels, _, visible = project_points(rig, at_t[v])  # (V, 7, 2), (V, 7)
        for column in range(7):
            index = (v * 4 + 3) * 7 + column
            if not visible[v, column]:
                continue
            assert view[0, index] == v and seen[0, index]  # its own camera still sees it, so it samples there
            expected = pixels[v, column] / np.array([112 / 7, 64 / 4]) - 0.5
            np.testing.assert_allclose(cell[0, index].numpy(), expected, atol=1e-3)
            checked += 1
    assert checked >= 12


def test_rollout_of_a_silent_field_ends_at_the_warp_and_the_switch_needs_the_grid():
    rig = make_rig("nuscenes", 64, 112)
    config = WorldModelConfig(kind="flow", features="grid", field="conv", grid=GRID, width=16, layers=1,
                              alpha=0.0, target="velocity", ego_warp=True)
    model = FlowWorldModel(config, WIDTH, 6 * 28, 6, EgoMotionWarp(rig), delta=3)
    torch.nn.init.zeros_(model.network.output.weight)
    torch.nn.init.zeros_(model.network.output.bias)
    z = torch.randn(2, 6 * 28, WIDTH)
    trajectories = torch.randn(2, 3, 6, 3) * torch.tensor([5.0, 1.0, 0.1])
    final = model.rollout(z, trajectories).final  # (B, M, Ns, D)
    poses = trajectories[:, :, 2].flatten(0, 1)  # the pose at t + delta, waypoint delta - 1
    expected = model.warp(z[:, None].expand(-1, 3, -1, -1).flatten(0, 1), poses, GRID)
    assert torch.allclose(final, expected.reshape(final.shape))
    assert not torch.allclose(final[:, 0], final[:, 1])  # two trajectories, two starts
    # warp_source latent: a 2x finer grid is warped, then averaged over each cell
    fine = torch.randn(2, 6, 8, 14, WIDTH)
    pooled = torch.nn.functional.avg_pool2d(fine.flatten(0, 1).permute(0, 3, 1, 2), 2)  # (B*V, D, 4, 7)
    coarse = pooled.flatten(2).transpose(1, 2).reshape(2, 6 * 28, WIDTH)
    standing = torch.zeros(2, 1, 6, 3)
    still = model.rollout(coarse, standing, model.condition(coarse, standing, fine)).final[:, 0]
    assert torch.allclose(still, coarse, atol=1e-5)  # at the pose at t, the pooled source itself
    moved = model.rollout(coarse, trajectories, model.condition(coarse, trajectories, fine)).final
    warped = model.warp(fine[:, None].expand(-1, 3, -1, -1, -1, -1).flatten(0, 1).flatten(1, 3), poses, (8, 14))
    cells = torch.nn.functional.avg_pool2d(warped.unflatten(1, (6, 8, 14)).flatten(0, 1).permute(0, 3, 1, 2), 2)
    assert torch.allclose(moved, cells.flatten(2).transpose(1, 2).reshape(moved.shape), atol=1e-5)
    plain = FlowWorldModel(dataclasses.replace(config, ego_warp=False), WIDTH, 6 * 28, 6)
    torch.nn.init.zeros_(plain.network.output.weight)
    torch.nn.init.zeros_(plain.network.output.bias)
    assert torch.equal(plain.rollout(z, trajectories).final, z[:, None].expand(-1, 3, -1, -1))
    with pytest.raises(ValueError, match=r"ego_warp needs features: grid .*features 'vae'"):
        WorldModelConfig(kind="flow", ego_warp=True)
    with pytest.raises(ValueError, match=r"data.delta must be in \[1, data.num_future=6\], got 7"):
        FlowWorldModel(config, WIDTH, 6 * 28, 6, EgoMotionWarp(rig), delta=7)
    with pytest.raises(ValueError, match=r"warp_source 'latent' needs ego_warp: true"):
        WorldModelConfig(kind="flow", features="grid", warp_source="latent")


def test_a_learned_inverse_depth_puts_a_cell_above_the_horizon_at_that_distance():
    # the head starts at zero (the flat world); with a bias of 1/15 m a ray above the horizon ends 15 m away instead
    # of at infinity, and the cameras at t see it where the numpy projection sees that point
    rig = make_rig("nuscenes", 64, 112)
    flat, learned = EgoMotionWarp(rig), EgoMotionWarp(rig, depth_width=WIDTH)
    z = torch.randn(1, 6 * 28, WIDTH)
    pose = np.array([4.0, 0.5, 0.1])
    poses = torch.tensor(pose[None], dtype=torch.float32)
    assert torch.allclose(learned(z, poses, GRID), flat(z, poses, GRID), atol=1e-4)
    torch.nn.init.constant_(learned.depth.bias, 1 / 15)
    with torch.no_grad():
        view, cell, _ = learned.sources(poses, GRID, learned.inverse_depth(z, GRID))
    uv = np.stack([(np.arange(7) + 0.5) * 112 / 7, np.full(7, 0.5 * 64 / 4)], -1)  # row 0, above the horizon
    origins, directions = back_project(rig, np.broadcast_to(uv, (6, 7, 2)))
    point = origins[:, None] + 15.0 * directions  # (6, 7, 3) at t + delta
    at_t = _in_the_frame_at_t(point, pose)
    _, flat_cell, _ = flat.sources(poses, GRID)
    checked = 0
    for v in range(6):
        pixels, _, visible = project_points(rig, at_t[v])
        for column in range(7):
            index = v * 28 + column
            if visible[v, column] and view[0, index] == v:
                expected = pixels[v, column] / np.array([112 / 7, 64 / 4]) - 0.5
                np.testing.assert_allclose(cell[0, index].numpy(), expected, atol=1e-3)
                assert not np.allclose(flat_cell[0, index].numpy(), expected, atol=0.05)  # infinity is elsewhere
                checked += 1
    assert checked >= 24, checked
    with pytest.raises(ValueError, match=r"warp_depth 'learned' needs ego_warp: true"):
        WorldModelConfig(kind="flow", features="grid", warp_depth="learned")


def test_the_inverse_depth_learns_through_the_sampling():
    # the target is the grid warped with every ray 20 m away; from the flat world, gradient descent on the head's
    # bias alone, through the bilinear weights, finds that inverse depth
    torch.manual_seed(0)
    rig = make_rig("ring", 64, 112, num_cameras=8)
    rows, columns = 8, 14
    column, row = torch.meshgrid(torch.arange(columns), torch.arange(rows), indexing="xy")
    smooth = torch.stack([torch.sin(column / 3.0 + view) + torch.cos(row / 2.0) for view in range(8)])  # (8, r, c)
    z = smooth.reshape(1, -1, 1).expand(-1, -1, WIDTH).contiguous()
    poses = torch.tensor([[3.0, 1.0, 0.2], [5.0, -0.5, -0.1]])
    teacher = EgoMotionWarp(rig, depth_width=WIDTH)
    torch.nn.init.constant_(teacher.depth.bias, 1 / 20)
    target = teacher(z.expand(2, -1, -1), poses, (rows, columns)).detach()
    student = EgoMotionWarp(rig, depth_width=WIDTH)
    student.depth.weight.requires_grad_(False)
    optimiser = torch.optim.Adam([student.depth.bias], lr=2e-3)
    for _ in range(150):
        optimiser.zero_grad()
        (student(z.expand(2, -1, -1), poses, (rows, columns)) - target).pow(2).mean().backward()
        optimiser.step()
    assert abs(student.depth.bias.item() - 1 / 20) < 0.01


def test_a_given_inverse_depth_replaces_the_flat_and_the_learned_one():
    rig = make_rig("nuscenes", 64, 112)
    flat, learned = EgoMotionWarp(rig), EgoMotionWarp(rig, depth_width=WIDTH)
    torch.nn.init.constant_(learned.depth.bias, 1 / 15)  # a head that would put every cell 15 m nearer
    z = torch.randn(2, 6 * 28, WIDTH)
    poses = torch.tensor([[4.0, 0.5, 0.1], [-1.0, 0.0, -0.2]])
    given = flat.flat_inverse_depth(GRID)[None].expand(2, -1)
    # the flat world's own inverse depth, given, is the flat warp, whatever the head would add
    torch.testing.assert_close(learned(z, poses, GRID, given), flat(z, poses, GRID), atol=1e-4, rtol=1e-4)
    # and the head's depth, given, is the learned warp
    torch.testing.assert_close(flat(z, poses, GRID, learned.inverse_depth(z, GRID)), learned(z, poses, GRID))
    assert not torch.allclose(learned(z, poses, GRID), flat(z, poses, GRID), atol=1e-2)


def test_a_warp_of_the_pixels_shows_the_ground_as_the_cameras_would_see_it_from_there():
    from dynflowdrive.data.synthetic.renderer import ROAD, GroundRaster, Renderer
    from dynflowdrive.model.ego_warp import PixelSource

    rig = make_rig("nuscenes", 64, 112)
    raster = np.zeros((400, 400), np.uint8)
    raster[180:220] = ROAD  # a road along x with offroad beside it, and 1 m offroad stripes across it every 4 m
    raster[180:220, (np.arange(400) // 4) % 4 == 0] = 0
    ground, renderer = GroundRaster(raster, (-50.0, -50.0), 0.25), Renderer(rig, supersample=2)
    nothing = (np.zeros((0, 7)), np.zeros((0, 3), np.uint8))
    at_t = torch.from_numpy(renderer.render(ground, np.zeros(3), *nothing))[None]  # (1, V, 3, H, W)
    pose = np.array([3.0, 0.5, 0.05])
    seen_there = renderer.render(ground, pose, *nothing).astype(np.float64)
    warp = EgoMotionWarp(rig)
    assert torch.equal(warp.warp_images(at_t, torch.zeros(1, 3)), at_t)  # to the pose at t: the frames themselves
    warped = warp.warp_images(at_t, torch.tensor(pose[None], dtype=torch.float32))[0].double().numpy()
    front = rig.names.index("CAM_FRONT")  # its lower half: the ground ahead, seen nearer the horizon at t
    near = np.s_[front, :, 40:, :]
    before = np.abs(at_t[0].double().numpy()[near] - seen_there[near]).mean()
    assert before > 4.0  # the move changes what the cameras see
    assert np.abs(warped[near] - seen_there[near]).mean() < 0.5 * before  # what is left is the bilinear blur
    # and the warped frames are nearest to the render from the pose they were warped to, not from one 0.3 m off
    error = {(dx, dy): np.abs(warped - renderer.render(ground, pose + np.array([dx, dy, 0.0]), *nothing)).mean()
             for dx in (-0.3, 0.0, 0.3) for dy in (-0.3, 0.0, 0.3)}
    assert min(error, key=error.get) == (0.0, 0.0), error
    # the flow's rollout from a silent field ends at what the world features read of the warped cameras
    config = WorldModelConfig(kind="flow", features="grid", field="conv", grid=GRID, width=16, layers=1,
                              alpha=0.0, target="velocity", ego_warp=True, warp_source="pixels")
    model = FlowWorldModel(config, WIDTH, 6 * 28, 6, warp, delta=3)
    torch.nn.init.zeros_(model.network.output.weight)
    torch.nn.init.zeros_(model.network.output.bias)

    def encode(frames: torch.Tensor) -> torch.Tensor:  # a stand-in reader: each cell's mean colour, padded to D
        cells = torch.nn.functional.adaptive_avg_pool2d(frames.flatten(0, 1).float(), GRID)  # (N*V, 3, 4, 7)
        tokens = cells.flatten(2).transpose(1, 2).reshape(len(frames), -1, 3)
        return torch.nn.functional.pad(tokens, (0, WIDTH - 3))

    images = at_t.expand(2, -1, -1, -1, -1)
    trajectories = torch.zeros(2, 2, 6, 3)
    trajectories[:, 1, 2] = torch.tensor(pose, dtype=torch.float32)  # mode 1 reaches the pose at t + delta
    z = encode(images)
    final = model.rollout(z, trajectories, model.condition(z, trajectories, PixelSource(images, encode))).final
    torch.testing.assert_close(final[:, 0], z)
    torch.testing.assert_close(final[:, 1], encode(torch.from_numpy(warped).round().to(torch.uint8)[None]).expand(
        2, -1, -1), atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match=r"warp_depth 'learned' reads latent cells; warp_source: pixels"):
        WorldModelConfig(kind="flow", features="grid", ego_warp=True, warp_source="pixels", warp_depth="learned")
