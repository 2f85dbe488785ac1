"""Cache nuScenes samples in the package's own format (`dynflowdrive prepare-nuscenes`), and read them back.

Training reads the cache, not the devkit: no table loading (tens of seconds and gigabytes for
v1.0-trainval), no map or CAN bus parsing, and images already resized (JPEG, 640x360 by default).
Layout (format version 1)::

    OUT/manifest.json                    format, devkit version, source table checksums, settings, counts,
                                         every file's size and SHA-256
    OUT/<split>/<scene-name>/images.bin  the key frames' V camera JPEGs, concatenated
    OUT/<split>/<scene-name>/frames.npz  per key frame: JPEG offsets, calibration, GT, command inputs, agents,
                                         drivable raster, route, tokens, timestamps
    OUT/<split>/<scene-name>/scene.json  the scene's record: settings, file checksums, source checksum

A scene is written into a staging folder and renamed into place with its scene.json, so a scene folder
is either complete or absent: an interrupted run resumes by skipping finished scenes, and the manifest
(written last, deterministic: no times or paths of OUT) is identical to a clean run's. Scenes are stored
as sequences of key frames; ``next_images`` (any delta), shorter horizons and fewer agents are composed
at load time. The source checksums are the SHA-256 of every table file and, per scene, a digest of the
camera files read.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import shutil
from concurrent.futures import ThreadPoolExecutor, as_completed
from importlib import metadata
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from torch.utils.data import Dataset
from tqdm import tqdm

from dynflowdrive import __version__
from dynflowdrive.config import DataConfig, NuScenesConfig
from dynflowdrive.data.nuscenes.reader import (
    SPLITS,
    TABLES,
    NuScenesDataset,
    load_nuscenes,
    split_scene_names,
    vad_command,
)
from dynflowdrive.data.sample import Sample
from dynflowdrive.data.store import MANIFEST, LazyScenes, check_files, parse_manifest
from dynflowdrive.errors import DatasetError
from dynflowdrive.io.files import atomic_write_text, file_record, save_npz, sha256
from dynflowdrive.io.outputs import json_format, staged_folder

FORMAT = "dynflowdrive-nuscenes-cache"
FORMAT_VERSION = 1
SCENE_FILES = ("images.bin", "frames.npz", "scene.json")
PER_FRAME = ("intrinsics", "extrinsics", "ego_status", "gt_trajectory", "gt_trajectory_mask", "agent_boxes",
             "agent_types", "agent_mask", "agent_boxes_future", "agent_future_mask", "drivable_area", "route")


def cache_settings(options: NuScenesConfig, data: DataConfig) -> dict:
    """What a cache's content depends on besides the source (recorded in every scene and the manifest)."""
    return {"format_version": FORMAT_VERSION, "image_height": options.image_height,
            "image_width": options.image_width, "jpeg_quality": options.jpeg_quality, "origin": options.origin,
            "categories": options.categories, "box_filter": options.box_filter,
            "min_lidar_points": options.min_lidar_points, "can_bus": options.can_bus,
            "num_future": data.num_future, "max_agents": data.max_agents, "route_points": data.route_points,
            "drivable_cells": data.drivable_cells, "drivable_resolution": data.drivable_resolution}


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of a (3, H, W) RGB uint8 image."""
    ok, data = cv2.imencode(".jpg", np.ascontiguousarray(image.transpose(1, 2, 0)[..., ::-1]),
                            [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return data.tobytes()


def decode_jpeg(data: np.ndarray | bytes) -> np.ndarray:
    """(3, H, W) RGB uint8 image of JPEG bytes."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError("a cached JPEG cannot be decoded")
    return np.ascontiguousarray(image[..., ::-1].transpose(2, 0, 1))


def _source_digest(dataroot: Path, files: list[str]) -> str:
    digest = hashlib.sha256()
    for name in files:
        digest.update(f"{name}:{sha256(dataroot / name)}\n".encode())
    return digest.hexdigest()


def write_scene(dataset: NuScenesDataset, scene_index: int, folder: Path, settings: dict, tables: str) -> dict:
    """Compose every key frame of one scene and write its folder atomically; returns its scene.json record."""
    scene = dataset.scenes[scene_index]
    items = [i for i, (s, _, _) in enumerate(dataset.samples) if s == scene_index]
    quality = settings["jpeg_quality"]
    with staged_folder(folder, scene_files, "a cached scene") as tmp:
        blob, offsets, files = io.BytesIO(), [], []
        frames: dict[str, list] = {name: [] for name in PER_FRAME}
        tokens, timestamps = [], []
        for item in items:
            sample = dataset.compose(item, with_next=False)
            row = []
            for view in sample.images:
                jpeg = encode_jpeg(view, quality)
                row.append((blob.tell(), len(jpeg)))
                blob.write(jpeg)
            offsets.append(row)
            for name in PER_FRAME:
                frames[name].append(getattr(sample, name))
            tokens.append(sample.meta["token"])
            timestamps.append(sample.meta["timestamp"])
            files += sample.meta["camera_files"]
        (tmp / "images.bin").write_bytes(blob.getvalue())
        save_npz(tmp / "frames.npz", offsets=np.asarray(offsets, np.int64), tokens=np.array(tokens),
                 timestamps=np.asarray(timestamps, np.float64), **{k: np.stack(v) for k, v in frames.items()})
        record = {"scene": scene["name"], "split": dataset.split, "samples": len(items), "settings": settings,
                  "tables_sha256": tables, "location": sample.meta["location"],
                  "image_size": list(sample.images.shape[-2:]),
                  "source_sha256": _source_digest(dataset.dataroot, files),
                  "files": {name: file_record(tmp / name) for name in ("images.bin", "frames.npz")}}
        atomic_write_text(tmp / "scene.json", json.dumps(record, indent=1))
    return record


def scene_files(folder: Path) -> set[str]:
    """The files of the cached scene at ``folder`` that its ``scene.json`` lists, the record included (none
    where there is no record): what caching the scene again replaces; every other file there is kept."""
    try:
        record = json.loads((Path(folder) / "scene.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return set()
    files = record.get("files") if isinstance(record, dict) else None
    return {"scene.json", *files} if isinstance(files, dict) else set()


def _finished(folder: Path, settings: dict, tables: str) -> dict | None:
    """The scene.json record of a complete scene folder made with these settings and tables, else None."""
    try:
        record = json.loads((folder / "scene.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if record.get("settings") != settings or record.get("tables_sha256") != tables:
        raise DatasetError(f"{folder}: was prepared with other settings or another source "
                           f"({json.dumps(record.get('settings'))}); use another --out or remove the folder")
    return record


def prepare_nuscenes(dataroot: str | Path, version: str = "v1.0-trainval", out: str | Path = "data/nuscenes_cache",
                     splits: tuple[str, ...] | None = None, options: NuScenesConfig | None = None,
                     data: DataConfig | None = None, workers: int = 1, progress: bool = True,
                     overwrite: bool = False) -> dict:
    """Cache the official splits of a nuScenes version into ``out``; resumable, returns the manifest.

    Args:
        dataroot: the nuScenes folder.
        version: "v1.0-trainval", "v1.0-mini" or "v1.0-test".
        out: the cache folder; finished scenes already there are kept (they must match the settings).
        splits: which official splits (default: every split of the version with scenes present; a download
            that holds only some of the blobs prepares those, and the manifest's ``skipped`` says which not).
        options: image size, JPEG quality, frame, classes, filters, CAN bus (``NuScenesConfig``).
        data: the composition: horizon T, agents A, route points, drivable raster (``DataConfig``).
        workers: threads that prepare scenes in parallel (image decoding and encoding run outside the GIL).
        progress: show a progress bar.
        overwrite: write into an ``out`` folder that is not a cache of this package (nothing there is deleted).
    Returns:
        The manifest written to ``out/manifest.json``.
    Raises:
        DatasetError: a split named in ``splits`` has no scene present, or no split of the version has any.
        OutputError: ``out`` is a folder dynflowdrive did not make, or another process prepares it.
    """
    from dynflowdrive.io.outputs import check_folder_output, output_lock, staging_folders

    options, data = options or NuScenesConfig(), data or DataConfig()
    dataroot, out = Path(dataroot), Path(out)
    if version not in SPLITS:
        raise DatasetError(f"unknown nuScenes version {version!r} (valid: {', '.join(SPLITS)})")
    with output_lock(out):
        if check_folder_output(out, is_cache_folder, overwrite, "a nuScenes cache",
                               writes={MANIFEST: "cache_manifest"}) == "own":
            for split in (p for p in out.iterdir() if p.is_dir()):  # scene staging folders of a killed run
                for stale in staging_folders(split):
                    shutil.rmtree(stale, ignore_errors=True)
        return _prepare(dataroot, version, out, splits, options, data, workers, progress)


def is_cache_folder(path: Path) -> bool:
    """Whether ``path`` is a cache this package wrote: its manifest, or (before the first manifest) scene records."""
    return json_format(Path(path) / MANIFEST) == FORMAT or any(Path(path).glob("*/*/scene.json"))


def present_splits(nusc, dataroot: Path, version: str,
                   splits: tuple[str, ...] | None) -> tuple[list[str], list[str]]:
    """(the splits to prepare, a note per split left out) for the scenes of ``nusc``.

    Raises:
        DatasetError: a requested split has no scene present, or (``splits`` None) no split has any.
    """
    present = {scene["name"] for scene in nusc.scene}
    counts = {s: (sum(n in present for n in names), len(names))
              for s in (splits or tuple(SPLITS[version])) for names in [split_scene_names(version, s)]}
    missing = [s for s, (found, _) in counts.items() if not found]
    if splits and missing:
        raise DatasetError(f"{dataroot / version}: none of the {counts[missing[0]][1]} scenes of the official "
                           f"{missing[0]} split is present (--splits {' '.join(splits)})")
    chosen = [s for s in counts if s not in missing]
    if not chosen:
        raise DatasetError(f"{dataroot / version}: none of the scenes of the official splits "
                           f"({', '.join(counts)}) is present")
    return chosen, [f"split {s} skipped: none of its {counts[s][1]} official scenes is in {dataroot / version}"
                    for s in missing]


def _prepare(dataroot: Path, version: str, out: Path, splits: tuple[str, ...] | None, options: NuScenesConfig,
             data: DataConfig, workers: int, progress: bool) -> dict:
    nusc = load_nuscenes(dataroot, version)
    table_sums = {name: sha256(dataroot / version / f"{name}.json") for name in TABLES}
    tables = hashlib.sha256(json.dumps(table_sums, sort_keys=True).encode()).hexdigest()
    settings = cache_settings(options, data)
    records, jobs = {}, []
    chosen, skipped = present_splits(nusc, dataroot, version, splits)
    for split in chosen:
        # every key frame is cached; data.history only changes how samples are composed from the cache
        dataset = NuScenesDataset(dataroot, version, split, dataclasses.replace(data, history=False), options,
                                  nusc=nusc)
        for i, scene in enumerate(dataset.scenes):
            folder = out / split / scene["name"]
            record = _finished(folder, settings, tables)
            if record is None:
                jobs.append((dataset, i, folder))
            else:
                records[(split, scene["name"])] = record
    bar = tqdm(total=len(records) + len(jobs), initial=len(records), desc="preparing nuScenes scenes",
               unit="scene", disable=not progress)
    # threads, not processes: JPEG decoding, resizing and encoding release the GIL, and the tables are shared
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        pending = [pool.submit(write_scene, dataset, i, folder, settings, tables) for dataset, i, folder in jobs]
        try:
            for future in as_completed(pending):
                record = future.result()
                records[(record["split"], record["scene"])] = record
                bar.update()
        except BaseException:
            for future in pending:
                future.cancel()
            raise
    bar.close()
    manifest = {**_manifest(out, dataroot, version, settings, table_sums, records), "skipped": skipped}
    atomic_write_text(out / MANIFEST, json.dumps(manifest, indent=1))
    return manifest


def _manifest(out: Path, dataroot: Path, version: str, settings: dict, table_sums: dict, records: dict) -> dict:
    try:
        devkit = metadata.version("nuscenes-devkit")
    except metadata.PackageNotFoundError:
        devkit = "unknown"
    splits: dict[str, dict] = {}
    scenes, files = {}, {}
    for (split, name), record in sorted(records.items()):
        entry = splits.setdefault(split, {"scenes": 0, "samples": 0, "scene_names": []})
        entry["scenes"] += 1
        entry["samples"] += record["samples"]
        entry["scene_names"].append(name)
        scenes[name] = {k: record[k] for k in ("split", "samples", "location", "source_sha256")}
        for file_name, file in record["files"].items():
            files[f"{split}/{name}/{file_name}"] = file
        files[f"{split}/{name}/scene.json"] = file_record(out / split / name / "scene.json")
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "generator": f"dynflowdrive {__version__}",
            "devkit": f"nuscenes-devkit {devkit}",
            "source": {"dataroot": str(dataroot.resolve()), "version": version, "tables": table_sums},
            "settings": settings, "splits": splits, "scenes": scenes, "files": files}


def read_cache_manifest(root: str | Path) -> dict:
    """Read and check OUT/manifest.json of a cache; every problem is one line naming the file."""
    root = Path(root)
    path = root / MANIFEST
    if not root.is_dir():
        raise DatasetError(f"{root}: nuScenes cache does not exist (run `dynflowdrive prepare-nuscenes --out {root}`)")
    if not path.is_file():
        raise DatasetError(f"{path}: manifest is missing, so {root} is not a complete nuScenes cache "
                           "(rerun `dynflowdrive prepare-nuscenes`: it resumes)")
    return parse_manifest(path, FORMAT, FORMAT_VERSION, "prepare the cache again with this version of dynflowdrive")


class _CachedScene:
    def __init__(self, folder: Path, manifest: dict):
        self.images = np.memmap(folder / "images.bin", np.uint8, mode="r")
        with np.load(folder / "frames.npz", allow_pickle=False) as frames:
            self.frames = {key: frames[key] for key in frames.files}
        check_frames(folder, self.frames, manifest)


def check_frames(folder: Path, frames: dict[str, np.ndarray], manifest: dict) -> None:
    """Refuse a scene whose frames are not what the manifest says of them: its sample count, and the horizon,
    agents, route points and raster size of its ``settings`` (what the samples are cut and checked by).

    Raises:
        DatasetError: one line naming the manifest's field and the scene's frames.npz.
    """
    settings, name = manifest["settings"], folder.name
    found = {"scenes.samples": len(frames["offsets"]), "settings.num_future": frames["gt_trajectory"].shape[1],
             "settings.max_agents": frames["agent_boxes"].shape[1], "settings.route_points": frames["route"].shape[1],
             "settings.drivable_cells": frames["drivable_area"].shape[-1]}
    stated = {"scenes.samples": manifest["scenes"].get(name, {}).get("samples"), **{
        f"settings.{key}": settings[key] for key in ("num_future", "max_agents", "route_points", "drivable_cells")}}
    for field, value in found.items():
        if value != stated[field]:
            raise DatasetError(f"{folder.parents[1] / MANIFEST}: {field} is {stated[field]}, {folder / 'frames.npz'} "
                               f"holds {value}: the manifest does not describe its data")


class NuScenesCacheDataset(LazyScenes, Dataset):
    """Canonical samples of one split of a cache written by ``prepare_nuscenes``.

    Args:
        root: the cache folder.
        split: "train" or "val" ("test" for v1.0-test).
        data: the composition; num_future, max_agents and route_points may be smaller than the cache's
            (horizons and agents are cut, the command is recomputed on the shorter horizon), drivable_cells
            and drivable_resolution must equal it, delta is free.
        verify: "size" checks file sizes at open and each scene's checksums on first use; "full" checks every
            checksum at open; "none" trusts the files.
    """

    def __init__(self, root: str | Path, split: str = "train", data: DataConfig | None = None,
                 verify: Literal["none", "size", "full"] = "size"):
        self.root, self.split, self.data, self.verify = Path(root), split, data or DataConfig(), verify
        self.manifest = read_cache_manifest(self.root)
        if split not in self.manifest["splits"]:
            raise DatasetError(f"{self.root / MANIFEST}: no split {split!r} (has {', '.join(self.manifest['splits'])})")
        settings, cfg = self.manifest["settings"], self.data
        for name in ("num_future", "max_agents", "route_points"):
            if getattr(cfg, name) > settings[name]:
                raise DatasetError(f"{self.root}: data.{name} = {getattr(cfg, name)} exceeds the cache's "
                                   f"{settings[name]} (prepare the cache with it)")
        for name in ("drivable_cells", "drivable_resolution"):
            if getattr(cfg, name) != settings[name]:
                raise DatasetError(f"{self.root}: data.{name} = {getattr(cfg, name)} differs from the cache's "
                                   f"{settings[name]} (prepare the cache with it)")
        self.scene_names = self.manifest["splits"][split]["scene_names"]
        if verify != "none":
            prefix = f"{split}/"
            check_files(self.root, self.manifest, [n for n in self.manifest["files"] if n.startswith(prefix)],
                        checksums=verify == "full")
        first = 1 if self.data.history else 0  # with data.history a scene's first key frame has no past input
        self.index = [(i, k) for i, name in enumerate(self.scene_names)
                      for k in range(first, self.manifest["scenes"][name]["samples"])]

    def scene(self, i: int) -> _CachedScene:
        """The loaded scene ``i`` (verified on first use unless verify="none")."""
        return self._scene(i, f"{self.split}/{self.scene_names[i]}", SCENE_FILES,
                           lambda folder: _CachedScene(folder, self.manifest))

    def _images(self, scene: _CachedScene, k: int) -> np.ndarray:
        return np.stack([decode_jpeg(scene.images[start:start + length])
                         for start, length in scene.frames["offsets"][k]])

    def __getitem__(self, item: int) -> Sample:
        cfg = self.data
        scene_index, k = self.index[item]
        scene = self.scene(scene_index)
        f = {name: scene.frames[name][k] for name in PER_FRAME}
        steps, agents = cfg.num_future, cfg.max_agents
        images = self._images(scene, k)
        kn = k + cfg.delta
        next_valid = kn < len(scene.frames["offsets"])
        next_images = self._images(scene, kn) if next_valid else np.zeros_like(images)
        gt, valid = f["gt_trajectory"][:steps], f["gt_trajectory_mask"][:steps]
        name = self.scene_names[scene_index]
        meta = {"scene": name, "token": str(scene.frames["tokens"][k]), "keyframe": k,
                "timestamp": float(scene.frames["timestamps"][k]),
                "location": self.manifest["scenes"][name]["location"], "split": self.split}
        return Sample(
            images=images, next_images=next_images, next_valid=bool(next_valid), intrinsics=f["intrinsics"],
            extrinsics=f["extrinsics"], command=vad_command(gt[:, :2], valid), ego_status=f["ego_status"],
            gt_trajectory=gt, gt_trajectory_mask=valid, agent_boxes=f["agent_boxes"][:agents],
            agent_types=f["agent_types"][:agents], agent_mask=f["agent_mask"][:agents],
            agent_boxes_future=f["agent_boxes_future"][:steps, :agents],
            agent_future_mask=f["agent_future_mask"][:steps, :agents], drivable_area=f["drivable_area"],
            route=f["route"][:cfg.route_points], prev_images=self._images(scene, k - 1) if cfg.history else None,
            meta=meta)


def make_nuscenes_dataset(options: NuScenesConfig, data: DataConfig, split: str) -> Dataset:
    """The nuScenes split a run reads: the cache when ``options.cache`` is set, else the devkit tables.

    Raises:
        DatasetError: when the cache is set but not prepared (naming the prepare command), or the data is bad.
    """
    if options.cache:
        root = Path(options.cache)
        if not (root / MANIFEST).is_file():
            raise DatasetError(f"{root}: no nuScenes cache here; run `dynflowdrive prepare-nuscenes --dataroot "
                               f"{options.dataroot} --version {options.version} --out {root}` "
                               "(or set nuscenes.cache to \"\" to read the devkit tables directly)")
        return NuScenesCacheDataset(root, split, data)
    return NuScenesDataset(options.dataroot, options.version, split, data, options)
