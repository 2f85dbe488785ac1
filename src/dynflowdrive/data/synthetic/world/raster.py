"""Rasterise a RoadMap: the semantic ground the cameras see, and the drivable-area mask."""

from __future__ import annotations

import cv2
import numpy as np

from dynflowdrive.data.synthetic.renderer import GROUND_CLASSES, GroundRaster
from dynflowdrive.data.synthetic.world.roads import LANE_WIDTH, SIDEWALK, RoadMap
from dynflowdrive.geometry import planar as geo

CODE = {name: i for i, name in enumerate(GROUND_CLASSES)}


def _cells(points: np.ndarray, origin: np.ndarray, resolution: float) -> np.ndarray:
    """World points -> integer (col, row) pixel coordinates for OpenCV, with 4 bits of subpixel precision."""
    return np.round((points - origin) / resolution * 16).astype(np.int32)


def _fill(raster: np.ndarray, polygons: list[np.ndarray], value: int, origin: np.ndarray, res: float) -> None:
    if polygons:
        cv2.fillPoly(raster, [_cells(p, origin, res) for p in polygons], int(value), lineType=cv2.LINE_8, shift=4)


def _line(raster: np.ndarray, points: np.ndarray, value: int, width: float, origin: np.ndarray, res: float,
          dash: tuple[float, float] | None = None) -> None:
    thickness = max(1, int(round(width / res)))
    if dash is None:
        pieces = [points]
    else:
        s = geo.arc_length(points)
        on, period = dash[0], dash[0] + dash[1]
        keep = (s % period) < on
        pieces, start = [], None
        for i, k in enumerate(keep):
            if k and start is None:
                start = i
            if (not k or i == len(keep) - 1) and start is not None:
                if i - start >= 1:
                    pieces.append(points[start:i + 1])
                start = None
    for piece in pieces:
        cv2.polylines(raster, [_cells(piece, origin, res)], False, int(value), thickness, cv2.LINE_8, shift=4)


def ground_raster(road_map: RoadMap, resolution: float = 0.2, margin: float = 80.0) -> GroundRaster:
    """The semantic ground of the map: sidewalks, roads, shoulders, markings, crosswalks, junctions.

    Args:
        road_map: the map.
        resolution: metres per cell.
        margin: metres of off-road around the drivable area's bounding box.
    Returns:
        A GroundRaster whose row index grows with world y and column index with world x.
    """
    x0, y0, x1, y1 = road_map.bounds()
    origin = np.array([x0 - margin, y0 - margin])
    shape = (int(np.ceil((y1 - y0 + 2 * margin) / resolution)), int(np.ceil((x1 - x0 + 2 * margin) / resolution)))
    raster = np.full(shape, CODE["offroad"], np.uint8)
    sidewalks = []
    for road in road_map.roads:
        for side in (1.0, -1.0):
            inner = geo.offset(road.reference, side * road.half_width)
            outer = geo.offset(road.reference, side * (road.half_width + SIDEWALK))
            sidewalks.append(geo.strip_polygon(inner, outer))
    for junction in road_map.junctions:
        big = junction.half_size + SIDEWALK
        local = np.array([[big, -big], [big, big], [-big, big], [-big, -big]])
        sidewalks.append(junction.centre + local @ geo.rotation(junction.heading).T)
    _fill(raster, sidewalks, CODE["sidewalk"], origin, resolution)
    _fill(raster, [r.polygon() for r in road_map.roads], CODE["shoulder"], origin, resolution)
    lanes = []
    for road in road_map.roads:
        lanes_width = road.lanes_per_direction * LANE_WIDTH
        lanes.append(geo.strip_polygon(geo.offset(road.reference, lanes_width),
                                       geo.offset(road.reference, -lanes_width)))
    _fill(raster, lanes, CODE["road"], origin, resolution)
    _fill(raster, [j.polygon() for j in road_map.junctions], CODE["junction"], origin, resolution)
    for road in road_map.roads:
        n = road.lanes_per_direction
        for side in (1.0, -1.0):
            _line(raster, geo.offset(road.reference, side * 0.18), CODE["marking_yellow"], 0.15, origin, resolution)
            _line(raster, geo.offset(road.reference, side * n * LANE_WIDTH), CODE["marking_white"], 0.2,
                  origin, resolution)
            for i in range(1, n):
                _line(raster, geo.offset(road.reference, side * i * LANE_WIDTH), CODE["marking_white"], 0.15,
                      origin, resolution, dash=(3.0, 6.0))
    stripes = []
    for cw in road_map.crosswalks:
        # stripes run along the arm, 0.5 m wide every 1.0 m across the road
        a, b, c, d = cw.polygon  # near-right, far-right, far-left, near-left
        across = np.linalg.norm(d - a)
        unit = (d - a) / across
        for k in np.arange(0.25, across - 0.25, 1.0):
            lo, hi = k * unit, (k + 0.5) * unit
            stripes.append(np.array([a + lo, b + lo, b + hi, a + hi]))
    _fill(raster, stripes, CODE["crosswalk"], origin, resolution)
    return GroundRaster(raster, (float(origin[0]), float(origin[1])), resolution)


def drivable_raster(polygons: list[np.ndarray], resolution: float = 0.5,
                    margin: float = 40.0) -> tuple[np.ndarray, np.ndarray]:
    """Boolean drivable mask of the union of ``polygons``; returns (mask (rows=y, cols=x), origin (2,))."""
    points = np.concatenate(polygons, axis=0)
    origin = points.min(axis=0) - margin
    extent = points.max(axis=0) + margin - origin
    shape = (int(np.ceil(extent[1] / resolution)), int(np.ceil(extent[0] / resolution)))
    mask = np.zeros(shape, np.uint8)
    _fill(mask, polygons, 1, origin, resolution)
    return mask.astype(bool), origin


def sample_raster(mask: np.ndarray, origin: np.ndarray, resolution: float, pose: np.ndarray, cells: int,
                  cell_size: float) -> np.ndarray:
    """An ego-centred (cells, cells) crop of a world raster; row 0 is the front (+x), column 0 the left (+y)."""
    centres = (cells / 2 - np.arange(cells) - 0.5) * cell_size
    ex, ey = np.meshgrid(centres, centres, indexing="ij")  # row -> x ahead, column -> y left
    c, s = np.cos(pose[2]), np.sin(pose[2])
    wx = pose[0] + c * ex - s * ey
    wy = pose[1] + s * ex + c * ey
    col = np.floor((wx - origin[0]) / resolution).astype(np.int64)
    row = np.floor((wy - origin[1]) / resolution).astype(np.int64)
    inside = (row >= 0) & (row < mask.shape[0]) & (col >= 0) & (col < mask.shape[1])
    out = np.zeros((cells, cells), dtype=mask.dtype)
    out[inside] = mask[row[inside], col[inside]]
    return out
