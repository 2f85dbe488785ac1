"""Files written whole or not at all, JSON, checksums and safetensors: the package's I/O floor.

Every layer may import this module; it imports nothing of the package but its errors. Safetensors are
read through :func:`read_safetensors`, the one checked path (a pickle is refused unread, a checksum or a
header that does not cover the file is a clear error), and written through :func:`write_safetensors`.
"""

from __future__ import annotations

import gc
import hashlib
import json
import os
import shutil
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load, save

from dynflowdrive.errors import CheckpointError, MissingInputError


def sha256(path: Path) -> str:
    """Hex SHA-256 of a file (``hashlib.file_digest`` reads into one reused buffer: 1 GB/s here, against
    0.6 GB/s for a loop of 4 MB reads, whose every block is a new bytes object)."""
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def module_digest(module: torch.nn.Module) -> str:
    """Hex SHA-256 over a module's state (names, shapes and values): the key of what a frozen module computes."""
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        digest.update(name.encode())
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(tensor.detach().float().cpu().numpy().tobytes())
    return digest.hexdigest()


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
def staging_dir(final: Path, before_swap: Callable[[Path, Path], None] | None = None) -> Iterator[Path]:
    """A temporary folder beside ``final`` that replaces it on success and is removed on failure.

    Args:
        final: the folder to replace.
        before_swap: called with (``final``, the temporary folder) once the block succeeded, right before the
            swap (``io.outputs.staged_folder`` carries the files the package did not write over); an error
            there removes the temporary folder and leaves ``final`` as it was.
    """
    final = Path(os.path.abspath(final))  # "." and ".." have no name to stage beside
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".partial", dir=final.parent))
    tmp.chmod(0o755)
    try:
        yield tmp
        if before_swap is not None:
            before_swap(final, tmp)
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


PICKLE_SIGNATURES = (b"PK\x03\x04", b"\x80")  # torch.save's zip archive, a raw pickle (protocol >= 2)


def write_safetensors(path: str | Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> str:
    """Write tensors as one safetensors file through a temporary file and a rename.

    Args:
        path: the target file (its folder is created).
        tensors: contiguous CPU tensors that share no memory.
        metadata: string entries of the file's header.
    Returns:
        The hex SHA-256 of the written file.
    """
    data = save(tensors, metadata=metadata)
    atomic_write_bytes(Path(path), data)
    return hashlib.sha256(data).hexdigest()


def read_safetensors(path: str | Path, sha256: str | None = None,
                     origin: str = "") -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The tensors and header metadata of a safetensors file, refusing anything else.

    The file is read whole and checked before any tensor is built: a pickle is refused without being
    unpickled (unpickling can run code), a wrong checksum or a header that does not cover the file means
    truncation or corruption.

    Args:
        path: the file.
        sha256: the expected hex SHA-256 of the whole file (from a sidecar), or None.
        origin: what recorded ``sha256``, for the message (e.g. the sidecar's path).
    Raises:
        FileNotFoundError: the file does not exist.
        CheckpointError: one line naming the file and what is wrong with it.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"checkpoint file {path} does not exist")
    data = path.read_bytes()
    if data.startswith(PICKLE_SIGNATURES) and data[8:9] != b"{":  # a safetensors header is JSON from byte 8
        raise CheckpointError(f"{path}: holds a pickle (torch.save or a Lightning .ckpt), which is never loaded "
                              "because unpickling can run code; checkpoints of this package are safetensors")
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise CheckpointError(f"{path}: SHA-256 differs from the one in {origin or 'its sidecar'}: the file is "
                              "truncated, corrupted or from another run")
    try:
        size = int.from_bytes(data[:8], "little")
        if len(data) < 8 or size > len(data) - 8:
            raise ValueError(f"its header claims {size} bytes, the file has {len(data)}")
        header = json.loads(data[8:8 + size])
        tensors = load(data)
    except Exception as error:  # safetensors raises its own error types; any of them means the same here
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise CheckpointError(f"{path}: not a readable safetensors file ({reason}); it is truncated, corrupted "
                              "or not a checkpoint") from None
    return tensors, dict(header.get("__metadata__") or {})
