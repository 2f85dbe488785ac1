"""The on-disk dataset format: versioned, checksummed, written atomically.

Layout (format version 1)::

    DIR/manifest.json                       format, version, resolved world config, seed, counts, checksums
    DIR/<split>/scene_<NNNNN>/images.npy    (K, V, 3, H, W) uint8 key-frame camera images (memory-mapped)
    DIR/<split>/scene_<NNNNN>/log.npz       10 Hz log: ego, boxes of every road user, calibration, key frames
    DIR/<split>/scene_<NNNNN>/map.json      lanes, junctions, crosswalks, drivable area, route
    DIR/<split>/scene_<NNNNN>/lidar.npy     (K, 1, Hb, Wb) float16 LiDAR BEV (only when enabled)

A dataset is written into a temporary folder beside DIR and renamed into place when complete, so an
interrupted run never leaves a folder that looks whole. The manifest lists every file's size and
SHA-256; loading refuses a dataset whose files are missing, truncated or changed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from dynflowdrive.errors import DatasetError
from dynflowdrive.io.files import sha256

FORMAT = "dynflowdrive-synthetic"
FORMAT_VERSION = 2  # 2: log.npz records ego_red_light
MANIFEST = "manifest.json"


def parse_manifest(path: Path, expected_format: str, expected_version: int, remedy: str) -> dict:
    """Read a manifest JSON and check its format name and version; errors are one line naming the file.

    Args:
        path: the manifest file.
        expected_format: the value its "format" field must have.
        expected_version: the value its "format_version" field must have.
        remedy: what the user should do about a version mismatch.
    Returns:
        The manifest.
    """
    try:
        manifest = json.loads(Path(path).read_text())
    except json.JSONDecodeError as error:
        raise DatasetError(f"{path}: not valid JSON ({error.msg} at line {error.lineno})") from None
    found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
    if found != expected_format:
        raise DatasetError(f"{path}: format must be {expected_format!r}, got {found!r}")
    if manifest.get("format_version") != expected_version:
        raise DatasetError(f"{path}: format_version must be {expected_version}, "
                           f"got {manifest.get('format_version')!r} ({remedy})")
    return manifest


def read_manifest(root: Path) -> dict:
    """Read and check DIR/manifest.json; every problem is one line naming the file."""
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"{root}: dataset folder does not exist (run `dynflowdrive generate --out {root}`)")
    if not root.is_dir():
        raise DatasetError(f"{root}: is not a folder")
    path = root / MANIFEST
    if not path.exists():
        if not any(root.iterdir()):
            raise DatasetError(f"{root}: dataset folder is empty (run `dynflowdrive generate --out {root}`)")
        raise DatasetError(f"{path}: manifest is missing, so {root} is not a complete dataset")
    manifest = parse_manifest(path, FORMAT, FORMAT_VERSION, "regenerate the dataset with this version of dynflowdrive")
    for key in ("splits", "files", "world", "seed"):
        if key not in manifest:
            raise DatasetError(f"{path}: field {key!r} is missing")
    return manifest


def check_files(root: Path, manifest: dict, names: list[str] | None = None, checksums: bool = False) -> None:
    """Check that the manifest's files exist with their recorded sizes (and checksums if asked).

    Raises:
        DatasetError: naming the first file that is missing, truncated or changed.
    """
    root = Path(root)
    records: dict[str, Any] = manifest["files"]
    for name in names if names is not None else sorted(records):
        record = records.get(name)
        path = root / name
        if record is None:
            raise DatasetError(f"{path}: not listed in {root / MANIFEST}")
        if not path.exists():
            raise DatasetError(f"{path}: file is missing")
        size = path.stat().st_size
        if size != record["bytes"]:
            raise DatasetError(f"{path}: truncated or changed: {size} bytes, the manifest says {record['bytes']}")
        if checksums and sha256(path) != record["sha256"]:
            raise DatasetError(f"{path}: checksum mismatch, the file is corrupted")


def split_files(dataset, suffixes: tuple[str, ...]) -> bytes:
    """The manifest records of the split's files ending in ``suffixes``, as canonical JSON (for a cache key)."""
    files = {name: record for name, record in dataset.manifest["files"].items()
             if name.startswith(f"{dataset.split}/") and name.endswith(suffixes)}
    return json.dumps(files, sort_keys=True).encode()


class LazyScenes:
    """Mixin for datasets stored one folder per scene: each process opens (and, unless ``verify`` is
    "none", checksums) a scene the first time it touches it. Subclasses set ``root``, ``manifest``,
    ``verify`` and ``index`` and call ``_scene`` with the scene's folder, files and opener."""

    root: Path
    manifest: dict
    verify: str
    index: list

    def __len__(self) -> int:
        return len(self.index)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_scenes"] = {}  # memory maps are reopened in each worker
        return state

    def _scene(self, i: int, rel: str, files: tuple[str, ...], open_scene: Any) -> Any:
        scenes = self.__dict__.setdefault("_scenes", {})
        if i not in scenes:
            if self.verify != "none":
                check_files(self.root, self.manifest, [f"{rel}/{f}" for f in files], checksums=True)
            try:
                scenes[i] = open_scene(self.root / rel)
            except DatasetError:  # already one line naming the file
                raise
            except (OSError, ValueError, KeyError) as error:
                raise DatasetError(f"{self.root / rel}: cannot be read ({error})") from None
        return scenes[i]

