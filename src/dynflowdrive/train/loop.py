"""`train(config, out_dir, data_train, data_val)`: the library function behind `dynflowdrive train`.

It seeds everything, builds the DataLoaders (``data.loader.make_loader`` with an
``data.sampler.EpochSampler``: a seeded order per epoch, sharded over processes, resumable), the
:class:`PlannerModule` and a Lightning Trainer (bf16 autocast only when a GPU is used, gradient clipping
by norm, TensorBoard + CSV loggers, a tqdm progress bar), and writes safetensors checkpoints with their
JSON sidecar after every epoch. Layout under ``out_dir``::

    checkpoints/last.safetensors, last.json   the latest weights, config, git revision, metrics so far
    checkpoints/best.safetensors, best.json   the epoch with the lowest val/l2 (when there is validation)
    checkpoints/NAME.world.safetensors        with a world model: its training-time weights (for `visualize`)
    checkpoints/resume.safetensors            the whole training state, for ``resume=True`` (train/resume.py)
    tensorboard/   csv/metrics.csv

More processes are a config change: ``train.devices`` x ``train.num_nodes`` processes under Lightning's DDP
(``train.strategy``), launched by Lightning itself, torchrun or SLURM (README, "Multi-GPU and multi-node").
``train.batch_size`` is the global batch, so the optimisation is the same on any number of processes.
"""

from __future__ import annotations

import logging
import math
import shlex
import signal
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.trainer.states import TrainerStatus
from torch.utils.data import Dataset

from dynflowdrive.config import Config, TrainConfig
from dynflowdrive.data.loader import make_loader
from dynflowdrive.data.sampler import EpochSampler
from dynflowdrive.errors import Interrupted, UserError
from dynflowdrive.io.files import sha256
from dynflowdrive.model.world_models import check_world_model
from dynflowdrive.train.checkpoint import mark_complete, save_checkpoint, save_world_weights
from dynflowdrive.train.module import PlannerModule
from dynflowdrive.train.resume import (
    RESUME_FILE,
    ResumeState,
    SafetensorsCheckpointIO,
    load_for_resume,
    read_csv_rows,
)
from dynflowdrive.train.run_folder import (
    CONFIG_FILE,
    claimed_run,
    input_spec,
    is_global_rank_zero,
    write_resolved_config,
    write_run,
)

BEST_METRIC = "val/l2"


def uses_gpu(train: TrainConfig) -> bool:
    """Whether the Trainer will run on a GPU."""
    return train.accelerator != "cpu" and torch.cuda.is_available()


def check_accelerator(train: TrainConfig) -> None:
    """Refuse ``train.accelerator`` / ``train.devices`` that this machine cannot give, before any work.

    Raises:
        UserError: one line naming the field, what it asks for and what the machine has.
    """
    gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if train.accelerator == "gpu" and gpus == 0:
        raise UserError("train.accelerator=gpu: torch sees no CUDA GPU on this machine (torch.cuda.is_available() "
                        "is False); use train.accelerator=cpu or auto")
    if (train.accelerator == "gpu" or (train.accelerator == "auto" and gpus)) and train.devices > gpus:
        raise UserError(f"train.devices={train.devices}: this machine has {gpus} CUDA GPU(s); set train.devices "
                        f"to at most {gpus} (or train.accelerator=cpu for that many CPU processes)")


@contextmanager
def lightning_notes(shown: bool) -> Iterator[None]:
    """Lightning's info lines (the accelerator banner, its tips, "Restoring states ...") shown or not; its
    warnings always are."""
    logger = logging.getLogger("lightning.pytorch")
    level = logger.level
    if not shown:
        logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(level)


def resolve_precision(train: TrainConfig) -> str:
    """The Trainer precision: ``auto`` is bf16-mixed when a GPU will be used, else full fp32."""
    if train.precision != "auto":
        return train.precision
    return "bf16-mixed" if uses_gpu(train) else "32-true"


class SafetensorsCheckpoint(L.Callback):
    """Writes ``last`` after every epoch and at the end of training, and ``best`` by val/l2 (rank 0 only);
    its history and best value travel in the resume state."""

    def __init__(self, directory: Path, config: Config, inputs: dict | None = None) -> None:
        self.directory = directory
        self.config = config
        self.inputs = inputs
        self.history: list[dict] = []
        self.best = math.inf
        self.saved_step = -1

    def state_dict(self) -> dict:
        """History, best val/l2 and the step of the last write, for the resume state."""
        return {"history": self.history, "best": self.best, "saved_step": self.saved_step}

    def load_state_dict(self, state_dict: dict) -> None:
        """Continue the history and the best value of the interrupted run."""
        self.history, self.best, self.saved_step = state_dict["history"], state_dict["best"], state_dict["saved_step"]

    def _save(self, trainer: L.Trainer, module: PlannerModule, name: str, complete: bool = False) -> Path:
        if not trainer.is_global_zero:
            return self.directory / f"{name}.safetensors"
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
        world = save_world_weights(self.directory / name, module.state_dict())  # for `visualize`; None without one
        written = {"config": self.directory.parent / CONFIG_FILE, **({"world_weights": world} if world else {})}
        return save_checkpoint(self.directory / name, module.planner, self.config, metrics, written,
                               epoch=trainer.current_epoch, step=trainer.global_step, history=self.history,
                               inputs=self.inputs, complete=complete)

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
        """Write ``last`` once more, now marked complete (training only ends here when it finished), and mark
        ``best``'s sidecar complete too."""
        self._save(trainer, module, "last", complete=True)
        self.saved_step = trainer.global_step
        if trainer.is_global_zero and (self.directory / "best.json").is_file():
            mark_complete(self.directory / "best.json")


def prepare_trunk(module: PlannerModule, config: Config, datasets: Sequence[Dataset | None], verbose: bool) -> None:
    """With ``model.trunk``, fill the scene encoder's cache with the frozen trunk's features of every sample of
    ``datasets`` (read from ``model.trunk_cache_dir`` when an earlier run wrote them; model/trunk_store.py)."""
    if not config.model.trunk:
        return
    from dynflowdrive.model.trunk_store import prepare_trunk_features

    for dataset in datasets:
        if dataset is not None:
            prepare_trunk_features(module.planner.encoder, dataset, config.model.trunk_cache_dir,
                                   config.data.workers, progress=verbose)


def train(config: Config, out_dir: str | Path, data_train: Dataset, data_val: Dataset | None = None, *,
          verbose: bool = True, callbacks: Sequence[L.Callback] = (), resume: bool = False,
          overwrite: bool = False) -> Path:
    """Train the planner and return the path of the final checkpoint's weights.

    Args:
        config: the resolved config; ``train``, ``model``, ``loss``, ``data.workers`` and ``seed`` are read.
        out_dir: run directory (created); see the module docstring for its layout.
        data_train: map-style dataset of Sample records.
        data_val: optional validation dataset, evaluated every ``train.val_every`` epochs.
        verbose: show the progress bar and the model summary.
        callbacks: extra Lightning callbacks (tests use them to look at the trained module).
        resume: continue the run in ``out_dir`` from ``checkpoints/resume.safetensors``: weights, optimiser,
            schedule, RNG states and data position, so that it ends as the uninterrupted run would.
        overwrite: start anew in a folder that holds a run (its checkpoints, logs and record are removed) or
            someone else's files (kept); without it such a folder is refused (train/run_folder.py).
    Returns:
        ``out_dir/checkpoints/last.safetensors``.
    Raises:
        OutputError: ``out_dir`` holds a run or other files (see ``overwrite``), or another process trains it.
        CheckpointError: ``resume`` with a corrupted state, or with a config that differs from the run's.
        Interrupted: Ctrl-C; the run's record says so and ``resume`` continues it.
        NonFiniteLossError: a loss term became NaN or inf; the checkpoints on disk are the last good ones.
    """
    out_dir = Path(out_dir)
    check_world_model(config)  # a config error before the run folder is claimed
    check_accelerator(config.train)
    if len(data_train) == 0:
        raise UserError(f"{getattr(data_train, 'root', 'the training data')}: the train split holds no samples; "
                        "generate or prepare a dataset with train scenes")
    with claimed_run(out_dir, resume, overwrite) as start:
        resume_path = out_dir / "checkpoints" / RESUME_FILE
        restored = load_for_resume(resume_path, config) if resume else None
        if resume:
            check_resumed_files(out_dir, config)
        start()
        if is_global_rank_zero():
            root = getattr(data_train, "root", None)
            written = write_resolved_config(out_dir, config, root)
            # `train --resume --out OUT` reads the data (and config.yaml, checked against this SHA-256) when not told
            # otherwise (run_folder.check_run_config)
            where = {} if root is None else {"data": str(Path(root).resolve())}
            write_run(out_dir, "running", config_sha256=sha256(written), **where)
        return _fit(config, out_dir, data_train, data_val, verbose, callbacks, restored)


def check_resumed_files(out_dir: Path, config: Config) -> None:
    """Refuse to resume a run whose config names other files (a VAE, anchors, a trunk, ...) than the run read, as
    its last checkpoint binds them (``train/bound_files.py``); nothing to check before its first checkpoint."""
    from dynflowdrive.train.bound_files import check_named_files
    from dynflowdrive.train.checkpoint import checkpoint_record

    last = out_dir / "checkpoints" / "last.json"
    if last.is_file():
        check_named_files(checkpoint_record(last), config, last, "the resumed run")


def check_grid_views(config: Config, views: int) -> None:
    """Refuse a grid world latent sized for another rig than the data's: it holds a token per cell of each
    of ``camera_count(config.world)`` cameras."""
    from dynflowdrive.geometry.cameras import camera_count

    world = config.world_model
    if world.kind != "none" and world.features == "grid" and camera_count(config.world) != views:
        raise UserError(f"world.cameras: the grid world latent is sized for {camera_count(config.world)} cameras "
                        f"({config.world.cameras!r}), the training data has {views} views; set world.cameras "
                        "(and world.num_cameras) to the data's rig")


class PdmStage(L.Callback):
    """``model.pdm_head``: at the end of training, before the refine stage and the final checkpoint, fit the PDM
    head ``train.pdm_epochs`` epochs on the frozen planner's train-split modes and their PDM labels
    (``train/pdm_stage.py``), kept in ``pdm_labels/train.safetensors`` so that a resumed run reads them back.
    Every process fits the same head; rank 0 writes it. Its last epoch's loss is logged as ``train/pdm_stage``."""

    def __init__(self, data_train: Dataset, config: Config, verbose: bool, labels: Path | None = None) -> None:
        self.data_train, self.config, self.verbose, self.labels = data_train, config, verbose, labels

    def on_train_end(self, trainer: L.Trainer, module: PlannerModule) -> None:
        """Fit the head, in place, on the planner's device; rank 0 keeps the labels in the run folder."""
        from dynflowdrive.train.pdm_stage import fit_pdm_head

        labels = self.labels if trainer.is_global_zero else None
        history = fit_pdm_head(module.planner, self.data_train, self.config, self.verbose, labels)
        trainer.callback_metrics["train/pdm_stage"] = torch.tensor(history[-1])


class BevStage(L.Callback):
    """``model.bev_world``: at the end of training, before the PDM and refine stages and the final checkpoint, fit
    the BEV world model ``train.bev_epochs`` epochs on the frozen planner's train split and the logged BEV world
    state (``train/bev_stage.py``). Every process fits the same model; rank 0 writes it. Its last epoch's loss is
    logged as ``train/bev_stage``."""

    def __init__(self, data_train: Dataset, config: Config, verbose: bool) -> None:
        self.data_train, self.config, self.verbose = data_train, config, verbose

    def on_train_end(self, trainer: L.Trainer, module: PlannerModule) -> None:
        """Fit the model, in place, on the planner's device."""
        from dynflowdrive.train.bev_stage import fit_bev_world

        history = fit_bev_world(module.planner, self.data_train, self.config, progress=self.verbose)
        trainer.callback_metrics["train/bev_stage"] = torch.tensor(history[-1])


class RefineStage(L.Callback):
    """``model.refine``: at the end of training, before the final checkpoint is written, fit the refine head
    ``train.refine_epochs`` epochs on the frozen planner's train split (``train/refine_stage.py``). Every
    process fits the same head from the same data and seed; rank 0 writes it. Its last epoch's L1 is logged as
    ``train/refine_stage`` and so lands in the checkpoint's metrics. ``last`` holds the fitted head; ``best``,
    written during the steps, holds the unfitted one (it plans the chosen mode as it is)."""

    def __init__(self, data_train: Dataset, config: Config, verbose: bool) -> None:
        self.data_train, self.config, self.verbose = data_train, config, verbose

    def on_train_end(self, trainer: L.Trainer, module: PlannerModule) -> None:
        """Fit the head, in place, on the planner's device."""
        from dynflowdrive.train.refine_stage import fit_refine_head

        history = fit_refine_head(module.planner, self.data_train, self.config, progress=self.verbose)
        trainer.callback_metrics["train/refine_stage"] = torch.tensor(history[-1])


def _fit(config: Config, out_dir: Path, data_train: Dataset, data_val: Dataset | None, verbose: bool,
         callbacks: Sequence[L.Callback], restored: dict | None) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    train_config, workers = config.train, config.data.workers
    resume_path = out_dir / "checkpoints" / RESUME_FILE
    if data_val is not None and len(data_val) < train_config.world_size:
        raise UserError(f"the validation set has {len(data_val)} samples, fewer than the "
                         f"{train_config.world_size} processes of train.devices x train.num_nodes")
    first = data_train[0]
    check_grid_views(config, first.images.shape[0])
    L.seed_everything(config.seed, workers=True, verbose=False)
    module = PlannerModule(config)
    if module.world_model is not None:  # what its terms read from disk: stored latents, rendered futures, ...
        module.world_model.prepare(module.world_features, data_train, progress=verbose)
    prepare_trunk(module, config, (data_train, data_val), verbose)
    local_batch = train_config.batch_size // train_config.world_size
    sampler = EpochSampler(len(data_train), shuffle=True, seed=config.seed)
    train_loader = make_loader(data_train, local_batch, shuffle=True, workers=workers, seed=config.seed,
                               pin_memory=uses_gpu(train_config), sampler=sampler)
    val_loader = None if data_val is None else make_loader(
        data_val, local_batch, shuffle=False, workers=workers, sampler=EpochSampler(len(data_val), False, pad=False))
    checkpoints = SafetensorsCheckpoint(out_dir / "checkpoints", config, input_spec(first))
    labels = out_dir / "pdm_labels" / "train.safetensors"  # the modes' PDM labels, bound to the modes they score
    stages = [*([BevStage(data_train, config, verbose)] if config.model.bev_world else []),  # it may pick the mode
              *([PdmStage(data_train, config, verbose, labels)] if config.model.pdm_head else []),  # it picks the mode
              *([RefineStage(data_train, config, verbose)] if config.model.refine else [])]  # the refine head refines
    csv_rows = None if restored is None else read_csv_rows(out_dir / "csv" / "metrics.csv", restored["global_step"])
    state = ResumeState(resume_path, train_config.resume_every, sampler, train_config.batch_size, csv_rows)
    extra = [TQDMProgressBar(refresh_rate=config.train.log_every)] if verbose else []
    with lightning_notes(verbose):
        trainer = _trainer(config, out_dir, restored, [*stages, checkpoints, state, *extra, *callbacks], verbose)
        _run_fit(trainer, module, train_loader, val_loader, restored, out_dir, getattr(data_train, "root", None))
    weights = checkpoints.directory / "last.safetensors"
    if not weights.is_file() and trainer.is_global_zero:
        raise UserError(f"training in {out_dir} ended without a checkpoint (train.max_steps / train.max_epochs "
                        "allow no step?)")
    return weights


def _trainer(config: Config, out_dir: Path, restored: dict | None, callbacks: list[L.Callback],
             verbose: bool) -> L.Trainer:
    """The Lightning Trainer of a run; ``callbacks`` in the order they run (the PDM and refine stages before the
    final write; state writes after last / best at epoch ends)."""
    train_config = config.train
    resume_path = out_dir / "checkpoints" / RESUME_FILE
    return L.Trainer(
        default_root_dir=out_dir,
        accelerator=config.train.accelerator,
        devices=train_config.devices,
        num_nodes=train_config.num_nodes,
        strategy=train_config.strategy,
        plugins=[SafetensorsCheckpointIO(None if restored is None else (resume_path, restored))],
        use_distributed_sampler=False,  # EpochSampler shards: same global batches as one process, resumable
        precision=resolve_precision(config.train),
        max_epochs=config.train.max_epochs,
        max_steps=config.train.max_steps,
        gradient_clip_val=config.train.grad_clip or None,
        gradient_clip_algorithm="norm",
        logger=[TensorBoardLogger(out_dir, name="tensorboard", version=""),
                CSVLogger(out_dir, name="csv", version="")],
        callbacks=callbacks,
        enable_checkpointing=False,  # Lightning's checkpoints are pickles; ours are safetensors
        enable_progress_bar=verbose,
        enable_model_summary=verbose,
        log_every_n_steps=config.train.log_every,
        check_val_every_n_epoch=config.train.val_every,
    )


def _run_fit(trainer: L.Trainer, module: PlannerModule, train_loader: Any, val_loader: Any, restored: dict | None,
             out_dir: Path, data: Path | str | None) -> None:
    """``trainer.fit``, a Ctrl-C turned into :class:`Interrupted` whose message is the command that goes on."""
    resume_path = out_dir / "checkpoints" / RESUME_FILE
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*LeafSpec.*", category=FutureWarning)
        warnings.filterwarnings("ignore", message=r"Found \d+ module\(s\) in eval mode")  # the frozen VAE, on purpose
        # resuming: EpochSampler restores the data position and ResumeState the CSV rows, unlike these warn
        warnings.filterwarnings("ignore", message=".*your dataloader is not resumable")
        warnings.filterwarnings("ignore", message=r"Experiment logs directory .* exists and is not empty")
        try:
            trainer.fit(module, train_loader, val_loader, ckpt_path=resume_path if restored is not None else None)
        except SystemExit:  # Lightning turns Ctrl-C into exit(1) after its own teardown
            if trainer.state.status != TrainerStatus.INTERRUPTED:
                raise
            signal.signal(signal.SIGINT, signal.default_int_handler)  # Lightning ignores it from then on
            if not resume_path.is_file():  # the run's resolved config and data start it again
                again = ["dynflowdrive", "train", "--overwrite", "--config", str(out_dir / CONFIG_FILE),
                         *(["--data", str(data)] if data is not None else []), "--out", str(out_dir)]
                raise Interrupted(f"interrupted at step {trainer.global_step}, before any resume state was written; "
                                  f"start again with `{shlex.join(again)}`") from None
            go_on = shlex.join(["dynflowdrive", "train", "--resume", "--out", str(out_dir)])
            raise Interrupted(f"interrupted at step {trainer.global_step}; continue with `{go_on}` (from its last "
                              "resume state)") from None

