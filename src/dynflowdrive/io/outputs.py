"""Output paths: a command replaces only files of the kinds it writes, and one process writes a path at a time.

Every file the package writes records its kind (``dynflowdrive.io.kinds``: a checkpoint's weights, a dataset's
manifest, a table, ...). Every command that writes checks its output paths first, in one line and before any
work (:class:`~dynflowdrive.errors.OutputError`, exit 2):

- a file of a kind the command writes is replaced;
- a file of another kind of the package's (a manifest, a checkpoint, a run record it did not write) is never
  replaced, ``--overwrite`` or not: losing a dataset's manifest to a metrics JSON is never what it means;
- any other file (the package did not write it) is replaced only with ``--overwrite``;
- an output folder is never a file, and a file output never a folder.

A folder output is the command's own when its record says so: a dataset's ``manifest.json``, a nuScenes
export's ``dynflowdrive_export.json``, a run's ``run.json`` (or a checkpoint sidecar), or the :data:`MARKER`
that :func:`claim_folder` writes; writing into any other non-empty folder needs ``--overwrite``. A file of
another kind of the package's at a name the command writes there is refused, ``--overwrite`` or not.
Nothing else in the folder is touched: a command that replaces its output whole (:func:`staged_folder`)
removes only the files its record lists and carries every other file over; ``train --overwrite`` removes
only the files its run record lists.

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
from collections.abc import Callable, Collection, Iterator, Mapping
from contextlib import contextmanager
from functools import partial
from pathlib import Path

from dynflowdrive.errors import OutputError
from dynflowdrive.io.kinds import MARKER, describe, file_kind

FORMAT_PREFIX = "dynflowdrive"
MARKER_FORMAT = "dynflowdrive-output-v1"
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


def check_file_output(path: str | Path, kinds: str | tuple[str, ...], overwrite: bool, flag: str = "--out") -> None:
    """Refuse to write the file ``path`` over a file of another kind (see the module docstring).

    Args:
        path: the file the command writes.
        kinds: the kind(s) (``dynflowdrive.io.kinds.KINDS``) the command writes there.
        overwrite: the user passed ``--overwrite``: a file the package did not write may be replaced.
        flag: the option that named the path, for the message.
    Raises:
        OutputError: ``path`` is a folder, a file of another kind of the package's, or a file of someone
            else's and ``overwrite`` is false.
    """
    path = Path(path)
    kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; {flag} names a file here")
    if not path.exists() and not path.is_symlink():
        return
    kind = file_kind(path)
    if kind in kinds:
        return
    if kind is not None:
        raise OutputError(f"{path}: holds {describe(kind)} written by dynflowdrive, and {flag} writes "
                          f"{describe(kinds)}; a file of another kind is never replaced, not even with "
                          f"--overwrite: choose another {flag}")
    if not overwrite:
        raise OutputError(f"{path}: exists and was not written by dynflowdrive; choose another {flag} or pass "
                          "--overwrite to replace it")


def check_folder_output(path: str | Path, own: Callable[[Path], bool], overwrite: bool, what: str,
                        flag: str = "--out", writes: Mapping[str, str] | None = None) -> str:
    """Whether the folder output ``path`` may be written; refuses in one line when it may not.

    Args:
        path: the output folder.
        own: whether an existing, non-empty folder is one this package made (its manifest or sidecar).
        overwrite: the user passed ``--overwrite``: a folder of someone else's may be written too.
        what: what the command writes there, for the message (e.g. "a dataset").
        flag: the option that named the path.
        writes: the files the command writes there (relative path -> kind): one of another kind of the
            package's is refused, ``overwrite`` or not (any other is the folder's to replace, in a folder of
            the command's own or, with ``overwrite``, of someone else's).
    Returns:
        "new" (missing or empty), "own" (made by this package) or "foreign" (only with ``overwrite``).
    Raises:
        OutputError: the path is a file, the working directory or a parent, holds someone else's files, or
            holds a file of another kind where the command writes one.
    """
    path = Path(path)
    refusal = enclosing_refusal(path)
    if refusal:
        raise OutputError(f"{refusal}; choose another {flag}")
    if (path.exists() or path.is_symlink()) and not path.is_dir():
        kind = file_kind(path)
        held = f"a file of {describe(kind)} written by dynflowdrive" if kind else "a file"
        raise OutputError(f"{path}: is {held}, where {what} would go; {flag} names a folder, which never replaces "
                          f"a file: choose another {flag}")
    for name, kind in (writes or {}).items():  # another kind of the package's there is never replaced
        check_file_output(path / name, kind, True, f"{flag} {path}")
    if not path.exists() or is_empty_folder(path):
        return "new"
    if own(path):
        return "own"
    if overwrite:
        return "foreign"
    raise OutputError(f"{path}: is a folder that dynflowdrive did not make, where {what} would go; choose another "
                      f"{flag} or pass --overwrite to replace it")


def has_marker(path: Path) -> bool:
    """Whether the folder carries this package's :data:`MARKER`."""
    return (json_format(Path(path) / MARKER) or "").startswith(FORMAT_PREFIX)


def is_own_output(folder: Path, legacy: tuple[str, ...] = ()) -> bool:
    """Whether ``folder`` carries :data:`MARKER`, or one of the ``legacy`` files that marked it before markers."""
    return has_marker(folder) or any((Path(folder) / name).is_file() for name in legacy)


def claim_folder(path: str | Path, command: str, overwrite: bool, what: str, flag: str = "--out",
                 legacy: tuple[str, ...] = (), writes: Mapping[str, str] | None = None) -> Path:
    """Check the output folder of ``command`` (its own folders carry :data:`MARKER`), create it and mark it.

    Files already in a folder are kept; the command replaces only the files it writes itself, of its kinds.

    Args:
        path: the folder.
        command: the command that writes it, recorded in the marker.
        overwrite: write into a folder dynflowdrive did not make (nothing there is deleted), and replace the
            files there that the command writes and dynflowdrive did not.
        what: what goes there, for the message.
        flag: the option that named it.
        legacy: files that mark the command's own folder written before markers existed (e.g. ``summary.json``).
        writes: the files of fixed names the command writes there (relative path -> kind): checked before any
            work and recorded in the marker (files of other names record their kind themselves).
    """
    path = Path(path)
    check_folder_output(path, partial(is_own_output, legacy=legacy), overwrite, what, flag, writes)
    record_files(path, command, writes or {})
    return path


def record_files(folder: str | Path, command: str, files: Mapping[str, str]) -> None:
    """Record in ``folder``'s :data:`MARKER` (written if missing) that ``command`` writes ``files`` there
    (relative path -> kind)."""
    from dynflowdrive.io.files import atomic_write_text

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    try:
        marker = json.loads((folder / MARKER).read_text()) if has_marker(folder) else {}
    except (OSError, ValueError):
        marker = {}
    recorded = marker.get("files") if isinstance(marker.get("files"), dict) else {}
    updated = {"format": MARKER_FORMAT, "command": marker.get("command", command), "files": {**recorded, **files}}
    if updated != marker:
        atomic_write_text(folder / MARKER, json.dumps(updated, indent=1) + "\n")


def remove_files(folder: str | Path, files: Collection[str]) -> list[Path]:
    """Remove the files ``files`` (paths relative to ``folder``, none outside it) that are there; folders are
    never removed. Returns what was removed."""
    removed = []
    for rel in sorted(files):
        if Path(rel).is_absolute() or ".." in Path(rel).parts:
            continue
        target = Path(folder) / rel
        if target.is_file() or target.is_symlink():
            target.unlink()
            removed.append(target)
    return removed


@contextmanager
def staged_folder(final: str | Path, owned: Callable[[Path], Collection[str]], what: str,
                  flag: str = "--out") -> Iterator[Path]:
    """A staging folder that replaces ``final`` once the block succeeds (``io.files.staging_dir``), keeping
    every file of the old ``final`` that the package did not write there.

    Args:
        final: the output folder.
        owned: the files of an existing ``final`` that its record lists (relative paths): these are the ones
            replaced or removed; every other file (and folder) is carried into the new one.
        what: what the command writes, for the message.
        flag: the option that named ``final``.
    Raises:
        OutputError: a file of the package's that ``owned`` does not list (another kind) is where the new
            folder has a file; nothing is replaced then.
    """
    from dynflowdrive.io.files import staging_dir

    carry = partial(_carry_over, owned=owned, what=what, flag=flag)
    with staging_dir(Path(final), before_swap=carry) as tmp:
        yield tmp


def _carry_over(old: Path, new: Path, owned: Callable[[Path], Collection[str]], what: str, flag: str) -> None:
    """Link every file, link and folder of ``old`` outside ``owned(old)`` into ``new`` (old stays as it is)."""
    if not old.is_dir():
        return
    mine = set(owned(old))
    theirs = {parent.as_posix() for rel in mine for parent in Path(rel).parents}  # folders the record implies
    kept: list[tuple[Path, str]] = []
    for root, folders, names in os.walk(old):
        base = Path(root)
        for name in [*names, *(f for f in folders if (base / f).is_symlink())]:
            source = base / name
            rel = source.relative_to(old).as_posix()
            if rel in mine:
                continue
            if _taken(new, rel):
                kind = file_kind(source)
                if kind is not None:
                    raise OutputError(f"{source}: holds {describe(kind)} written by dynflowdrive, where {what} puts a "
                                      f"file of its own; a file of another kind is never replaced, not even with "
                                      f"--overwrite: move it or choose another {flag}")
                continue  # someone else's file where the new folder has one: replaced (--overwrite)
            kept.append((source, rel))
        for name in folders:  # a folder of someone else's is kept even when empty
            rel = (base / name).relative_to(old).as_posix()
            if not (base / name).is_symlink() and rel not in theirs and not _taken(new, rel):
                kept.append((base / name, rel))
    for source, rel in kept:
        target = new / rel
        if source.is_dir() and not source.is_symlink():
            target.mkdir(parents=True, exist_ok=True)
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        if source.is_symlink():
            os.symlink(os.readlink(source), target)
            continue
        try:
            os.link(source, target)  # the same file under both names until the old folder goes
        except OSError:
            shutil.copy2(source, target)


def _taken(new: Path, rel: str) -> bool:
    """Whether ``new`` holds something at ``rel`` (or a file where one of its folders would be)."""
    target = new / rel
    if target.exists() or target.is_symlink():
        return True
    return any(parent.is_file() for parent in target.parents if parent != new and new in parent.parents)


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
    holding :func:`output_lock`. Returns what was removed.

    A writer killed between the two renames of its swap left no ``path`` but the folder it replaces
    (``.NAME.old-<pid>``): that folder is put back first, so nothing of it is lost.
    """
    path = Path(os.path.abspath(path))
    if not path.exists() and not path.is_symlink():
        for old in sorted(p for p in path.parent.glob(f".{glob.escape(path.name)}.old-[0-9]*") if p.is_dir())[:1]:
            os.replace(old, path)
    stale = staging_folders(path.parent, glob.escape(path.name))
    for folder in stale:
        shutil.rmtree(folder, ignore_errors=True)
    return stale
