"""Output paths: a command replaces only what this package made, and one process writes a path at a time.

Every command that writes checks its output path first and refuses, in one line and before any work, when
the path holds something this package did not make (:class:`~dynflowdrive.errors.OutputError`, exit 2);
``--overwrite`` lifts that refusal. What counts as "made here":

- a dataset folder: its ``manifest.json`` (synthetic world, nuScenes cache) or ``dynflowdrive_export.json`` (nuScenes
  export) of a dynflowdrive format;
- a run folder: ``run.json``, or a checkpoint sidecar of the checkpoint format;
- any other output folder (pictures, reports, tables): the :data:`MARKER` file this module writes into it;
- a single file: a JSON document whose ``format`` names dynflowdrive, a PNG whose ``Software`` text chunk
  does, an ``.npz`` with a ``dynflowdrive_format`` member, a safetensors file whose header metadata does.

A path that is the working directory or one of its parents is always refused: replacing it would pull the
folder out from under the process. Writers hold :func:`output_lock` while they work, a lock file beside the
path (``.NAME.lock``): a second process that asks for it refuses at once, and the kernel releases it when its
holder dies, even by SIGKILL. Under that lock, :func:`clean_stale_staging` removes the ``.NAME.*.partial``
staging folders that a killed writer left.
"""

from __future__ import annotations

import fcntl
import glob
import json
import os
import shutil
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import partial
from pathlib import Path

from dynflowdrive.errors import OutputError

MARKER = ".dynflowdrive.json"
FORMAT_PREFIX = "dynflowdrive"
# Names that never make a folder "not empty": the package's own locks
QUIET_NAMES = frozenset({".lock", MARKER})


def enclosing_refusal(path: Path) -> str | None:
    """Why ``path`` may never be replaced (it is the working directory or holds it), or None."""
    resolved, here = Path(path).resolve(), Path.cwd().resolve()
    if resolved == here or resolved in here.parents:
        return f"{path}: is the working directory or one of its parents ({resolved}), which is never replaced"
    return None


def is_empty_folder(path: Path) -> bool:
    """A folder that holds nothing but the package's own lock and marker files."""
    return path.is_dir() and all(p.name in QUIET_NAMES for p in path.iterdir())


def json_format(path: Path) -> str | None:
    """The ``format`` field of the JSON document at ``path``, or None (missing, unreadable, no such field)."""
    try:
        document = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    found = document.get("format") if isinstance(document, dict) else None
    return found if isinstance(found, str) else None


def is_own_file(path: Path) -> bool:
    """Whether the file at ``path`` was written by this package (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        return False
    suffix = path.suffix.lower()
    if suffix == ".json":
        return (json_format(path) or "").startswith(FORMAT_PREFIX)
    if suffix == ".png":
        from PIL import Image

        try:
            with Image.open(path) as image:
                return str(image.info.get("Software", "")).startswith(FORMAT_PREFIX)
        except OSError:
            return False
    if suffix == ".npz":
        try:
            with zipfile.ZipFile(path) as archive:
                return "dynflowdrive_format.npy" in archive.namelist()
        except (OSError, zipfile.BadZipFile):
            return False
    if suffix in (".safetensors", ".npy"):
        sidecar = path.with_suffix(".json")
        if sidecar.is_file() and (json_format(sidecar) or "").startswith(FORMAT_PREFIX):
            return True
        return suffix == ".safetensors" and FORMAT_PREFIX in _safetensors_metadata(path)
    return False


def _safetensors_metadata(path: Path) -> str:
    try:
        with open(path, "rb") as handle:
            size = int.from_bytes(handle.read(8), "little")
            if size > 100_000_000:
                return ""
            header = json.loads(handle.read(size))
    except (OSError, ValueError, UnicodeDecodeError):
        return ""
    return json.dumps(header.get("__metadata__") or {}) if isinstance(header, dict) else ""


def check_file_output(path: str | Path, overwrite: bool, flag: str = "--out") -> None:
    """Refuse to write the file ``path`` when something there was not made by this package.

    Raises:
        OutputError: ``path`` is a folder, or a file of someone else's and ``overwrite`` is false.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; {flag} names a file here")
    if path.exists() and not overwrite and not is_own_file(path):
        raise OutputError(f"{path}: exists and was not written by dynflowdrive; choose another {flag} or pass "
                          "--overwrite to replace it")


def check_folder_output(path: str | Path, own: Callable[[Path], bool], overwrite: bool, what: str,
                        flag: str = "--out") -> str:
    """Whether the folder output ``path`` may be written; refuses in one line when it may not.

    Args:
        path: the output folder.
        own: whether an existing, non-empty folder is one this package made (its manifest or sidecar).
        overwrite: the user passed ``--overwrite``: a folder of someone else's may be replaced too.
        what: what the command writes there, for the message (e.g. "a dataset").
        flag: the option that named the path.
    Returns:
        "new" (missing or empty), "own" (made by this package) or "foreign" (only with ``overwrite``).
    Raises:
        OutputError: the path is the working directory or a parent, or holds someone else's files.
    """
    path = Path(path)
    refusal = enclosing_refusal(path)
    if refusal:
        raise OutputError(f"{refusal}; choose another {flag}")
    if not path.exists() or is_empty_folder(path):
        return "new"
    if path.is_dir() and own(path):
        return "own"
    if overwrite:
        return "foreign"
    kind = "a folder" if path.is_dir() else "a file"
    raise OutputError(f"{path}: is {kind} that dynflowdrive did not make, where {what} would go; choose another "
                      f"{flag} or pass --overwrite to replace it")


def has_marker(path: Path) -> bool:
    """Whether the folder carries this package's :data:`MARKER`."""
    return (json_format(Path(path) / MARKER) or "").startswith(FORMAT_PREFIX)


def is_own_output(folder: Path, legacy: tuple[str, ...] = ()) -> bool:
    """Whether ``folder`` carries :data:`MARKER`, or one of the ``legacy`` files that marked it before markers."""
    return has_marker(folder) or any((Path(folder) / name).is_file() for name in legacy)


def claim_folder(path: str | Path, command: str, overwrite: bool, what: str, flag: str = "--out",
                 legacy: tuple[str, ...] = ()) -> Path:
    """Check the output folder of ``command`` (its own folders carry :data:`MARKER`), create it and mark it.

    Files already in a folder are kept; the command replaces only the files it writes itself.

    Args:
        path: the folder.
        command: the command that writes it, recorded in the marker.
        overwrite: write into a folder dynflowdrive did not make (nothing there is deleted).
        what: what goes there, for the message.
        flag: the option that named it.
        legacy: files that mark the command's own folder written before markers existed (e.g. ``summary.json``).
    """
    from dynflowdrive.io.files import atomic_write_text

    path = Path(path)
    check_folder_output(path, partial(is_own_output, legacy=legacy), overwrite, what, flag)
    path.mkdir(parents=True, exist_ok=True)
    if not has_marker(path):
        atomic_write_text(path / MARKER, json.dumps({"format": "dynflowdrive-output-v1", "command": command}) + "\n")
    return path


def lock_path(path: Path) -> Path:
    """The lock file of output ``path``: ``.NAME.lock`` beside it (the folder itself may be replaced whole)."""
    path = Path(os.path.abspath(path))  # normalised, symlinks kept: a linked dataset folder is replaced as a link
    return path.with_name(f".{path.name}.lock")


@contextmanager
def output_lock(path: str | Path, flag: str = "--out") -> Iterator[None]:
    """Hold the lock of output ``path`` while writing it; a second writer refuses at once.

    Raises:
        OutputError: another process holds the lock (it names that process).
    """
    with try_lock(lock_path(Path(path))) as owner:
        if owner is not None:
            raise OutputError(f"{path}: another dynflowdrive process (pid {owner}) is writing it; wait for it to "
                              f"finish or choose another {flag}")
        yield


@contextmanager
def try_lock(target: Path) -> Iterator[str | None]:
    """Hold the lock file ``target`` (it holds this process's pid) for the block and yield None; yield the
    holder's pid, as text, at once when another process (or another open of it here) holds it. The kernel
    releases the lock when its holder dies, even by SIGKILL; the file is removed on leaving the block."""
    target.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(target, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            yield owner
            return
        try:  # the holder before us may have removed the file between our open and our lock: take the new one
            same = os.fstat(fd).st_ino == os.stat(target).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    os.ftruncate(fd, 0)
    os.pwrite(fd, str(os.getpid()).encode(), 0)
    try:
        yield None
    finally:
        target.unlink(missing_ok=True)  # before the unlock: a waiting process then sees a new inode
        os.close(fd)


def staging_folders(parent: Path, name: str = "*") -> list[Path]:
    """The staging folders ``io.files.staging_dir`` makes for ``parent/NAME`` (``.NAME.<8 random>.partial``,
    and ``.NAME.old-<pid>`` for the folder it replaces); ``name`` may be a glob pattern."""
    patterns = (f".{name}.????????.partial", f".{name}.old-[0-9]*")
    return [p for pattern in patterns for p in Path(parent).glob(pattern) if p.is_dir()]


def clean_stale_staging(path: str | Path) -> list[Path]:
    """Remove the staging folders (:func:`staging_folders`) a killed writer of ``path`` left; call it while
    holding :func:`output_lock`. Returns what was removed."""
    path = Path(os.path.abspath(path))
    stale = staging_folders(path.parent, glob.escape(path.name))
    for folder in stale:
        shutil.rmtree(folder, ignore_errors=True)
    return stale
