"""The embedded default data source: generate the procedural driving world and write it to disk.

``generate_dataset`` draws train and val scenes from disjoint seed streams (so disjoint maps), runs
each scene's traffic at ``sim_hz``, checks that the expert never overlaps another road user and never
leaves the drivable area (a scene that fails is redrawn and counted in the manifest), renders the
cameras at every key frame and writes the format described in ``store.py``.
"""

from __future__ import annotations

import json
import multiprocessing
import multiprocessing.pool
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import shapely
from tqdm import tqdm

from dynflowdrive import __version__, numpy_dispatch
from dynflowdrive.config import WorldConfig, config_to_dict
from dynflowdrive.data.store import FORMAT, FORMAT_VERSION, MANIFEST, read_manifest
from dynflowdrive.data.synthetic.lidar import lidar_bev
from dynflowdrive.data.synthetic.renderer import Renderer
from dynflowdrive.data.synthetic.world.raster import ground_raster
from dynflowdrive.data.synthetic.world.roads import RoadMap, generate_map, map_to_dict
from dynflowdrive.data.synthetic.world.simulate import EGO_START_S, WARMUP_SECONDS, SceneLog, Simulator
from dynflowdrive.data.synthetic.world.traffic import EGO_CENTRE_AHEAD, EGO_LENGTH, EGO_WIDTH
from dynflowdrive.errors import Interrupted, OutputError
from dynflowdrive.geometry import planar as geo
from dynflowdrive.geometry.cameras import make_rig
from dynflowdrive.io.files import atomic_write_text, file_record, save_npz
from dynflowdrive.io.outputs import staged_folder

SPLITS = ("train", "val", "test")  # the index seeds each split's scene streams: append, never reorder
MAX_SPEED = 14.0  # the highest speed limit, m/s
MAX_ATTEMPTS = 8


def ego_boxes(ego: np.ndarray) -> np.ndarray:
    """Ego boxes (S, 5) as (x, y, length, width, yaw) from rear-axle states (S, >=3)."""
    yaw = ego[:, 2]
    x = ego[:, 0] + EGO_CENTRE_AHEAD * np.cos(yaw)
    y = ego[:, 1] + EGO_CENTRE_AHEAD * np.sin(yaw)
    return np.stack([x, y, np.full_like(x, EGO_LENGTH), np.full_like(x, EGO_WIDTH), yaw], axis=1)


def expert_violations(log: SceneLog, road_map: RoadMap, tolerance: float = 0.02) -> tuple[int, int]:
    """Steps where the expert's box overlaps another road user's box, and steps where it leaves the road."""
    ego = shapely.polygons(geo.box_corners(ego_boxes(log.ego)))
    drivable = road_map.drivable_area().buffer(tolerance)
    outside = int((~shapely.contains(drivable, ego)).sum())
    collisions = 0
    for k in range(len(ego)):
        boxes = log.boxes[k, log.present[k]][:, [0, 1, 3, 4, 6]]
        if len(boxes) and shapely.intersects(shapely.polygons(geo.box_corners(boxes)), ego[k]).any():
            collisions += 1
    return collisions, outside


@dataclass
class SceneData:
    """One generated scene, ready to be written."""

    road_map: RoadMap
    log: SceneLog
    keyframe_steps: np.ndarray  # (K,) indices into the log
    images: np.ndarray  # (K, V, 3, H, W) uint8
    lidar: np.ndarray | None  # (K, 1, Hb, Wb) float16
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    camera_names: tuple[str, ...]
    attempts: int


def scene_seed(seed: int, split: str, index: int, attempt: int) -> np.random.SeedSequence:
    """The seed stream of one scene: splits and scenes never share a stream."""
    return np.random.SeedSequence([seed, SPLITS.index(split), index, attempt])


def log_steps(world: WorldConfig) -> int:
    """10 Hz steps in a scene's log: the key frames' span and the futures after it."""
    return int(round((world.scene_seconds + world.future_seconds) * world.sim_hz)) + 1


def scene_simulator(world: WorldConfig, seed: int, split: str, index: int, attempt: int,
                    simulator: type[Simulator] = Simulator) -> tuple[RoadMap, Simulator]:
    """One attempt's map and its traffic before the first step (``simulator`` may be a subclass)."""
    seconds = WARMUP_SECONDS + world.scene_seconds + world.future_seconds
    route_length = EGO_START_S + MAX_SPEED * seconds + 40.0
    rng = np.random.default_rng(scene_seed(seed, split, index, attempt))
    road_map = generate_map(rng, route_length, world.lanes_per_direction, world.parked_car_probability)
    return road_map, simulator(rng, road_map, 1.0 / world.sim_hz, world.vehicle_density,
                               world.pedestrians_per_crosswalk)


def simulate_scene(world: WorldConfig, seed: int, split: str, index: int) -> tuple[RoadMap, SceneLog, int]:
    """Draw a map and simulate its traffic until the expert drives the scene cleanly; returns the attempts made."""
    for attempt in range(MAX_ATTEMPTS):
        road_map, sim = scene_simulator(world, seed, split, index, attempt)
        log = sim.run(log_steps(world))
        if expert_violations(log, road_map) == (0, 0):
            return road_map, log, attempt + 1
    raise RuntimeError(f"scene {split}/{index}: the expert failed in {MAX_ATTEMPTS} attempts")


def render_scene(world: WorldConfig, road_map: RoadMap, log: SceneLog, keyframe_steps: np.ndarray,
                 renderer: Renderer) -> tuple[np.ndarray, np.ndarray | None]:
    """Camera images (K, V, 3, H, W) and, if enabled, LiDAR rasters at the key frames."""
    ground = ground_raster(road_map)
    kerbs = road_map.kerbs() if world.lidar else None
    images, lidar = [], []
    for step in keyframe_steps:
        pose = log.ego[step, :3]
        present = log.present[step]
        boxes = log.boxes[step, present][:, :7].astype(np.float64)
        colours = log.colours[present]
        images.append(renderer.render(ground, pose, boxes, colours))
        if world.lidar:
            lidar.append(lidar_bev(pose, boxes, kerbs, size=world.lidar_bev_size).astype(np.float16))
    return np.stack(images), (np.stack(lidar) if world.lidar else None)


def generate_scene(world: WorldConfig, seed: int, split: str, index: int) -> SceneData:
    """Generate, check and render one scene."""
    road_map, log, attempts = simulate_scene(world, seed, split, index)
    keyframe_steps = np.arange(world.num_keyframes) * world.keyframe_every
    rig = make_rig(world.cameras, world.image_height, world.image_width, world.num_cameras)
    renderer = Renderer(rig, supersample=world.supersample)
    images, lidar = render_scene(world, road_map, log, keyframe_steps, renderer)
    return SceneData(road_map, log, keyframe_steps, images, lidar, rig.intrinsics, rig.extrinsics, rig.names,
                     attempts)


def log_arrays(log: SceneLog, keyframe_steps: np.ndarray) -> dict[str, np.ndarray]:
    """The arrays of ``log.npz`` that come from the simulation (the calibration is added by ``write_scene``)."""
    return {"ego": log.ego.astype(np.float64), "ego_s": log.ego_s.astype(np.float64), "boxes": log.boxes,
            "present": log.present, "types": log.types, "colours": log.colours, "route": log.route.astype(np.float64),
            "ego_red_light": log.ego_red_light.astype(np.float64),
            "ego_shape": np.array([EGO_LENGTH, EGO_WIDTH, EGO_CENTRE_AHEAD]), "keyframe_steps": keyframe_steps}


def write_scene(folder: Path, scene: SceneData) -> dict[str, int]:
    """Write one scene's files into ``folder``; returns counts for the manifest."""
    folder.mkdir(parents=True, exist_ok=True)
    np.save(folder / "images.npy", scene.images)
    if scene.lidar is not None:
        np.save(folder / "lidar.npy", scene.lidar)
    save_npz(folder / "log.npz", **log_arrays(scene.log, scene.keyframe_steps),
             intrinsics=scene.intrinsics.astype(np.float32), extrinsics=scene.extrinsics.astype(np.float32),
             camera_names=np.array(scene.camera_names))
    (folder / "map.json").write_text(json.dumps(map_to_dict(scene.road_map), separators=(",", ":")))
    return {"keyframes": len(scene.keyframe_steps), "attempts": scene.attempts}


def _job(args: tuple) -> tuple[str, int, dict, dict]:
    world, seed, split, index, tmp = args
    cv2.setNumThreads(1)  # the workers are the parallelism
    rel = f"{split}/scene_{index:05d}"
    counts = write_scene(Path(tmp) / rel, generate_scene(world, seed, split, index))
    files = {f"{rel}/{p.name}": file_record(p) for p in sorted((Path(tmp) / rel).iterdir())}
    return split, index, counts, files


def is_generated(out: Path, world: WorldConfig, seed: int) -> bool:
    """Whether ``out`` already holds a complete dataset of this world config and seed."""
    try:
        manifest = read_manifest(out)
    except ValueError:
        return False
    return manifest["world"] == config_to_dict(world) and manifest["seed"] == seed


def is_dataset_folder(path: Path) -> bool:
    """Whether ``path`` is a synthetic dataset this package wrote (its manifest says so), complete or not."""
    from dynflowdrive.io.outputs import json_format

    return json_format(Path(path) / MANIFEST) == FORMAT


def dataset_files(path: Path) -> set[str]:
    """The files of the dataset at ``path`` that its manifest lists, the manifest included (none for a folder
    that holds no dataset): what regenerating it replaces or removes; every other file there is kept."""
    from dynflowdrive.io.kinds import records

    files = records(path).get(MANIFEST, {})
    return set(files) if files.get(MANIFEST) == "dataset_manifest" else set()


def describe_world(world: dict, seed: object) -> str:
    """'100 / 20 / 20 train / val / test scenes, 6 nuscenes cameras, seed 0' for a message."""
    counts = " / ".join(str(world.get(f"{s}_scenes", "?")) for s in SPLITS)
    return f"{counts} train / val / test scenes, {world.get('cameras', '?')} cameras, seed {seed}"


def check_dataset_output(out: Path, world: WorldConfig, seed: int, overwrite: bool,
                         remedy: str = "pass --overwrite to replace it or choose another --out") -> None:
    """Refuse to write a dataset where something else is: a folder dynflowdrive did not make, or a dataset of
    another config or seed (unless ``overwrite``). A dataset of this config and seed may be regenerated.

    Raises:
        OutputError: one line naming ``out`` and what it holds; nothing there has been touched.
    """
    from dynflowdrive.io.outputs import check_folder_output

    state = check_folder_output(out, is_dataset_folder, overwrite, "a dataset", writes={MANIFEST: "dataset_manifest"})
    if state != "own" or overwrite or is_generated(out, world, seed):
        return
    try:
        manifest = json.loads((out / MANIFEST).read_text())
        found = describe_world(manifest.get("world") or {}, manifest.get("seed"))
    except (OSError, ValueError, AttributeError):
        found = "an unreadable manifest"
    raise OutputError(f"{out}: holds another dataset ({found}) than the one asked for "
                      f"({describe_world(config_to_dict(world), seed)}); {remedy}")


def ensure_dataset(root: Path, world: WorldConfig, seed: int, progress: bool = True) -> bool:
    """Generate the world into ``root`` unless it already holds it (the main job, ``ablate``); returns whether
    it generated. Another dataset or someone else's folder at ``root`` is refused, never replaced.
    """
    if is_generated(root, world, seed):
        return False
    check_dataset_output(root, world, seed, overwrite=False, remedy="set data.path to another folder, or replace "
                         f"it with `dynflowdrive generate --out {root} --overwrite`")
    generate_dataset(root, world, seed, progress=progress)
    return True


def _ignore_interrupts() -> None:
    """Pool workers leave Ctrl-C to the parent, which stops them (one message, not one traceback each)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _start_pool(processes: int) -> multiprocessing.pool.Pool:
    """A spawn pool whose workers ignore Ctrl-C from their first instruction: an ignored signal stays ignored
    across exec, so the parent ignores it while it starts them (a worker still importing would otherwise print
    a traceback of its own). The workers' NumPy is capped below AVX-512 (numpy_dispatch.py)."""
    context = multiprocessing.get_context("spawn")
    variable, before = numpy_dispatch.VARIABLE, os.environ.get(numpy_dispatch.VARIABLE)
    os.environ[variable] = numpy_dispatch.capped_environment(os.environ)[variable]  # what the workers start with
    main = threading.current_thread() is threading.main_thread()  # only the main thread may set handlers
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        return context.Pool(processes, initializer=_ignore_interrupts)
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
        if before is None:
            del os.environ[variable]
        else:
            os.environ[variable] = before


def _run_jobs(args: list[tuple], workers: int, bar: tqdm) -> list[tuple]:
    results = []
    # in this process only when its NumPy is capped, as the workers' is: the files must not depend on the CPU
    if (workers > 1 and len(args) > 1) or numpy_dispatch.uncapped():
        with _start_pool(min(workers, len(args))) as pool:
            for result in pool.imap_unordered(_job, args):  # the context terminates the workers on Ctrl-C
                results.append(result)
                bar.update()
    else:
        for a in args:
            results.append(_job(a))
            bar.update()
    return results


def generate_dataset(out: str | Path, world: WorldConfig, seed: int = 0, progress: bool = True,
                     overwrite: bool = False) -> dict:
    """Generate the train and val splits into ``out`` atomically and return the manifest.

    Args:
        out: the dataset folder; replaced only once the new dataset is complete, and only the files its old
            manifest lists: every other file there is kept.
        world: the world config (scene counts, cameras, traffic, ...).
        seed: the dataset seed; the same seed and config give identical files.
        progress: show a progress bar.
        overwrite: write ``out`` even when it holds another dataset or files dynflowdrive did not make (those
            are kept).
    Returns:
        The manifest that was written to ``out/manifest.json``.
    Raises:
        OutputError: ``out`` holds something else (see :func:`check_dataset_output`), or another process is
            writing it; checked before any scene is generated.
        Interrupted: Ctrl-C; ``out`` is as it was.
    """
    from dynflowdrive.io.outputs import clean_stale_staging, output_lock

    out = Path(out)
    with output_lock(out):
        clean_stale_staging(out)  # a killed run's staging folder
        check_dataset_output(out, world, seed, overwrite)
        try:
            return _generate(out, world, seed, progress)
        except KeyboardInterrupt:
            raise Interrupted(f"generate interrupted; {out} is as it was before") from None


def _generate(out: Path, world: WorldConfig, seed: int, progress: bool) -> dict:
    start = time.perf_counter()
    jobs = [(split, i) for split in SPLITS for i in range(getattr(world, f"{split}_scenes"))]
    with staged_folder(out, dataset_files, "a dataset") as tmp:
        args = [(world, seed, split, i, str(tmp)) for split, i in jobs]
        bar = tqdm(total=len(args), desc="generating scenes", unit="scene", disable=not progress)
        try:
            results = _run_jobs(args, world.workers, bar)
        finally:
            bar.close()
        results.sort(key=lambda r: (SPLITS.index(r[0]), r[1]))
        splits = {s: {"scenes": 0, "keyframes": 0} for s in SPLITS if s != "test" or world.test_scenes}
        files: dict[str, dict] = {}
        redrawn = 0
        for split, _index, counts, scene_files in results:
            splits[split]["scenes"] += 1
            splits[split]["keyframes"] += counts["keyframes"]
            redrawn += counts["attempts"] - 1
            files.update(scene_files)
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "generator": f"dynflowdrive {__version__}",
            "seed": seed,
            "world": config_to_dict(world),
            "splits": splits,
            "redrawn_scenes": redrawn,
            "generate_seconds": round(time.perf_counter() - start, 1),
            "files": files,
        }
        atomic_write_text(tmp / MANIFEST, json.dumps(manifest, indent=1))
    return manifest
