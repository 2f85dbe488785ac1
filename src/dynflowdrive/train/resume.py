"""Resume after a crash: the whole training state in one checksummed safetensors file, written atomically.

``OUT/checkpoints/resume.safetensors`` holds Lightning's checkpoint dict (the module's weights with the
world model, the optimiser's moments, the LR schedule, the loop counters, the callbacks' states) plus the RNG
states (torch, CUDA, NumPy, Python) and the data position (epoch, samples of it consumed). Its tensors are
safetensors tensors; everything else is JSON in the file's header (``state``), with a SHA-256 over both
(``sha256``). Nothing is pickled: Lightning's own ``.ckpt`` files are pickles, so :class:`SafetensorsCheckpointIO`
replaces Lightning's checkpoint IO and the Trainer never writes or reads one.

The state is taken every ``train.resume_every`` optimiser steps (mid-epoch) and at every epoch end (after
validation and ``last`` / ``best``), and written through a temporary file and a rename, so a crash at any
moment leaves the previous state or the new one. A mid-epoch state is taken at the end of its step and
written at the start of the next batch: Lightning logs the CSV row of a step after the step's batch-end
hooks, so only then does ``csv/metrics.csv`` on disk hold every row before the state (it is flushed first),
whatever stops the run and wherever (Ctrl-C, SIGKILL, a crash); Ctrl-C during the flush and the write waits
until both are done. ``dynflowdrive train --resume`` hands the state to ``Trainer.fit(ckpt_path=...)``;
:class:`ResumeState` then puts the sampler at the saved position, restores the RNG states when training
starts (after Lightning's sanity check, which draws random numbers too), rewrites ``csv/metrics.csv`` up to
the saved step and sets the step its rows are logged under. A resumed run on the same machine therefore
repeats the uninterrupted one bit for bit, its CSV byte for byte (tests/test_reliability.py,
tests/test_resume_log.py). Under DDP the state is rank 0's: every rank is seeded alike and draws alike, so
rank 0's RNG state is every rank's.

A resume refuses a config that differs from the run's in anything but :data:`RESUMABLE_CHANGES`.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import random
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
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

    A state of global step G is written after the CSV was flushed with every row up to step G - 1 (the step
    just taken, and the validation row of an epoch end); rows of steps >= G, which the file may hold when the
    run went on after the state, the resumed run logs again, and they are dropped.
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


@contextmanager
def holding_ctrl_c() -> Iterator[None]:
    """Hold a Ctrl-C (SIGINT) that arrives inside the block and deliver it when the block is done, so that a
    write and what must precede it are never cut half-way. Outside the main thread (where no signal handler
    can be set) the block runs as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)
        if received:
            signal.raise_signal(signal.SIGINT)  # to the handler that was there: KeyboardInterrupt, as ever


class ResumeState(L.Callback):
    """Writes the resume state and, when a run resumes, restores the data position, the RNG and the CSV log.

    Args:
        path: the resume state file.
        every: optimiser steps between mid-epoch states; 0 writes at epoch ends only.
        sampler: the training sampler, put at the saved position on restore.
        global_batch: samples per optimiser step over all processes.
        csv_rows: on resume, the CSV rows logged up to the saved step, written back at the start of fit.
    """

    def __init__(self, path: Path, every: int, sampler: EpochSampler, global_batch: int,
                 csv_rows: list[dict[str, str]] | None = None) -> None:
        self.path, self.every, self.sampler, self.global_batch = Path(path), every, sampler, global_batch
        self.csv_rows = csv_rows
        self._position = (0, 0)  # (epoch, samples of it consumed) at the state being taken
        self._pending: dict[str, Any] | None = None  # a mid-epoch state taken, written at the next batch's start
        self._rng: dict[str, Any] | None = None
        self._restored = False  # the logging step is set at the first resumed batch

    @property
    def state_key(self) -> str:
        """The key of this callback's state in the checkpoint."""
        return "ResumeState"

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        """Take a state every ``every`` steps, except after an epoch's last batch (the epoch end writes then); it
        is written once the step's CSV row is logged (:meth:`on_train_batch_start`)."""
        if self.every and trainer.global_step % self.every == 0 and batch_idx + 1 < trainer.num_training_batches:
            self._position = (trainer.current_epoch, (batch_idx + 1) * self.global_batch)
            checkpoint = trainer._checkpoint_connector.dump_checkpoint(weights_only=False)
            # copies: the next optimiser step changes the weights and moments in place
            self._pending = apply_to_tensors(checkpoint, lambda tensor: tensor.detach().clone())

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        """Write the state taken at the last step (its CSV row is logged by now); on the first resumed batch, log
        under the number of optimiser steps taken."""
        if self._restored:
            # Lightning's restart counts one step too many for its logging step when the state is an epoch
            # end's and train.max_steps is set (every row after it read step + 1, measured); each batch of this
            # package steps the optimiser once, so the logging step is the global step
            trainer.fit_loop.epoch_loop._batches_that_stepped = trainer.global_step
            self._restored = False
        self._write_pending(trainer)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Write after validation and last / best: the next epoch starts from its beginning."""
        self._write_pending(trainer)
        self._position = (trainer.current_epoch + 1, 0)
        checkpoint = trainer._checkpoint_connector.dump_checkpoint(weights_only=False)
        self._write(trainer, checkpoint)

    def _write_pending(self, trainer: L.Trainer) -> None:
        if self._pending is not None:
            checkpoint, self._pending = self._pending, None
            self._write(trainer, checkpoint)

    def _write(self, trainer: L.Trainer, checkpoint: dict[str, Any]) -> None:
        """Flush the CSV rows logged so far, then write ``checkpoint`` (rank 0 writes; every rank waits)."""
        with holding_ctrl_c():
            logger = _csv_logger(trainer) if trainer.is_global_zero else None
            if logger is not None:
                logger.save()
            trainer.strategy.save_checkpoint(checkpoint, self.path)
            trainer.strategy.barrier("ResumeState.write")

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        """Make an epoch-end state read as "epoch done, the next not begun" (:func:`as_epoch_boundary`)."""
        if self._position[1] == 0 and "loops" in checkpoint:
            as_epoch_boundary(checkpoint["loops"]["fit_loop"])

    def state_dict(self) -> dict[str, Any]:
        """The data position and the RNG states at the state being taken."""
        epoch, consumed = self._position
        return {"epoch": epoch, "consumed": consumed, "rng": rng_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Put the sampler at the saved position; keep the RNG states for :meth:`on_train_start`."""
        self.sampler.resume_at(state_dict["epoch"], state_dict["consumed"])
        self._rng = state_dict["rng"]
        self._restored = True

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


def apply_to_tensors(value: Any, function: Callable[[torch.Tensor], torch.Tensor]) -> Any:
    """``value`` with ``function`` applied to every tensor in its nested dicts, lists and tuples."""
    if isinstance(value, torch.Tensor):
        return function(value)
    if isinstance(value, dict):
        return {key: apply_to_tensors(item, function) for key, item in value.items()}
    if isinstance(value, list):
        return [apply_to_tensors(item, function) for item in value]
    if isinstance(value, tuple):
        items = [apply_to_tensors(item, function) for item in value]
        return type(value)(*items) if hasattr(value, "_fields") else tuple(items)
    return value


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
