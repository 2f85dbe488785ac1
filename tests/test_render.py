"""Cameras, ray-casting renderer and LiDAR BEV: answers computed here from the geometry."""

from __future__ import annotations

import numpy as np
import pytest

from dynflowdrive.data.synthetic import renderer as renderer_module
from dynflowdrive.data.synthetic.lidar import LidarSensor, lidar_bev
from dynflowdrive.data.synthetic.renderer import (
    AMBIENT,
    DIFFUSE,
    FAR_DARKENING,
    HORIZON,
    OFFROAD,
    PALETTE,
    ROAD,
    SUN_DIRECTION,
    GroundRaster,
    Renderer,
    fog_weight,
)
from dynflowdrive.geometry.cameras import NEAR_PLANE, back_project, make_rig, project_points, scale_rig, tile_views

H, W = 64, 112
REAR = ("CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
MAGENTA = (220, 0, 220)  # no ground or sky colour has red and blue high with green near zero


def grass(size: int = 100, resolution: float = 1.0) -> GroundRaster:
    """An all-offroad raster centred on the world origin."""
    return GroundRaster(np.zeros((size, size), np.uint8), (-size * resolution / 2,) * 2, resolution)


def view(images: np.ndarray, name: str, rig) -> np.ndarray:
    """(H, W, 3) int image of camera ``name``."""
    return images[rig.names.index(name)].transpose(1, 2, 0).astype(np.int64)


def magenta_mask(image: np.ndarray) -> np.ndarray:
    """(H, W) pixels showing a MAGENTA box (any shade)."""
    return (image[..., 1] < 10) & (image[..., 0] > 30) & (np.abs(image[..., 0] - image[..., 2]) < 3)


def render_one(rig, boxes, colours, pose=(0.0, 0.0, 0.0), ground=None, supersample=1) -> np.ndarray:
    renderer = Renderer(rig, supersample=supersample)
    return renderer.render(
        ground or grass(), np.array(pose), np.array(boxes, float), np.array(colours, np.uint8)
    )


# ---------------------------------------------------------------- cameras


def test_presets_layout_and_intrinsics():
    rig = make_rig("nuscenes", H, W)
    assert len(rig.names) == 6 and set(REAR) <= set(rig.names)
    assert rig.intrinsics.shape == (6, 3, 3) and rig.intrinsics.dtype == np.float32
    assert rig.extrinsics.shape == (6, 4, 4) and rig.extrinsics.dtype == np.float32
    for v, name in enumerate(rig.names):
        fov = 110.0 if name == "CAM_BACK" else 70.0
        focal = (W / 2) / np.tan(np.radians(fov / 2))
        np.testing.assert_allclose(
            rig.intrinsics[v], [[focal, 0, W / 2], [0, focal, H / 2], [0, 0, 1]], rtol=1e-6
        )
        rotation = rig.extrinsics[v, :3, :3].astype(np.float64)
        np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-6)
        assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-6)
        np.testing.assert_allclose(rotation[:, 1], [0, 0, -1], atol=1e-7)  # level: image down is world down
    front = rig.extrinsics[rig.names.index("CAM_FRONT")]
    np.testing.assert_allclose(front[:3, 3], [1.70, 0.0, 1.51], atol=1e-6)
    np.testing.assert_allclose(front[:3, 2], [1, 0, 0], atol=1e-7)  # optical axis forward
    np.testing.assert_allclose(front[:3, 0], [0, -1, 0], atol=1e-7)  # image right is ego right (-y)
    left = rig.extrinsics[rig.names.index("CAM_FRONT_LEFT")]
    np.testing.assert_allclose(left[:3, 2], [np.cos(np.radians(55)), np.sin(np.radians(55)), 0], atol=1e-6)
    assert make_rig("front3", 16, 16).names == ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT")
    assert make_rig("front", 20, 30).names == ("CAM_FRONT",)


def test_bad_preset_and_size():
    with pytest.raises(ValueError, match="nuscenes, front3, front"):
        make_rig("surround", H, W)
    with pytest.raises(ValueError, match="at least 16x16"):
        make_rig("front", 8, 64)


def test_point_ahead_projects_to_centre_column_and_horizon_row():
    rig = make_rig("nuscenes", H, W)
    height, distance = 1.51, 10.0
    focal = (W / 2) / np.tan(np.radians(35.0))
    ground_point = np.array([[1.70 + distance, 0.0, 0.0]])  # on the road, straight ahead of CAM_FRONT
    uv, depth, visible = project_points(rig, ground_point)
    front = rig.names.index("CAM_FRONT")
    assert uv[front, 0, 0] == pytest.approx(W / 2, abs=1e-4)
    assert uv[front, 0, 1] == pytest.approx(H / 2 + focal * height / distance, abs=1e-4)
    assert depth[front, 0] == pytest.approx(distance, abs=1e-5)
    assert visible[front, 0]
    for name in REAR:
        assert not visible[rig.names.index(name), 0]


def test_point_behind_is_seen_only_by_rear_cameras():
    rig = make_rig("nuscenes", H, W)
    _, depth, visible = project_points(rig, np.array([[-12.0, 0.5, 1.0]]))
    seen = {name for v, name in enumerate(rig.names) if visible[v, 0]}
    assert "CAM_BACK" in seen and seen <= set(REAR)
    assert depth[rig.names.index("CAM_FRONT"), 0] < 0


def test_project_back_project_round_trip():
    rig = make_rig("nuscenes", 48, 80)
    rng = np.random.default_rng(0)
    points = rng.uniform([-30, -30, -1], [30, 30, 4], (500, 3))
    uv, depth, visible = project_points(rig, points)
    origins, directions = back_project(rig, np.nan_to_num(uv))
    for v in range(len(rig.names)):
        ahead = depth[v] > NEAR_PLANE
        through = origins[v] + depth[v, ahead, None] * directions[v, ahead]  # unit-depth rays
        np.testing.assert_allclose(through, points[ahead], atol=1e-6)
        inside = (uv[v, :, 0] >= 0) & (uv[v, :, 0] < 80) & (uv[v, :, 1] >= 0) & (uv[v, :, 1] < 48)
        np.testing.assert_array_equal(visible[v], ahead & inside)
    assert visible.any(axis=1).all()


def test_tile_views_layout():
    rig = make_rig("nuscenes", 16, 20)
    images = np.stack([np.full((3, 16, 20), 10 * (v + 1), np.uint8) for v in range(6)])
    tiled = tile_views(images, rig.names)
    assert tiled.shape == (32, 60, 3)
    assert tiled[0, 20, 0] == 10 * (rig.names.index("CAM_FRONT") + 1)  # top middle
    assert tiled[16, 0, 0] == 10 * (rig.names.index("CAM_BACK_LEFT") + 1)  # bottom left


# ---------------------------------------------------------------- renderer


def test_box_ahead_shows_its_shaded_colour_and_not_behind():
    rig = make_rig("nuscenes", H, W)
    pose = (30.0, -20.0, np.pi)  # the ego looks along world -x
    box = (30.0 - 12.0, -20.0, 0.0, 4.0, 2.0, 3.0, 0.3 + np.pi)  # 12 m ahead, near face 10 m ahead
    yaw = 0.3 + np.pi
    images = render_one(rig, [box], [MAGENTA], pose=pose)
    front = view(images, "CAM_FRONT", rig)
    # the central rays come straight back along world +x through the box's far-from-ego (+x) face
    world_normal = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    faces = [world_normal, -world_normal, np.array([-np.sin(yaw), np.cos(yaw), 0.0])]
    facing = max(faces, key=lambda n: n[0])  # the face whose normal points most towards the ego (+x world)
    lambert = max(0.0, float(facing @ SUN_DIRECTION))
    far = 1.0 - FAR_DARKENING * 12.0 / 120.0
    expected = np.rint(np.array(MAGENTA) * (AMBIENT + DIFFUSE * lambert) * far)
    centre = front[H // 2 - 1 : H // 2 + 1, W // 2 - 1 : W // 2 + 1].reshape(-1, 3)
    np.testing.assert_allclose(centre, np.broadcast_to(expected, centre.shape), atol=1)
    assert not magenta_mask(view(images, "CAM_BACK", rig)).any()


def test_box_behind_never_appears_in_front_camera():
    rig = make_rig("nuscenes", H, W)
    # directly behind CAM_FRONT: a naive projection (negative depth) would mirror it into the centre
    images = render_one(rig, [(-9.0, 0.0, 0.0, 4.0, 2.0, 2.5, 0.0)], [MAGENTA])
    for name in ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT"):
        assert not magenta_mask(view(images, name, rig)).any(), name
    assert magenta_mask(view(images, "CAM_BACK", rig)).sum() > 50


@pytest.mark.parametrize("near_first", [True, False])
def test_near_small_box_occludes_far_big_box(near_first):
    rig = make_rig("front", H, W)
    near = ((8.0, 0.5, 0.0, 1.0, 1.0, 1.2, 0.4), (250, 30, 30))
    far = ((20.0, 0.0, 0.0, 2.0, 8.0, 4.0, 0.0), (30, 30, 250))
    alone_near = render_one(rig, [near[0]], [near[1]])[0]
    alone_far = render_one(rig, [far[0]], [far[1]])[0]
    background = render_one(rig, [], [])[0]
    mask_near = (alone_near != background).any(0)
    mask_far = (alone_far != background).any(0)
    both = mask_near & mask_far
    assert both.sum() > 20 and (mask_far & ~mask_near).sum() > 100
    pair = [near, far] if near_first else [far, near]
    together = render_one(rig, [b for b, _ in pair], [c for _, c in pair])[0]
    np.testing.assert_array_equal(together[:, both], alone_near[:, both])
    np.testing.assert_array_equal(together[:, mask_far & ~mask_near], alone_far[:, mask_far & ~mask_near])


@pytest.mark.parametrize(
    "box",
    [
        (1.5, 2.6, 0.0, 7.0, 1.6, 2.2, 0.0),  # beside the car, from behind the rear axle to ahead of it
        (-1.0, 0.0, 2.5, 14.0, 8.0, 1.0, 0.0),  # an overhang above every camera, ahead and behind
    ],
)
def test_box_straddling_the_near_plane(box):
    box = np.array(box)
    rig = make_rig("nuscenes", 48, 80)
    images = render_one(rig, [box], [MAGENTA])
    pixel_centres = np.stack(np.meshgrid(np.arange(80) + 0.5, np.arange(48) + 0.5), -1).reshape(1, -1, 2)
    origins, directions = back_project(rig, np.repeat(pixel_centres, 6, axis=0))
    # a ray shows the box iff a point of it at depth > NEAR_PLANE lies inside. Sampled every <= 1.3 cm,
    # the box shrunk by 2 cm gives pixels that must show it, the box grown by 2 cm all pixels that may
    depths = np.arange(NEAR_PLANE + 0.005, 15.0, 0.01)
    lo = box[:3] - [box[3] / 2, box[4] / 2, 0]
    hi = box[:3] + [box[3] / 2, box[4] / 2, box[5]]
    for v, name in enumerate(rig.names):
        must, may = np.zeros(48 * 80, bool), np.zeros(48 * 80, bool)
        for chunk in np.array_split(np.arange(48 * 80), 8):
            points = origins[v] + depths[None, :, None] * directions[v, chunk, None]  # (n, D, 3)
            must[chunk] = ((points > lo + 0.02) & (points < hi - 0.02)).all(-1).any(-1)
            may[chunk] = ((points > lo - 0.02) & (points < hi + 0.02)).all(-1).any(-1)
        got = magenta_mask(view(images, name, rig))
        assert not (must & ~got.ravel()).any(), name
        assert not (got.ravel() & ~may).any(), name
        if name in ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_BACK_LEFT", "CAM_BACK"):
            assert got.sum() > 30, name
        if box[2] > 0:  # the part behind a camera never shows, e.g. in the lower half, looking down
            assert not got[24:].any(), name
    if box[2] == 0:
        assert not magenta_mask(view(images, "CAM_FRONT", rig))[:, 40:].any()  # no fold-over to the right


def test_box_around_the_cameras_is_not_seen_from_inside():
    rig = make_rig("nuscenes", 32, 48)
    body = (1.4, 0.0, 0.0, 4.8, 2.0, 1.7, 0.0)  # encloses every camera: rays leave it, never enter
    car = (12.0, 0.0, 0.0, 4.5, 1.9, 1.5, 0.0)
    np.testing.assert_array_equal(
        render_one(rig, [body, car], [MAGENTA, (30, 200, 30)]), render_one(rig, [car], [(30, 200, 30)])
    )


def test_ground_shows_raster_classes():
    rig = make_rig("front", H, W)
    resolution, size = 0.25, 800
    classes = np.zeros((size, size), np.uint8)
    origin = (50.0, 100.0)
    classes[:, np.abs(origin[0] + (np.arange(size) + 0.5) * resolution - 120.0) < 2.0] = (
        ROAD  # strip x in [118, 122]
    )
    ground = GroundRaster(classes, origin, resolution)
    pose = np.array([120.0, 150.0, np.pi / 2])  # on the strip, looking along it (world +y)
    image = view(render_one(rig, [], [], pose=pose, ground=ground), "CAM_FRONT", rig)
    # ground hit of every pixel centre, from the pinhole model, then to the world
    focal = (W / 2) / np.tan(np.radians(35.0))
    cols, rows = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    below = rows > H / 2
    distance = 1.51 * focal / (rows - H / 2)  # along the optical axis
    lateral = -(cols - W / 2) / focal * distance  # ego +y (left)
    world_x = pose[0] - lateral  # ego x = world +y, ego y = world -x
    world_y = pose[1] + 1.70 + distance
    for cls, where in ((ROAD, np.abs(world_x - 120.0) < 1.7), (OFFROAD, np.abs(world_x - 120.0) > 2.3)):
        pick = below & where & (distance < 30.0) & (world_y < origin[1] + size * resolution)
        assert pick.sum() > 50
        ray_length = distance * np.sqrt(1 + ((cols - W / 2) ** 2 + (rows - H / 2) ** 2) / focal**2)
        fog = fog_weight(ray_length[pick], 120.0)[:, None]
        expected = (1 - fog) * PALETTE[cls] + fog * HORIZON
        np.testing.assert_allclose(image[pick], expected, atol=1.5)
    sky = image[: H // 2]
    assert (sky[..., 2] > sky[..., 0]).all()  # blue above the horizon


def test_supersample_is_block_mean_of_fine_render():
    rig = make_rig("nuscenes", 17, 23)
    boxes = np.array([[9.0, 1.0, 0.0, 4.5, 1.9, 1.5, 0.3], [-7.0, -3.0, 0.0, 0.6, 0.6, 1.8, 0.0]])
    colours = np.array([[200, 120, 40], [40, 90, 220]], np.uint8)
    raster = np.zeros((400, 400), np.uint8)
    raster[:, 190:210] = ROAD
    ground = GroundRaster(raster, (-50.0, -50.0), 0.25)
    pose = np.array([1.0, 2.0, 1.4])
    coarse = Renderer(rig, supersample=2).render(ground, pose, boxes, colours)
    assert coarse.shape == (6, 3, 17, 23) and coarse.dtype == np.uint8
    fine = Renderer(scale_rig(rig, 2), supersample=1).render(ground, pose, boxes, colours)
    assert fine.shape == (6, 3, 34, 46)
    block_mean = fine.reshape(6, 3, 17, 2, 23, 2).astype(np.float64).mean(axis=(3, 5))
    np.testing.assert_allclose(coarse, block_mean, atol=0.51)
    assert Renderer(rig, supersample=3).render(ground, pose, boxes, colours).shape == (6, 3, 17, 23)


def test_huge_raster_lookup_matches_floor():
    rng = np.random.default_rng(1)
    for shape in ((300, 200), (40, 40000)):  # the second is too large for cv2.remap
        classes = rng.integers(0, 8, shape).astype(np.uint8)
        ground = GroundRaster(classes, (-7.0, -3.0), 0.5)
        points = rng.uniform(-40, 40, (1, 5000, 2)).astype(np.float32)
        pose = np.array([3.0, -1.0, 0.7])
        got = renderer_module._lookup_classes(ground, points, pose)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        world_x = pose[0] + c * points[0, :, 0] - s * points[0, :, 1]
        world_y = pose[1] + s * points[0, :, 0] + c * points[0, :, 1]
        col, row = (world_x + 7.0) / 0.5, (world_y + 3.0) / 0.5
        far_from_edges = (np.abs(col - np.round(col)) > 1e-3) & (np.abs(row - np.round(row)) > 1e-3)
        inside = (col >= 0) & (col < shape[1]) & (row >= 0) & (row < shape[0])
        expected = np.where(
            inside,
            classes[np.clip(row, 0, shape[0] - 1).astype(int), np.clip(col, 0, shape[1] - 1).astype(int)],
            0,
        )
        np.testing.assert_array_equal(got[far_from_edges], expected[far_from_edges])


def test_render_checks_shapes():
    renderer = Renderer(make_rig("front", 16, 16))
    with pytest.raises(ValueError, match="boxes must be"):
        renderer.render(grass(), np.zeros(3), np.zeros((2, 5)), np.zeros((2, 3), np.uint8))
    with pytest.raises(ValueError, match="colours must be"):
        renderer.render(grass(), np.zeros(3), np.zeros((2, 7)), np.zeros((3, 3), np.uint8))
    with pytest.raises(ValueError, match="ego_pose"):
        renderer.render(grass(), np.zeros(2), np.zeros((0, 7)), np.zeros((0, 3), np.uint8))


# ---------------------------------------------------------------- LiDAR


def test_lidar_box_ahead_and_occlusion():
    near_face = 10.0
    boxes = np.array(
        [
            [near_face + 2.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.0],  # rear face at x = 10 m, taller than the sensor
            [25.0, 0.0, 0.0, 4.0, 1.0, 1.5, 0.0],  # lower and narrower, wholly in its shadow
        ]
    )
    bev = lidar_bev(np.zeros(3), boxes, np.zeros((0, 2, 2)))
    assert bev.shape == (1, 128, 128) and bev.dtype == np.float32
    assert 0.0 <= bev.min() and bev.max() <= 1.0
    cell = 0.5
    row_10m = int((32.0 - near_face) / cell)  # row 0 is x = +32 m
    centre = slice(63, 65)  # y in (-0.5, 0.5]
    assert bev[0, row_10m - 1 : row_10m + 1, centre].sum() > 0
    hit = bev[0] > 0
    rows, cols = np.nonzero(hit)
    assert set(rows) <= {row_10m - 1, row_10m}  # points only on the rear face: nothing behind it
    assert cols.min() >= int((32.0 - 1.0) / cell) - 1 and cols.max() <= int((32.0 + 1.0) / cell)  # |y| <= 1


def test_lidar_axes_and_kerb_walls():
    # a box on the left appears in the left columns; a tall kerb wall ahead hides the box behind it
    left = lidar_bev(
        np.array([5.0, 5.0, 0.0]), np.array([[5.0, 15.0, 0.0, 2.0, 2.0, 2.0, 0.0]]), np.zeros((0, 2, 2))
    )
    rows, cols = np.nonzero(left[0])
    assert cols.max() < 64 and abs(rows.mean() - 64) < 3  # y = +9 m -> columns around 46
    assert abs(cols.mean() - (32.0 - 9.0) / 0.5) < 2
    wall = np.array([[[8.0, -10.0], [8.0, 10.0]]])
    boxes = np.array([[12.0, 0.0, 0.0, 2.0, 2.0, 1.5, 0.0]])
    bev = lidar_bev(np.zeros(3), boxes, wall, sensor=LidarSensor(kerb_height=2.5))
    rows, _ = np.nonzero(bev[0])
    assert len(rows) > 0 and set(rows) <= {47, 48}  # only the wall at x = 8 m
    low_kerb = lidar_bev(np.zeros(3), boxes, wall)  # 0.25 m: the box shows over it
    assert low_kerb[0, :46].sum() > 0


def test_inverse_depth_is_the_camera_depth_of_what_each_pixel_sees():
    rig = make_rig("nuscenes", H, W)
    front = rig.names.index("CAM_FRONT")
    camera_x = rig.extrinsics[front][0, 3]  # the front camera's centre ahead of the rear axle
    box = (12.0, 0.0, 0.0, 4.0, 2.0, 3.0, 0.0)  # aligned with the ego: its near face 10 m ahead
    renderer = Renderer(rig)
    images, inverse = renderer.render(grass(), np.zeros(3), np.array([box]), np.array([MAGENTA], np.uint8),
                                      with_depth=True)
    assert inverse.shape == (len(rig.names), H, W) and inverse.dtype == np.float32
    np.testing.assert_array_equal(images, render_one(rig, [box], [MAGENTA]))  # the image is unchanged
    on_box = magenta_mask(view(images, "CAM_FRONT", rig))
    assert on_box.sum() > 50  # a face square to the optical axis: the same camera depth on every pixel
    np.testing.assert_allclose(inverse[front][on_box], 1.0 / (10.0 - camera_x), rtol=1e-5)
    _, ground_only = renderer.render(grass(), np.zeros(3), np.zeros((0, 7)), np.zeros((0, 3), np.uint8),
                                     with_depth=True)
    origins, directions = back_project(rig, np.stack(np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5), -1)
                                       .reshape(1, -1, 2).repeat(len(rig.names), 0))
    down = directions[..., 2] < 0  # (V, H*W): rays that meet the ground, at camera depth -z0 / dz
    expected = np.where(down, -directions[..., 2] / np.where(down, origins[:, None, 2], 1.0), 0.0)
    np.testing.assert_allclose(ground_only.reshape(len(rig.names), -1), expected, rtol=1e-4, atol=1e-7)
    assert (ground_only[:, : H // 2 - 1] == 0).all()  # the sky, above the horizon, is at infinity
    fine = Renderer(scale_rig(rig, 2)).render(grass(), np.zeros(3), np.array([box]), np.array([MAGENTA], np.uint8),
                                             with_depth=True)[1]
    coarse = Renderer(rig, supersample=2).render(grass(), np.zeros(3), np.array([box]),
                                                 np.array([MAGENTA], np.uint8), with_depth=True)[1]
    np.testing.assert_allclose(coarse, fine.reshape(-1, H, 2, W, 2).mean(axis=(2, 4)), rtol=1e-6)
