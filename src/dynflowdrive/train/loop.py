"""`train(config, out_dir, data_train, data_val)`: the library function behind `dynflowdrive train`.

It seeds everything, builds the DataLoaders (``data.dataset.make_loader``, seeded shuffle), the
:class:`PlannerModule` and a Lightning Trainer (bf16 autocast only when a GPU is used, gradient clipping
by norm, TensorBoard + CSV loggers, a tqdm progress bar), and writes safetensors checkpoints with their
JSON sidecar after every epoch. Layout under ``out_dir``::

    checkpoints/last.safetensors, last.json   the latest weights, config, git revision, metrics so far
    checkpoints/best.safetensors, best.json   the epoch with the lowest val/l2 (when there is validation)
    tensorboard/   csv/metrics.csv
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from torch.utils.data import Dataset

from dynflowdrive.config import Config, TrainConfig
from dynflowdrive.data.dataset import make_loader
from dynflowdrive.train.checkpoint import save_checkpoint
from dynflowdrive.train.module import PlannerModule

BEST_METRIC = "val/l2"


def uses_gpu(train: TrainConfig) -> bool:
    """Whether the Trainer will run on a GPU."""
    return train.accelerator != "cpu" and torch.cuda.is_available()


def resolve_precision(train: TrainConfig) -> str:
    """The Trainer precision: ``auto`` is bf16-mixed when a GPU will be used, else full fp32."""
    if train.precision != "auto":
        return train.precision
    return "bf16-mixed" if uses_gpu(train) else "32-true"


class SafetensorsCheckpoint(L.Callback):
    """Writes ``last`` after every epoch and at the end of training, and ``best`` by val/l2."""

    def __init__(self, directory: Path, config: Config) -> None:
        self.directory = directory
        self.config = config
        self.history: list[dict] = []
        self.best = math.inf
        self.saved_step = -1

    def _save(self, trainer: L.Trainer, module: PlannerModule, name: str) -> Path:
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
        return save_checkpoint(self.directory / name, module.planner, self.config, metrics,
                               epoch=trainer.current_epoch, step=trainer.global_step, history=self.history)

    def on_train_epoch_end(self, trainer: L.Trainer, module: PlannerModule) -> None:
        """Record the epoch's metrics (validation has already run) and write ``last`` / ``best``."""
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
        self.history.append({"epoch": trainer.current_epoch, "step": trainer.global_step, **metrics})
        self._save(trainer, module, "last")
        self.saved_step = trainer.global_step
        if metrics.get(BEST_METRIC, math.inf) < self.best:
            self.best = metrics[BEST_METRIC]
            self._save(trainer, module, "best")

    def on_train_end(self, trainer: L.Trainer, module: PlannerModule) -> None:
        """Write ``last`` once more when max_steps stopped training in the middle of an epoch."""
        if trainer.global_step != self.saved_step:
            self._save(trainer, module, "last")
            self.saved_step = trainer.global_step


def train(config: Config, out_dir: str | Path, data_train: Dataset, data_val: Dataset | None = None, *,
          verbose: bool = True, callbacks: Sequence[L.Callback] = ()) -> Path:
    """Train the planner and return the path of the final checkpoint's weights.

    Args:
        config: the resolved config; ``train``, ``model``, ``loss``, ``data.workers`` and ``seed`` are read.
        out_dir: run directory (created); see the module docstring for its layout.
        data_train: map-style dataset of Sample records.
        data_val: optional validation dataset, evaluated every ``train.val_every`` epochs.
        verbose: show the progress bar and the model summary.
        callbacks: extra Lightning callbacks (tests use them to look at the trained module).
    Returns:
        ``out_dir/checkpoints/last.safetensors``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    L.seed_everything(config.seed, workers=True, verbose=False)
    module = PlannerModule(config)
    checkpoints = SafetensorsCheckpoint(out_dir / "checkpoints", config)
    extra = [TQDMProgressBar(refresh_rate=config.train.log_every)] if verbose else []
    trainer = L.Trainer(
        default_root_dir=out_dir,
        accelerator=config.train.accelerator,
        devices=1,
        precision=resolve_precision(config.train),
        max_epochs=config.train.max_epochs,
        max_steps=config.train.max_steps,
        gradient_clip_val=config.train.grad_clip or None,
        gradient_clip_algorithm="norm",
        logger=[TensorBoardLogger(out_dir, name="tensorboard", version=""),
                CSVLogger(out_dir, name="csv", version="")],
        callbacks=[checkpoints, *extra, *callbacks],
        enable_checkpointing=False,  # Lightning's checkpoints are pickles; ours are safetensors
        enable_progress_bar=verbose,
        enable_model_summary=verbose,
        log_every_n_steps=config.train.log_every,
        check_val_every_n_epoch=config.train.val_every,
    )
    batch_size, workers = config.train.batch_size, config.data.workers
    train_loader = make_loader(data_train, batch_size, shuffle=True, workers=workers, seed=config.seed,
                               pin_memory=uses_gpu(config.train))
    val_loader = None if data_val is None else make_loader(data_val, batch_size, shuffle=False, workers=workers)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*LeafSpec.*", category=FutureWarning)
        warnings.filterwarnings("ignore", message=r"Found \d+ module\(s\) in eval mode")  # the frozen VAE, on purpose
        trainer.fit(module, train_loader, val_loader)
    return checkpoints.directory / "last.safetensors"
