"""A world state in which danger is visible: the BEV raster of a scene, and what it says of a trajectory.

The raster lies in the ego frame at t (x forward, y left), ``BevSpec.extent`` metres on each side, one cell every
``BevSpec.cell`` metres, and holds at every future step from t to ``BevSpec.horizon`` seconds (``BevSpec.hz``):

- ``drivable``: 1 where the cell's centre lies on the drivable area (roads, shoulders, junctions);
- ``boundary``: 1 where a lane's boundary passes within half a cell of the centre;
- ``vehicle`` / ``pedestrian``: 1 where the centre lies inside a road user's box at that step.

:func:`bev_from_scene` builds it from a :class:`~dynflowdrive.metrics.pdm.PDMScene`, which the synthetic world's
logs give for the logged future (``data/synthetic/logs.py``) and the closed loop for a reactive one. The map
layers do not move; the road users' layers are the logged (or simulated) boxes step by step.

``model/bev_world_model.step_safety`` reads a trajectory against such a raster, logged or predicted: at each step,
how much of the ego's box overlaps road users (collision) and how much of it lies off the drivable area
(off-road), each the share of the box's sample points in [0, 1].

Dimensions: K steps (t included), C channels, H x W cells (H along x, W along y), M road users, T waypoints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from dynflowdrive.metrics.pdm import PDMScene

CHANNELS = ("drivable", "boundary", "vehicle", "pedestrian")
PEDESTRIAN_CLASS = 1  # metrics.pdm.AGENT_CLASSES: vehicle, pedestrian, bicycle
BOX_SAMPLES = 5  # sample points of the ego's box per side (5 x 5), model/bev_world_model.step_safety


@dataclass(frozen=True)
class BevSpec:
    """The raster's geometry.

    Attributes:
        extent: (behind, ahead, right, left) metres of the ego frame at t the raster covers.
        cell: metres per cell.
        horizon: seconds of future steps after t.
        hz: steps per second.
    """

    extent: tuple[float, float, float, float] = (8.0, 64.0, 16.0, 16.0)  # 16 m/s for 4 s ahead
    cell: float = 1.0
    horizon: float = 4.0
    hz: float = 2.0

    def __post_init__(self) -> None:
        if self.cell <= 0 or self.hz <= 0 or self.horizon < 0 or min(self.extent) < 0:
            raise ValueError(f"BevSpec needs cell > 0, hz > 0, horizon >= 0, extent >= 0; got {self}")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W): cells along x (behind to ahead) and along y (right to left)."""
        behind, ahead, right, left = self.extent
        return int(round((behind + ahead) / self.cell)), int(round((right + left) / self.cell))

    @property
    def steps(self) -> int:
        """K: t and every future step to the horizon."""
        return int(round(self.horizon * self.hz)) + 1

    def centres(self) -> np.ndarray:
        """(H, W, 2) the ego-frame (x, y) of every cell's centre."""
        behind, _, right, _ = self.extent
        height, width = self.shape
        x = -behind + self.cell * (np.arange(height) + 0.5)
        y = -right + self.cell * (np.arange(width) + 0.5)
        return np.stack(np.meshgrid(x, y, indexing="ij"), axis=-1)

    def cell_of(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row and column indices of ego-frame points (..., 2) and whether each lies inside the raster."""
        behind, _, right, _ = self.extent
        rows = np.floor((points[..., 0] + behind) / self.cell).astype(np.int64)
        cols = np.floor((points[..., 1] + right) / self.cell).astype(np.int64)
        height, width = self.shape
        inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
        return np.clip(rows, 0, height - 1), np.clip(cols, 0, width - 1), inside


def inside_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(P,) whether each point (P, 2) lies inside any of the boxes (M, 5) x, y, yaw, length, width."""
    if len(boxes) == 0:
        return np.zeros(len(points), dtype=bool)
    d = points[:, None, :] - boxes[None, :, :2]  # (P, M, 2)
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    along = c * d[..., 0] + s * d[..., 1]
    across = -s * d[..., 0] + c * d[..., 1]
    return ((np.abs(along) <= boxes[:, 3] / 2) & (np.abs(across) <= boxes[:, 4] / 2)).any(axis=1)


def bev_from_scene(scene: PDMScene, spec: BevSpec = BevSpec(), agent_boxes: np.ndarray | None = None,
                   agent_present: np.ndarray | None = None) -> np.ndarray:
    """The BEV raster (K, C, H, W) float32 of a PDM scene in the ego frame at t.

    Args:
        scene: the scene at t = 0 (world frame, road users at 10 Hz).
        spec: the raster's geometry; its steps are read from the scene's frames every 10 / hz frames.
        agent_boxes: (F, M, 5) other road users' boxes (world frame, 10 Hz) instead of the scene's logged ones,
            e.g. a reactive simulation's.
        agent_present: (F, M) which of ``agent_boxes`` exist in each frame (with them).
    Raises:
        ValueError: when the scene's frames do not reach the horizon.
    """
    boxes = scene.agent_boxes if agent_boxes is None else np.asarray(agent_boxes, dtype=np.float64)
    present = scene.agent_present if agent_present is None else np.asarray(agent_present, dtype=bool)
    stride = 10.0 / spec.hz
    frames = [int(round(k * stride)) for k in range(spec.steps)]
    if frames[-1] >= len(boxes):
        raise ValueError(f"the BEV's horizon ({spec.horizon} s) needs frame {frames[-1]}; the scene has {len(boxes)}")
    height, width = spec.shape
    local = spec.centres().reshape(-1, 2)
    c, s = np.cos(scene.ego_pose[2]), np.sin(scene.ego_pose[2])
    world = scene.ego_pose[:2] + np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]], -1)
    bev = np.zeros((spec.steps, len(CHANNELS), height * width), dtype=np.float32)
    points = shapely.points(world)
    for polygon in scene.drivable_area:  # prepared by PDMScene
        bev[:, 0] = np.maximum(bev[:, 0], shapely.contains_xy(polygon, world[:, 0], world[:, 1]))
    if scene.lanes:
        boundaries = shapely.boundary(np.asarray(scene.lanes, dtype=object))
        tree = shapely.STRtree(boundaries)
        near = tree.query(points, predicate="dwithin", distance=spec.cell / 2)[0]  # (points, lanes) pairs
        bev[:, 1, np.unique(near)] = 1.0
    pedestrian = scene.agent_class == PEDESTRIAN_CLASS
    for k, frame in enumerate(frames):
        live = present[frame]
        bev[k, 2] = inside_boxes(world, boxes[frame, live & ~pedestrian])
        bev[k, 3] = inside_boxes(world, boxes[frame, live & pedestrian])
    return bev.reshape(spec.steps, len(CHANNELS), height, width)


def pooled(bev: np.ndarray, pool: int) -> np.ndarray:
    """(..., H / pool, W / pool) the mean of every pool x pool block of a raster (..., H, W)."""
    if pool == 1:
        return bev
    *lead, height, width = bev.shape
    if height % pool or width % pool:
        raise ValueError(f"a {height} x {width} raster does not pool by {pool}")
    return bev.reshape(*lead, height // pool, pool, width // pool, pool).mean(axis=(-3, -1))


def bev_targets(dataset, metas: list[dict], spec: BevSpec = BevSpec(), pool: int = 1,
                workers: int | None = None) -> np.ndarray:
    """(S, K, C, H / pool, W / pool) float32 the logged BEV raster of every sample ``metas`` names, in order.

    ``dataset`` is a SyntheticDataset (or a Subset of one) whose logs give the scenes; one scene per task on
    ``workers`` processes (None: every CPU this process may use), as the PDM stage scores its modes.

    Raises:
        UserError: when the data carries no scene logs and maps (only the synthetic world's do).
    """
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    from torch.utils.data import Subset

    from dynflowdrive.data.synthetic.logs import pdm_logs
    from dynflowdrive.errors import UserError

    base = dataset.dataset if isinstance(dataset, Subset) else dataset
    logs, note = pdm_logs(base)
    if logs is None:
        raise UserError(f"the BEV world state is built from the scene's map and road users: {note}")
    by_scene: dict[str, list[int]] = {}
    for row, meta in enumerate(metas):
        by_scene.setdefault(meta["scene"], []).append(row)
    tasks = [(str(logs.root), name, [int(metas[row]["keyframe"]) for row in rows], spec, pool)
             for name, rows in by_scene.items()]
    workers = min(len(tasks), workers or len(os.sched_getaffinity(0)))
    if workers < 2:
        results = [_scene_bevs(*task) for task in tasks]
    else:
        context = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")
        with ProcessPoolExecutor(workers, mp_context=context) as executor:
            results = list(executor.map(_scene_bevs, *zip(*tasks, strict=True)))
    height, width = spec.shape
    out = np.zeros((len(metas), spec.steps, len(CHANNELS), height // pool, width // pool), dtype=np.float32)
    for rows, bevs in zip(by_scene.values(), results, strict=True):
        out[rows] = bevs
    return out


def _scene_bevs(root: str, name: str, keyframes: list[int], spec: BevSpec, pool: int) -> np.ndarray:
    """The pooled BEV rasters of one scene's key frames (a task of :func:`bev_targets`)."""
    from dynflowdrive.data.synthetic.logs import SyntheticLogs

    logs = SyntheticLogs(root)
    return np.stack([pooled(bev_from_scene(logs.scene({"scene": name, "keyframe": k}), spec), pool)
                     for k in keyframes])
