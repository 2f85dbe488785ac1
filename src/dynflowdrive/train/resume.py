"""Resume after a crash: the whole training state in one checksummed safetensors file, written atomically.

``OUT/checkpoints/resume.safetensors`` holds Lightning's checkpoint dict (the module's weights with the
world model, the optimiser's moments, the LR schedule, the loop counters, the callbacks' states) plus the RNG
states (torch, CUDA, NumPy, Python) and the data position (epoch, samples of it consumed). Its tensors are
safetensors tensors; everything else is JSON in the file's header (``state``), with a SHA-256 over both
(``sha256``). Nothing is pickled: Lightning's own ``.ckpt`` files are pickles, so :class:`SafetensorsCheckpointIO`
replaces Lightning's checkpoint IO and the Trainer never writes or reads one.

The state is written every ``train.resume_every`` optimiser steps (mid-epoch) and at every epoch end (after
validation and ``last`` / ``best``), each time through a temporary file and a rename, so a crash at any
moment leaves the previous state or the new one. ``dynflowdrive train --resume`` hands it to
``Trainer.fit(ckpt_path=...)``; :class:`ResumeState` then puts the sampler at the saved position, restores the
RNG states when training starts (after Lightning's sanity check, which draws random numbers too) and
rewrites ``csv/metrics.csv`` up to the saved step. A resumed run on the same machine therefore repeats the
uninterrupted one bit for bit (tests/test_reliability.py). Under DDP the state is rank 0's: every rank is
seeded alike and draws alike, so rank 0's RNG state is every rank's.

A resume refuses a config that differs from the run's in anything but :data:`RESUMABLE_CHANGES`.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import random
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.fabric.plugins import CheckpointIO
from lightning.pytorch.loggers import CSVLogger

from dynflowdrive.config import Config, config_from_dict, config_to_dict
from dynflowdrive.data.sampler import EpochSampler
from dynflowdrive.errors import CheckpointError, MissingInputError
from dynflowdrive.io.files import atomic_write_text, read_safetensors, write_safetensors
from dynflowdrive.train.faults import check_finite_state

RESUME_FORMAT = "dynflowdrive-resume-v1"
RESUME_FILE = "resume.safetensors"
# Config fields a resumed run may change: how long to train, how often to log, validate and save, the
# gradient clip (the usual remedy after a NaN), and where and on how many processes it runs.
RESUMABLE_CHANGES = ("train.max_epochs", "train.max_steps", "train.log_every", "train.val_every",
                     "train.resume_every", "train.grad_clip", "train.devices", "train.num_nodes", "train.strategy",
                     "train.accelerator", "data.workers", "data.path", "pdm.velocity_regulariser")
_TENSOR, _TUPLE, _DICT, _FLOAT = "__tensor__", "__tuple__", "__dict__", "__float__"


# --------------------------------------------------------------------------------------------------
# Nested checkpoint dict <-> (JSON-able skeleton, flat tensors)


def encode_state(value: Any, tensors: dict[str, torch.Tensor], where: str = "checkpoint") -> Any:
    """The JSON-able skeleton of ``value``; its tensors are moved (as CPU copies) into ``tensors``.

    Tuples, dicts with non-string keys and non-finite floats get tagged forms so that :func:`decode_state`
    gives back exactly the same types (optimiser states are keyed by int, RNG states are tuples).

    Raises:
        TypeError: naming the entry whose type would need pickling.
    """
    if isinstance(value, torch.Tensor):
        name = str(len(tensors))
        tensors[name] = value.detach().to("cpu", copy=True).contiguous()  # copies share no memory
        return {_TENSOR: name}
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else {_FLOAT: repr(value)}
    if isinstance(value, tuple):
        return {_TUPLE: [encode_state(v, tensors, f"{where}[{i}]") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [encode_state(v, tensors, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        if all(isinstance(k, str) and not k.startswith("__") for k in value):
            return {k: encode_state(v, tensors, f"{where}.{k}") for k, v in value.items()}
        return {_DICT: [[encode_state(k, tensors, where), encode_state(v, tensors, f"{where}[{k!r}]")]
                        for k, v in value.items()]}
    raise TypeError(f"{where} is a {type(value).__name__}: a resume state holds only tensors and JSON data")


def decode_state(value: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """The inverse of :func:`encode_state`."""
    if isinstance(value, list):
        return [decode_state(v, tensors) for v in value]
    if not isinstance(value, dict):
        return value
    if len(value) == 1:
        (tag, inner), = value.items()
        if tag == _TENSOR:
            return tensors[inner]
        if tag == _TUPLE:
            return tuple(decode_state(v, tensors) for v in inner)
        if tag == _DICT:
            return {decode_state(k, tensors): decode_state(v, tensors) for k, v in inner}
        if tag == _FLOAT:
            return float(inner)
    return {k: decode_state(v, tensors) for k, v in value.items()}


def state_digest(tensors: dict[str, torch.Tensor], skeleton: str) -> str:
    """Hex SHA-256 over the skeleton text and every tensor's name, dtype, shape and bytes."""
    digest = hashlib.sha256(skeleton.encode())
    for name in sorted(tensors, key=int):
        tensor = tensors[name]
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy())
    return digest.hexdigest()


def write_resume_state(path: str | Path, checkpoint: dict[str, Any]) -> None:
    """Write a Lightning checkpoint dict as a resume state (atomically; refused if the weights are not finite)."""
    check_finite_state(checkpoint.get("state_dict", {}), path)
    tensors: dict[str, torch.Tensor] = {}
    skeleton = json.dumps(encode_state(checkpoint, tensors), allow_nan=False)
    write_safetensors(path, tensors, {"format": RESUME_FORMAT, "state": skeleton,
                                      "sha256": state_digest(tensors, skeleton)})


def read_resume_state(path: str | Path) -> dict[str, Any]:
    """The Lightning checkpoint dict of a resume state, after checking its format and SHA-256.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: one line: pickled, truncated, corrupted or not a resume state.
    """
    tensors, metadata = read_safetensors(path)
    if metadata.get("format") != RESUME_FORMAT:
        raise CheckpointError(f"{path}: not a resume state of dynflowdrive (format {metadata.get('format')!r})")
    skeleton = metadata.get("state", "")
    if state_digest(tensors, skeleton) != metadata.get("sha256"):
        raise CheckpointError(f"{path}: its contents do not match the SHA-256 it records: the file is corrupted")
    return decode_state(json.loads(skeleton), tensors)


class SafetensorsCheckpointIO(CheckpointIO):
    """Lightning's checkpoint IO through :func:`write_resume_state` / :func:`read_resume_state`.

    Args:
        preloaded: a checkpoint dict already read (and checked) by the caller, returned for its path.
    """

    def __init__(self, preloaded: tuple[Path, dict[str, Any]] | None = None) -> None:
        self.preloaded = preloaded

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None) -> None:
        """Write ``checkpoint`` to ``path``."""
        write_resume_state(path, checkpoint)

    def load_checkpoint(self, path: Any, map_location: Any | None = None,
                        weights_only: bool | None = None) -> dict[str, Any]:
        """Read ``path`` (tensors stay on the CPU; Lightning moves them)."""
        if self.preloaded is not None and Path(path) == self.preloaded[0]:
            checkpoint, self.preloaded = self.preloaded[1], None
            return checkpoint
        return read_resume_state(path)

    def remove_checkpoint(self, path: Any) -> None:
        """Delete ``path``."""
        Path(path).unlink(missing_ok=True)


# --------------------------------------------------------------------------------------------------
# What Lightning's checkpoint does not hold: RNG states, the data position, the CSV log


def rng_state() -> dict[str, Any]:
    """The torch, CUDA, NumPy and Python RNG states of this process."""
    kind, keys, position, has_gauss, cached = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(position),
                       "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore the states of :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    numpy = state["numpy"]
    np.random.set_state((numpy["kind"], numpy["keys"].numpy().astype(np.uint32), numpy["pos"], numpy["has_gauss"],
                         numpy["cached_gaussian"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _csv_logger(trainer: L.Trainer) -> CSVLogger | None:
    return next((logger for logger in trainer.loggers if isinstance(logger, CSVLogger)), None)


def read_csv_rows(path: Path, before_step: int) -> list[dict[str, str]] | None:
    """The rows of a metrics CSV logged before optimiser step ``before_step`` (None without a file).

    A state written at global step G is followed by the training row of step G - 1 (the step just taken;
    Lightning logs it after the write and :class:`ResumeState` flushes it at the next batch), which is kept,
    and by rows of steps >= G, which the resumed run logs again and are dropped.
    """
    if not path.is_file():
        return None
    with open(path, newline="") as handle:
        return [row for row in csv.DictReader(handle) if row.get("step") and int(float(row["step"])) < before_step]


def as_epoch_boundary(fit_loop: dict[str, Any]) -> None:
    """Rewrite Lightning's fit-loop progress saved in ``on_train_epoch_end`` as the state between two epochs.

    Lightning restarts a state saved at an epoch's end by running that epoch's end again, and, without a
    validation loop, one more batch of it (measured: epoch ends at steps 2, 2, 4 or 2, 3, 5 instead of 2, 4, 6
    after resuming from step 2). Here the epoch counts as completed and the batch, scheduler, optimiser and
    validation counters of the current epoch as not begun, so the resumed run starts the next epoch at its
    first batch, as the uninterrupted run does. Totals are kept (the global step comes from them).
    """
    for which in ("total", "current"):
        progress = fit_loop["epoch_progress"][which]
        progress["completed"] = progress["processed"]
    for key, value in fit_loop.items():
        if key.startswith("epoch_loop.") and key.endswith("_progress") and isinstance(value, dict):
            _zero_current(value)
    if "epoch_loop.batch_progress" in fit_loop:
        fit_loop["epoch_loop.batch_progress"]["is_last_batch"] = False
    if "epoch_loop.val_loop.batch_progress" in fit_loop:
        fit_loop["epoch_loop.val_loop.batch_progress"]["is_last_batch"] = False


def _zero_current(progress: dict[str, Any]) -> None:
    """Set every ``current`` counter under a saved progress record to 0."""
    for key, value in progress.items():
        if key == "current" and isinstance(value, dict):
            for counter in value:
                value[counter] = 0
        elif isinstance(value, dict):
            _zero_current(value)


class ResumeState(L.Callback):
    """Writes the resume state and, when a run resumes, restores the data position, the RNG and the CSV log.

    Args:
        path: the resume state file.
        every: optimiser steps between mid-epoch writes; 0 writes at epoch ends only.
        sampler: the training sampler, put at the saved position on restore.
        global_batch: samples per optimiser step over all processes.
        csv_rows: on resume, the CSV rows logged up to the saved step, written back at the start of fit.
    """

    def __init__(self, path: Path, every: int, sampler: EpochSampler, global_batch: int,
                 csv_rows: list[dict[str, str]] | None = None) -> None:
        self.path, self.every, self.sampler, self.global_batch = Path(path), every, sampler, global_batch
        self.csv_rows = csv_rows
        self._position = (0, 0)  # (epoch, samples of it consumed) at the write in progress
        self._flush = False  # the CSV row of a write's step is logged after it: flush at the next batch
        self._rng: dict[str, Any] | None = None

    @property
    def state_key(self) -> str:
        """The key of this callback's state in the checkpoint."""
        return "ResumeState"

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        """Write every ``every`` steps, except after an epoch's last batch (the epoch end writes then)."""
        if self.every and trainer.global_step % self.every == 0 and batch_idx + 1 < trainer.num_training_batches:
            self._write(trainer, trainer.current_epoch, (batch_idx + 1) * self.global_batch)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Write after validation and last / best: the next epoch starts from its beginning."""
        self._write(trainer, trainer.current_epoch + 1, 0)

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        """Flush the CSV rows up to the last write's step, so that a crash keeps them."""
        if self._flush:
            self._save_csv(trainer)
            self._flush = False

    def _save_csv(self, trainer: L.Trainer) -> None:
        logger = _csv_logger(trainer) if trainer.is_global_zero else None
        if logger is not None:
            logger.save()

    def _write(self, trainer: L.Trainer, epoch: int, consumed: int) -> None:
        self._position = (epoch, consumed)
        self._save_csv(trainer)
        trainer.save_checkpoint(self.path, weights_only=False)
        self._flush = True

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        """Make an epoch-end state read as "epoch done, the next not begun" (:func:`as_epoch_boundary`)."""
        if self._position[1] == 0 and "loops" in checkpoint:
            as_epoch_boundary(checkpoint["loops"]["fit_loop"])

    def state_dict(self) -> dict[str, Any]:
        """The data position and the RNG states at the write in progress."""
        epoch, consumed = self._position
        return {"epoch": epoch, "consumed": consumed, "rng": rng_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Put the sampler at the saved position; keep the RNG states for :meth:`on_train_start`."""
        self.sampler.resume_at(state_dict["epoch"], state_dict["consumed"])
        self._rng = state_dict["rng"]

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Write the kept CSV rows back: Lightning's CSV writer deletes an existing metrics.csv when it starts."""
        logger = _csv_logger(trainer)
        if self.csv_rows is None or logger is None or not trainer.is_global_zero:
            return
        writer = logger.experiment
        header = sorted(set().union(*self.csv_rows)) if self.csv_rows else []
        text = io.StringIO()
        table = csv.DictWriter(text, fieldnames=header)
        table.writeheader()
        table.writerows(self.csv_rows)
        atomic_write_text(Path(writer.metrics_file_path), text.getvalue())
        writer.metrics_keys = list(header)  # its next save() appends under this header (or rewrites a wider one)
        self.csv_rows = None

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Restore the RNG states, after the sanity check and right before the first resumed step."""
        if self._rng is not None:
            set_rng_state(self._rng)
            self._rng = None


def check_resume_config(saved: dict[str, Any], config: Config, path: Path) -> None:
    """Refuse to resume a run whose config differs from ``config`` outside :data:`RESUMABLE_CHANGES`.

    Args:
        saved: the config dict the run was started with.
        config: the config given now.
        path: the resume state (named in the message).
    Raises:
        CheckpointError: naming the first differing dotted field and both values.
    """
    try:
        before = _flatten(config_to_dict(config_from_dict(saved)))
    except ValueError as error:
        raise CheckpointError(f"{path}: the run's config is not valid for this version ({error})") from None
    now = _flatten(config_to_dict(config))
    for key in sorted(set(before) | set(now)):
        if key not in RESUMABLE_CHANGES and before.get(key) != now.get(key):
            raise CheckpointError(f"{path}: the run was started with {key}={before.get(key)!r}, the config now gives "
                                  f"{now.get(key)!r}: a checkpoint from an incompatible config (resume with the "
                                  "run's config, see its checkpoints/last.json, or train into a new --out)")


def _flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def load_for_resume(path: Path, config: Config) -> dict[str, Any]:
    """The checked resume state of a run, refusing a missing or corrupted file or an incompatible config.

    Args:
        path: ``OUT/checkpoints/resume.safetensors``.
        config: the config of the resumed run.
    Returns:
        The Lightning checkpoint dict.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"{path.parent.parent}: nothing to resume, {path} does not exist "
                                "(train without --resume to start the run)")
    checkpoint = read_resume_state(path)
    check_resume_config(checkpoint.get("hyper_parameters", {}), config, path)
    return checkpoint
