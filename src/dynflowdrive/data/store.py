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

import gc
import hashlib
import json
import os
import shutil
import tempfile
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from dynflowdrive.errors import UserError

FORMAT = "dynflowdrive-synthetic"
FORMAT_VERSION = 2  # 2: log.npz records ego_red_light
MANIFEST = "manifest.json"


class DatasetError(UserError):
    """A dataset folder is missing, of another format, incomplete or corrupted."""


def sha256(path: Path) -> str:
    """Hex SHA-256 of a file (``hashlib.file_digest`` reads into one reused buffer: 1 GB/s here, against
    0.6 GB/s for a loop of 4 MB reads, whose every block is a new bytes object)."""
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def read_json(path: Path) -> Any:
    """A JSON file's document, decoded with the cyclic garbage collector paused.

    A decoded document holds no reference cycles, but a scene's map.json makes ~30,000 objects, and the
    collections their allocation triggers traverse every live object of the process (torch's included):
    decoding took 20 ms a scene that way, 3.4 ms without (bench/RESULTS.md).
    """
    text = Path(path).read_text()
    enabled = gc.isenabled()
    gc.disable()
    try:
        return json.loads(text)
    finally:
        if enabled:
            gc.enable()


def save_npz(path: Path, **arrays: np.ndarray) -> None:
    """Like ``np.savez`` (uncompressed) but byte-for-byte reproducible: fixed member timestamps."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as archive:
        for name, array in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with archive.open(info, "w", force_zip64=True) as handle:
                np.lib.format.write_array(handle, np.asanyarray(array), allow_pickle=False)


def file_record(path: Path) -> dict:
    """Size and checksum of a file, as the manifest stores them."""
    return {"bytes": path.stat().st_size, "sha256": sha256(path)}


def atomic_write_text(path: Path, text: str) -> None:
    """Write a text file through a temporary file and a rename."""
    atomic_write_bytes(path, text.encode())


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write a file through a temporary file in the same folder and a rename: never half written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            os.fchmod(handle.fileno(), 0o644)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextmanager
def staging_dir(final: Path) -> Iterator[Path]:
    """A temporary folder beside ``final`` that replaces it on success and is removed on failure."""
    final = Path(os.path.abspath(final))  # "." and ".." have no name to stage beside
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".partial", dir=final.parent))
    tmp.chmod(0o755)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        os.replace(final, old)
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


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

