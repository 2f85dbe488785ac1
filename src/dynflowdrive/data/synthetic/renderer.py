"""Surround-view images of the procedural world by exact per-pixel ray casting.

Every pixel casts one ray through its centre (at ``supersample`` times the output resolution, then
s x s blocks are averaged down). A ray meets the ground plane z = 0, whose semantic class comes from a
world raster, or the nearest oriented 3D box in front of the near plane; rays pointing up see the sky.
Because depth is the ray parameter of one shared ray per pixel, occlusion and near-plane clipping are
correct by construction: nothing behind a camera can appear in it.

The cameras are rigid on the ego car, so everything that depends only on the ray (its ground hit in the
ego frame, its fog and sky colour) is computed once per rig; a frame costs one affine map of the ground
hits into the raster, one table look-up per pixel and a slab test for the pixels that each box covers.

Frames: world and ego x, y in the ground plane, z up, metres, radians; P = V * sH * sW ray pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dynflowdrive.geometry.cameras import NEAR_PLANE, CameraRig, pixel_rays, scale_rig

GROUND_CLASSES = (
    "offroad",
    "road",
    "shoulder",
    "sidewalk",
    "marking_white",
    "marking_yellow",
    "crosswalk",
    "junction",
)  # uint8 codes 0..7 in this order
OFFROAD, ROAD, SHOULDER, SIDEWALK, MARKING_WHITE, MARKING_YELLOW, CROSSWALK, JUNCTION = range(8)

# (8, 3) RGB per ground class, in GROUND_CLASSES order
PALETTE = np.array(
    [
        (78, 122, 62),  # offroad: grass
        (88, 88, 92),  # road: asphalt
        (112, 108, 100),  # shoulder
        (168, 166, 160),  # sidewalk
        (236, 236, 232),  # marking_white
        (226, 186, 52),  # marking_yellow
        (246, 246, 246),  # crosswalk
        (96, 94, 98),  # junction asphalt
    ],
    np.float64,
)
HORIZON = np.array((196, 206, 216), np.float64)  # fog and sky colour at the horizon
ZENITH = np.array((82, 132, 204), np.float64)  # sky colour SKY_SPAN above the horizon
SKY_SPAN = np.radians(30.0)
SUN_DIRECTION = np.array((0.35, 0.45, 0.82)) / np.linalg.norm((0.35, 0.45, 0.82))  # world frame, towards sun
AMBIENT, DIFFUSE = 0.42, 0.58  # face brightness = AMBIENT + DIFFUSE * max(0, normal . SUN_DIRECTION)
FAR_DARKENING = 0.25  # a box at max_distance is this much darker than one at the ego
# box faces in the box frame, in the order of a face index: 2 * axis + (1 for the minus face)
FACE_NORMALS = np.array([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)], np.float64)
_LEVELS = 256  # quantisation of fog and sky weights in the background look-up table
_NUM_CLASSES = len(GROUND_CLASSES)


@dataclass(frozen=True)
class GroundRaster:
    """Semantic ground classes on a regular world grid.

    Attributes:
        classes: (Hr, Wr) uint8 code into GROUND_CLASSES per cell; row index grows with world y,
            column index with world x.
        origin: world (x, y) of the corner of cell [0, 0] (its minimum x and y), metres.
        resolution: cell side, metres.
    """

    classes: np.ndarray
    origin: tuple[float, float]
    resolution: float

    def __post_init__(self) -> None:
        if self.classes.ndim != 2 or self.classes.dtype != np.uint8:
            raise ValueError(f"classes must be (Hr, Wr) uint8, got {self.classes.shape} {self.classes.dtype}")
        if not self.resolution > 0:
            raise ValueError(f"resolution must be > 0, got {self.resolution}")
        if self.classes.size and self.classes.max() >= len(GROUND_CLASSES):
            raise ValueError(f"classes must be codes < {len(GROUND_CLASSES)}, got {self.classes.max()}")


def fog_weight(distance: np.ndarray, max_distance: float) -> np.ndarray:
    """Weight of the horizon colour over a ground point seen at ``distance``; 1 from max_distance on.

    Args:
        distance: (...) metres from the camera.
        max_distance: the render distance, metres.
    Returns:
        (...) weights in [0, 1].
    """
    return np.clip(np.asarray(distance) / max_distance, 0.0, 1.0) ** 1.3


def sky_colour(elevation: np.ndarray) -> np.ndarray:
    """Sky gradient from HORIZON at elevation 0 to ZENITH at SKY_SPAN and above.

    Args:
        elevation: (...) ray elevation above the horizontal, radians.
    Returns:
        (..., 3) float RGB.
    """
    weight = np.clip(np.asarray(elevation) / SKY_SPAN, 0.0, 1.0)[..., None] ** 0.7
    return (1 - weight) * HORIZON + weight * ZENITH


def face_shades(yaw: np.ndarray, distance: np.ndarray, max_distance: float) -> np.ndarray:
    """Brightness of the six faces of level boxes: Lambert under a fixed sun, darker far away.

    Args:
        yaw: (N,) box headings in the world, radians.
        distance: (N,) horizontal distance of the box centres from the ego, metres.
        max_distance: the render distance, metres.
    Returns:
        (N, 6) factors in (0, 1], faces in FACE_NORMALS order.
    """
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    nx, ny, nz = FACE_NORMALS.T  # box frame
    normal_x, normal_y = cos * nx - sin * ny, sin * nx + cos * ny  # (N, 6) world frame
    lambert = normal_x * SUN_DIRECTION[0] + normal_y * SUN_DIRECTION[1] + nz * SUN_DIRECTION[2]
    far = 1.0 - FAR_DARKENING * np.clip(np.asarray(distance) / max_distance, 0.0, 1.0)[:, None]
    return (AMBIENT + DIFFUSE * np.maximum(lambert, 0.0)) * far


def _pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """(M, 3) float RGB -> (M,) uint32 holding the bytes R, G, B, 255 in memory order."""
    rgba = np.full((len(rgb), 4), 255, np.uint8)
    rgba[:, :3] = np.clip(np.rint(rgb), 0, 255)
    return rgba.view(np.uint32)[:, 0]


@dataclass(frozen=True)
class _RayTables:
    """What the rigid rig fixes per ray pixel (P of them, view-major, then rows, then columns).

    A pixel's background colour is ``table[code + ground class]``: for ground rays the code selects the
    quantised fog weight, for sky rays the quantised sky gradient (the same colour for every class).
    Only the rows that see some ground (``ground_rows`` per view) need a raster look-up per frame.
    """

    ground_rows: np.ndarray  # (V, 2) first and one-past-last row that sees the ground
    ground_xy: np.ndarray  # (Rg, W, 2) float32 ego-frame ground hits of those rows (clamped to max_distance)
    ground_code: np.ndarray  # (Rg * W,) uint16 look-up offset of those rows
    ground_depth: np.ndarray  # (P,) float32 depth of the ground hit, inf for rays that miss the ground
    sky: np.ndarray  # (P,) uint32 packed RGBA colour of every pixel with an offroad ground
    table: np.ndarray  # (2 * _LEVELS * 8,) uint32 packed RGBA colours


def _ray_tables(origins: np.ndarray, directions: np.ndarray, max_distance: float) -> _RayTables:
    """Ground hits, fog and sky of every ray of a rigid rig.

    Args:
        origins: (V, 3) camera centres in the ego frame.
        directions: (V, H, W, 3) unit-depth ray directions in the ego frame.
        max_distance: the render distance, metres.
    Returns:
        The per-ray tables.
    """
    num_views, height, width, _ = directions.shape
    down = directions[..., 2] < 0  # (V, H, W)
    depth = np.full(down.shape, np.inf)
    depth[down] = -np.broadcast_to(origins[:, None, None, 2], down.shape)[down] / directions[..., 2][down]
    reach = np.where(down, depth, 0.0)
    offset = reach[..., None] * directions[..., :2]  # camera to ground hit, horizontal
    radius = np.linalg.norm(offset, axis=-1, keepdims=True)
    hit_xy = origins[:, None, None, :2] + offset * np.minimum(1.0, max_distance / np.maximum(radius, 1e-9))
    fog_level = np.rint(fog_weight(reach * np.linalg.norm(directions, axis=-1), max_distance) * (_LEVELS - 1))
    elevation = np.arctan2(directions[..., 2], np.linalg.norm(directions[..., :2], axis=-1))
    sky_level = _LEVELS + np.rint(np.clip(elevation / SKY_SPAN, 0.0, 1.0) * (_LEVELS - 1))
    code = (np.where(down, fog_level, sky_level) * _NUM_CLASSES).astype(np.uint16)  # (V, H, W)

    weight = (np.arange(_LEVELS) / (_LEVELS - 1))[:, None, None]  # (L, 1, 1)
    fogged = (1 - weight) * PALETTE[None] + weight * HORIZON  # (L, 8, 3)
    sky = np.repeat(sky_colour(weight[:, 0, 0] * SKY_SPAN)[:, None], _NUM_CLASSES, axis=1)  # (L, 8, 3)
    table = _pack_rgb(np.concatenate([fogged, sky]).reshape(-1, 3))
    # the ground of a pinhole camera is a half-plane of the image, so its rows are one run per view
    sees_ground = down.any(axis=2)  # (V, H)
    first = np.where(sees_ground.any(1), sees_ground.argmax(1), height)
    last = np.where(sees_ground.any(1), height - sees_ground[:, ::-1].argmax(1), height)
    rows = [np.arange(a, b) for a, b in zip(first, last, strict=True)]
    return _RayTables(
        ground_rows=np.stack([first, last], axis=1),
        ground_xy=np.concatenate([hit_xy[v, r] for v, r in enumerate(rows)]).astype(np.float32),
        ground_code=np.concatenate([code[v, r].ravel() for v, r in enumerate(rows)]),
        ground_depth=depth.astype(np.float32).ravel(),
        sky=table[code.ravel()],
        table=table,
    )


def _lookup_classes(ground: GroundRaster, ground_xy: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Nearest raster class under each ground hit; cells outside the raster are offroad.

    Args:
        ground: the world raster.
        ground_xy: (R, C, 2) float32 ego-frame ground points.
        ego_pose: (3,) world (x, y, yaw) of the ego.
    Returns:
        (R * C,) uint8 classes.
    """
    cos, sin = np.cos(ego_pose[2]), np.sin(ego_pose[2])
    scale = 1.0 / ground.resolution
    # ego -> world -> cell coordinates; cv2's nearest sampling rounds, so shift by half a cell to floor
    affine = scale * np.array(
        [
            [cos, -sin, ego_pose[0] - ground.origin[0] - 0.5 * ground.resolution],
            [sin, cos, ego_pose[1] - ground.origin[1] - 0.5 * ground.resolution],
        ]
    )
    cells = cv2.transform(ground_xy, affine)  # (R, C, 2) float32 (column, row)
    classes = np.ascontiguousarray(ground.classes)
    if max(classes.shape + cells.shape[:2]) < np.iinfo(np.int16).max:
        return cv2.remap(classes, cells, None, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT).ravel()
    index = np.floor(cells.reshape(-1, 2) + 0.5).astype(np.int64)  # the same rounding, for huge rasters
    rows, cols = classes.shape
    inside = (index[:, 0] >= 0) & (index[:, 0] < cols) & (index[:, 1] >= 0) & (index[:, 1] < rows)
    found = classes[index[:, 1].clip(0, rows - 1), index[:, 0].clip(0, cols - 1)]
    return np.where(inside, found, OFFROAD).astype(np.uint8)


def boxes_in_ego(ego_pose: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World boxes in the ego frame.

    Args:
        ego_pose: (3,) world (x, y, yaw) of the ego.
        boxes: (N, 7) world (x, y, z_bottom, length, width, height, yaw); (x, y) is the box centre.
    Returns:
        centre: (N, 3) box centres in the ego frame (z at half height).
        yaw: (N,) headings in the ego frame, radians.
        half: (N, 3) half length, half width, half height.
    """
    cos, sin = np.cos(ego_pose[2]), np.sin(ego_pose[2])
    dx, dy = boxes[:, 0] - ego_pose[0], boxes[:, 1] - ego_pose[1]
    centre = np.stack([cos * dx + sin * dy, cos * dy - sin * dx, boxes[:, 2] + boxes[:, 5] / 2], axis=1)
    return centre, boxes[:, 6] - ego_pose[2], boxes[:, 3:6] / 2


def cuboid_corners(centre: np.ndarray, yaw: np.ndarray, half: np.ndarray) -> np.ndarray:
    """The 8 corners of level oriented boxes.

    Args:
        centre: (N, 3) centres.
        yaw: (N,) headings about z, radians.
        half: (N, 3) half extents along the box axes.
    Returns:
        (N, 8, 3) corners in the frame of ``centre``.
    """
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, 8).T  # (8, 3)
    local = signs[None] * half[:, None]  # (N, 8, 3)
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = cos * local[..., 0] - sin * local[..., 1]
    y = sin * local[..., 0] + cos * local[..., 1]
    return centre[:, None] + np.stack([x, y, local[..., 2]], axis=-1)


# the 12 edges of a box as pairs of corner indices (cuboid_corners numbers corners 4 ix + 2 iy + iz)
_EDGES = np.array([(i, i | bit) for i in range(8) for bit in (4, 2, 1) if not i & bit])


def _slab(origin: np.ndarray, direction: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameters where rays enter and leave the slab |p| <= half of one box axis (NaN: parallel)."""
    inverse = 1.0 / direction
    middle = -origin * inverse
    spread = half * np.abs(inverse)
    return middle - spread, middle + spread


def _check_frame(
    ego_pose: np.ndarray, boxes: np.ndarray, colours: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate one frame's inputs and return them as float64 arrays (N may be 0)."""
    ego_pose = np.asarray(ego_pose, np.float64)
    boxes = np.asarray(boxes, np.float64)
    colours = np.asarray(colours, np.float64)
    if ego_pose.shape != (3,):
        raise ValueError(f"ego_pose must be (3,) as (x, y, yaw), got {ego_pose.shape}")
    boxes = boxes.reshape(0, 7) if boxes.size == 0 else boxes
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(
            f"boxes must be (N, 7) as (x, y, z_bottom, length, width, height, yaw), got {boxes.shape}"
        )
    colours = colours.reshape(0, 3) if colours.size == 0 else colours
    if colours.shape != (len(boxes), 3):
        raise ValueError(f"colours must be (N={len(boxes)}, 3), got {colours.shape}")
    return ego_pose, boxes, colours


class Renderer:
    """Ray-casting renderer of the ground raster and 3D boxes for one camera rig.

    Args:
        rig: the cameras; images come out at (rig.height, rig.width).
        supersample: rays per pixel along each axis (>= 1); the s x s samples are averaged.
        max_distance: metres; boxes whose centre is farther from the ego are culled and the ground is
            fully fogged from this distance on.
    """

    def __init__(self, rig: CameraRig, supersample: int = 1, max_distance: float = 120.0):
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        if not max_distance > 0:
            raise ValueError(f"max_distance must be > 0, got {max_distance}")
        self.rig = rig
        self.supersample = supersample
        self.max_distance = max_distance
        self._fine = scale_rig(rig, supersample)
        origins, directions = pixel_rays(self._fine)  # (V, 3), (V, sH, sW, 3)
        self._origins = origins
        flat = directions.reshape(-1, 3).astype(np.float32)  # (P, 3)
        self._dx, self._dy, self._dz = (np.ascontiguousarray(flat[:, k]) for k in range(3))
        self._rays = _ray_tables(origins, directions, max_distance)

    def render(
        self, ground: GroundRaster, ego_pose: np.ndarray, boxes: np.ndarray, colours: np.ndarray,
        with_depth: bool = False,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Render every camera of the rig.

        Args:
            ground: semantic ground raster of the world.
            ego_pose: (3,) world (x, y, yaw) of the ego rear axle.
            boxes: (N, 7) world (x, y, z_bottom, length, width, height, yaw), (x, y) the box centre.
            colours: (N, 3) uint8 base RGB per box.
            with_depth: also return each pixel's inverse camera depth.
        Returns:
            (V, 3, H, W) uint8 RGB images; with ``with_depth`` also (V, H, W) float32 the mean over each pixel's
            s x s rays of 1 / the depth of what the ray sees (0 for the sky).
        """
        ego_pose, boxes, colours = _check_frame(ego_pose, boxes, colours)
        rays = self._rays
        classes = _lookup_classes(ground, rays.ground_xy, ego_pose)  # (Rg * sW,)
        ground_colour = np.take(rays.table, rays.ground_code + classes)  # (Rg * sW,) packed RGBA
        image = rays.sky.copy()  # (P,) packed RGBA
        pixels_per_view, width = self._fine.height * self._fine.width, self._fine.width
        done = 0
        for view, (first, last) in enumerate(rays.ground_rows):
            count = (last - first) * width
            start = view * pixels_per_view + first * width
            image[start : start + count] = ground_colour[done : done + count]
            done += count
        depth = self._draw_boxes(image, ego_pose, boxes, colours) if len(boxes) else None
        if not with_depth:
            return self._downsample(image)
        depth = self._rays.ground_depth if depth is None else depth
        fine = self._fine
        inverse = (1.0 / depth).reshape(len(fine.names), self.rig.height, self.supersample, self.rig.width,
                                        self.supersample)  # 1 / inf = 0: the sky
        return self._downsample(image), inverse.mean(axis=(2, 4)).astype(np.float32)

    def _draw_boxes(
        self, image: np.ndarray, ego_pose: np.ndarray, boxes: np.ndarray, colours: np.ndarray
    ) -> np.ndarray | None:
        """Overwrite ``image`` (P,) where a box is the nearest hit in front of the near plane; returns the depth
        (P,) of what every ray sees, or None when no box is in range (the ground's depth then)."""
        centre, yaw, half = boxes_in_ego(ego_pose, boxes)
        distance = np.hypot(centre[:, 0], centre[:, 1])
        keep = np.flatnonzero((distance <= self.max_distance) & (half > 0).all(axis=1))
        if len(keep) == 0:
            return None
        centre, yaw, half = centre[keep], yaw[keep], half[keep]
        shades = face_shades(boxes[keep, 6], distance[keep], self.max_distance)  # (N, 6)
        box_table = _pack_rgb((shades[..., None] * colours[keep][:, None]).reshape(-1, 3))  # (N*6,)
        view, box, first, last = self._segments(cuboid_corners(centre, yaw, half))
        if len(view) == 0:
            return None
        pix, counts = self._segment_pixels(view, first, last)  # (M,), (K,)
        # per segment: the camera centre in the frame of its box, the box rotation and half extents
        relative = self._origins[view] - centre[box]  # (K, 3)
        cos, sin = np.cos(yaw[box]), np.sin(yaw[box])
        origin_x = cos * relative[:, 0] + sin * relative[:, 1]
        origin_y = cos * relative[:, 1] - sin * relative[:, 0]
        per_segment = (cos, sin, origin_x, origin_y, relative[:, 2], *half[box].T, box * 6)
        cos, sin, ox, oy, oz, hx, hy, hz, face0 = (np.repeat(np.float32(a), counts) for a in per_segment)
        dx, dy, dz = np.take(self._dx, pix), np.take(self._dy, pix), np.take(self._dz, pix)
        bx, by = cos * dx + sin * dy, cos * dy - sin * dx  # (M,) ray directions in the box frame
        with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to a slab give NaN: a miss
            near_x, far_x = _slab(ox, bx, hx)
            near_y, far_y = _slab(oy, by, hy)
            near_z, far_z = _slab(oz, dz, hz)
            entry = np.maximum(np.maximum(near_x, near_y), near_z)
            leave = np.minimum(np.minimum(far_x, far_y), far_z)
            hit = np.flatnonzero((entry < leave) & (entry > NEAR_PLANE))
        hit_pix, hit_entry = pix[hit], entry[hit]
        depth = self._rays.ground_depth.copy()  # the ground occludes what is below it
        np.minimum.at(depth, hit_pix, hit_entry)
        win = hit[hit_entry <= depth[hit_pix]]
        # the face a winning ray enters through: the slab that set the entry, on the side it comes from
        axis = np.where(near_x[win] == entry[win], 0, np.where(near_y[win] == entry[win], 1, 2))
        forward = np.where(axis == 0, bx[win], np.where(axis == 1, by[win], dz[win])) > 0
        image[pix[win]] = box_table[face0[win].astype(np.int64) + 2 * axis + forward]
        return depth

    def _segments(self, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Pixel rectangles to test per (camera, box): the bounds of the box's visible part.

        The part of a box in front of the near plane is the convex hull of its corners in front of the
        plane and the points where its edges cross the plane, so the bounding rectangle of their
        projections holds every pixel whose ray can enter the box beyond the near plane. A box wholly in
        front gets its plain projected bounds; one straddling the plane gets exactly the screen area of
        its visible part instead of the whole image.

        Args:
            corners: (N, 8, 3) box corners in the ego frame.
        Returns:
            view: (K,) camera index of each segment.
            box: (K,) box index of each segment.
            first: (K, 2) first (row, column) of each rectangle.
            last: (K, 2) one-past-last (row, column) of each rectangle.
        """
        fine = self._fine
        num_views, num_boxes = len(fine.names), len(corners)
        offset = (corners[None] - self._origins[:, None, None]).reshape(num_views, -1, 3)  # (V, N*8, 3) ego
        points = np.matmul(offset, fine.extrinsics[:, :3, :3].astype(np.float64))  # camera frames, R^T p
        x, y, z = points.reshape(num_views, num_boxes, 8, 3).transpose(3, 0, 1, 2)  # (V, N, 8) each
        ahead = z - NEAR_PLANE  # signed distance to the near plane
        start, end = ahead[..., _EDGES[:, 0]], ahead[..., _EDGES[:, 1]]  # (V, N, 12)
        crosses = (start > 0) != (end > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            fraction = np.where(crosses, start / (start - end), 0.0)
        # (V, N, 20): the corners, then the points where the edges cross the near plane
        hull_x, hull_y, hull_z = (
            np.concatenate(
                [c, c[..., _EDGES[:, 0]] + fraction * (c[..., _EDGES[:, 1]] - c[..., _EDGES[:, 0]])], -1
            )
            for c in (x, y, z)
        )
        valid = np.concatenate([ahead > 0, crosses], axis=-1)
        k = fine.intrinsics.astype(np.float64)[:, :, :, None, None]  # (V, 3, 3, 1, 1)
        scale = 1.0 / np.maximum(k[:, 2, 0] * hull_x + k[:, 2, 1] * hull_y + k[:, 2, 2] * hull_z, 1e-3)
        bounds = []
        for row in (1, 0):  # (row, column) = (v, u)
            coord = (k[:, row, 0] * hull_x + k[:, row, 1] * hull_y + k[:, row, 2] * hull_z) * scale
            # pixel centres i + 0.5 inside [min, max]
            low = np.ceil(np.where(valid, coord, np.inf).min(-1) - 0.5)
            high = np.floor(np.where(valid, coord, -np.inf).max(-1) - 0.5) + 1
            bounds.append((low, high))
        size = np.array([fine.height, fine.width])
        low = np.stack([bounds[0][0], bounds[1][0]], axis=-1)  # (V, N, 2)
        high = np.stack([bounds[0][1], bounds[1][1]], axis=-1)
        first = np.clip(np.nan_to_num(low, posinf=size.max()), 0, size).astype(np.int64)
        last = np.clip(np.nan_to_num(high, neginf=0), 0, size).astype(np.int64)
        keep = valid.any(axis=-1) & (last > first).all(axis=-1)
        view, box = np.nonzero(keep)
        return view, box, first[view, box], last[view, box]

    def _segment_pixels(
        self, view: np.ndarray, first: np.ndarray, last: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Flat ray-pixel index of every pixel of every rectangle, segment after segment.

        Args:
            view: (K,) camera per segment.
            first: (K, 2) first (row, column) per segment.
            last: (K, 2) one-past-last (row, column) per segment.
        Returns:
            pix: (M,) index into the P ray pixels.
            counts: (K,) pixels per segment.
        """
        height, width = self._fine.height, self._fine.width
        span = last - first  # (K, 2) rows, columns
        # one run of contiguous pixels per (segment, row): run j starts at ray pixel run_pix[j]
        run_segment = np.repeat(np.arange(len(view)), span[:, 0])
        run_row = np.arange(len(run_segment)) - np.repeat(np.cumsum(span[:, 0]) - span[:, 0], span[:, 0])
        run_pix = ((view * height + first[:, 0])[run_segment] + run_row) * width + first[run_segment, 1]
        run_length = span[run_segment, 1]
        run_offset = run_pix - (np.cumsum(run_length) - run_length)  # pixel minus position in the output
        pix = np.arange(run_length.sum()) + np.repeat(run_offset, run_length)
        return pix, span[:, 0] * span[:, 1]

    def _downsample(self, image: np.ndarray) -> np.ndarray:
        """(P,) packed RGBA at the ray resolution -> (V, 3, H, W) uint8 RGB, averaging s x s blocks."""
        num_views, height, width = len(self.rig.names), self.rig.height, self.rig.width
        rgba = image.view(np.uint8).reshape(num_views * self._fine.height, self._fine.width, 4)
        if self.supersample > 1:  # INTER_AREA at an integer factor is the exact rounded block mean
            rgba = cv2.resize(rgba, (width, num_views * height), interpolation=cv2.INTER_AREA)
        rgb = rgba.reshape(num_views, height, width, 4)[..., :3]
        return np.ascontiguousarray(rgb.transpose(0, 3, 1, 2))
