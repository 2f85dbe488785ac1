"""Checkpoints: the planner's weights as safetensors plus a JSON sidecar, and loading them for prediction.

``NAME.safetensors`` holds only the planner's state dict, the inference model (no optimiser, no world
model). ``NAME.json`` beside it holds the resolved config (``config_to_dict``), the git revision, the
metrics so far, the epoch and the step. Nothing is pickled, so loading runs no code; weight files that
are pickled (torchvision ``.pth``) are only ever read with ``torch.load(weights_only=True)``.

``NAME.world.safetensors``, written beside it by training runs with a world model, holds the training-time
world model and world-feature weights (not the frozen VAE, which ``world_model.vae_path`` or the seed
rebuilds). Inference never reads it; ``dynflowdrive visualize`` does, for the flow diagnostics.

Every file is written to a temporary name and renamed into place, so a crash leaves the old file or the
new one, never half of one. The sidecar records the SHA-256 of its weights file; reading checks it, and
a truncated, corrupted or pickled file (``torch.save``, a Lightning ``.ckpt``) is refused with one line
(:class:`CheckpointError`) before any tensor is used. Weights that hold NaN or inf are never written. The sidecar
also binds, by SHA-256, every file the run read or wrote beside it (``files``: the VAE, the world weights, the
anchors, the resolved config, ...; ``train/bound_files.py``), which the readers of those files check.
"""

from __future__ import annotations

import json
import subprocess
from importlib.metadata import version
from pathlib import Path
from typing import Any

import torch

import dynflowdrive
from dynflowdrive.config import Config, config_from_dict, config_to_dict
from dynflowdrive.errors import CheckpointError, MissingInputError
from dynflowdrive.io.files import atomic_write_text, read_safetensors, write_safetensors
from dynflowdrive.model.planner import Planner, empty_anchors
from dynflowdrive.train.bound_files import bind_files
from dynflowdrive.train.faults import check_finite_state

FORMAT = "dynflowdrive-checkpoint-v1"


def checkpoint_paths(path: str | Path) -> tuple[Path, Path]:
    """(weights, sidecar) of a checkpoint named by either file or by the common stem."""
    path = Path(path)
    stem = path.with_suffix("") if path.suffix in (".safetensors", ".json") else path
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


def git_revision() -> dict[str, Any]:
    """The commit of the package's source tree and whether it has uncommitted changes (None outside git)."""
    source = Path(dynflowdrive.__file__).resolve().parent

    def run(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", *args], cwd=source, capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    status = run("status", "--porcelain")
    return {"commit": run("rev-parse", "HEAD"), "dirty": None if status is None else bool(status)}


def save_checkpoint(path: str | Path, planner: Planner, config: Config, metrics: dict[str, float] | None = None,
                    written: dict[str, Path] | None = None, **extra: Any) -> Path:
    """Write the planner's weights and the sidecar; returns the weights path.

    Args:
        path: ``NAME``, ``NAME.safetensors`` or ``NAME.json``.
        planner: the model to save.
        config: the resolved config of the run.
        metrics: metrics so far (plain floats).
        written: role -> a file the run wrote beside the checkpoint (``world_weights``, ``config``), bound in the
            sidecar's ``files`` with every file the config makes the run read (``train/bound_files.py``).
        **extra: more JSON-serialisable sidecar entries (epoch, step, history, ...).
    """
    weights, sidecar = checkpoint_paths(path)
    state = {name: tensor.detach().cpu().contiguous() for name, tensor in planner.state_dict().items()}
    check_finite_state(state, weights)  # before anything is written: a good checkpoint stays
    digest = write_safetensors(weights, state, {"format": FORMAT})
    record = {"format": FORMAT, "config": config_to_dict(config), "git": git_revision(),
              "metrics": metrics or {}, "versions": {"dynflowdrive": version("dynflowdrive"),
                                                     "torch": torch.__version__}, "sha256": digest,
              "files": bind_files(config, sidecar, written), **extra}
    atomic_write_text(sidecar, json.dumps(record, indent=2) + "\n")
    return weights


def mark_complete(sidecar: str | Path) -> None:
    """Set ``complete`` in a checkpoint sidecar: the run that wrote it has finished."""
    record = json.loads(Path(sidecar).read_text())
    atomic_write_text(Path(sidecar), json.dumps({**record, "complete": True}, indent=2) + "\n")


def checkpoint_record(path: str | Path) -> dict:
    """The sidecar record of a checkpoint (config, inputs, completeness, ...), without reading the weights.

    Raises:
        MissingInputError: the sidecar does not exist.
        CheckpointError: it is not valid JSON or of another format.
    """
    _, sidecar = checkpoint_paths(path)
    if not sidecar.is_file():
        raise MissingInputError(f"checkpoint file {sidecar} does not exist")
    try:
        record = json.loads(sidecar.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CheckpointError(f"{sidecar}: not valid JSON ({error}); the sidecar is truncated or corrupted") from None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        found = record.get("format") if isinstance(record, dict) else type(record).__name__
        raise CheckpointError(f"{sidecar} is not a {FORMAT} sidecar (format {found!r})")
    return record


def unfinished_note(path: str | Path, record: dict) -> str | None:
    """A line saying that the checkpoint comes from a run that has not finished, or None (finished, or written
    before sidecars recorded it)."""
    if record.get("complete", True):
        return None
    return (f"{path} comes from a run that did not finish (step {record.get('step')}): its numbers are not the "
            "finished run's; continue the run with `dynflowdrive train --resume`")


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The state dict and the sidecar record of a checkpoint, after checking the weights' SHA-256.

    Raises:
        FileNotFoundError: a file is missing.
        CheckpointError: the sidecar is not valid JSON or of another format, or the weights are truncated,
            corrupted or pickled.
    """
    weights, sidecar = checkpoint_paths(path)
    if not weights.is_file():
        raise MissingInputError(f"checkpoint file {weights} does not exist")
    record = checkpoint_record(path)
    state, _ = read_safetensors(weights, record.get("sha256"), origin=str(sidecar))  # older sidecars hold no sha256
    return state, record


def _fit_problems(model: torch.nn.Module, state: dict[str, torch.Tensor]) -> list[str]:
    """What keeps ``state`` from loading into ``model`` (missing, unexpected and mis-shaped tensors)."""
    expected = model.state_dict()
    problems = [f"{name} has shape {tuple(state[name].shape)}, the config builds {tuple(tensor.shape)}"
                for name, tensor in expected.items() if name in state and state[name].shape != tensor.shape]
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    problems += [f"{len(missing)} tensors missing ({missing[0]}, ...)"] if missing else []
    problems += [f"{len(unexpected)} unexpected tensors ({unexpected[0]}, ...)"] if unexpected else []
    return problems


def checkpoint_config(path: str | Path, record: dict | None = None) -> Config:
    """The resolved config a checkpoint's sidecar records (``record``: the sidecar, when already read).

    Raises:
        CheckpointError: the recorded config is not valid for this version.
    """
    record = checkpoint_record(path) if record is None else record
    try:
        return config_from_dict(record["config"])
    except (KeyError, ValueError) as error:
        raise CheckpointError(f"{checkpoint_paths(path)[1]}: the recorded config is not valid for this version "
                              f"({error})") from None


def load_weights(model: torch.nn.Module, state: dict[str, torch.Tensor], path: str | Path, origin: str) -> None:
    """Load ``state`` into ``model`` (built from a config), refusing in one line tensors that do not fit.

    Args:
        model: the module to fill.
        state: its state dict as read from ``path``.
        path: the weight file, for the message.
        origin: what the model was built from (e.g. "the config in last.json"), for the message.
    Raises:
        CheckpointError: missing, unexpected or mis-shaped tensors.
    """
    problems = _fit_problems(model, state)
    if problems:
        raise CheckpointError(f"{path}: the weights do not fit {origin} ({'; '.join(problems[:3])}): a checkpoint "
                              "from an incompatible config")
    model.load_state_dict(state, strict=True)


def load_planner(path: str | Path, device: str | torch.device = "cpu") -> tuple[Planner, Config]:
    """The planner of a checkpoint, in eval mode on ``device``, and the run's config.

    The anchors come from the weights, so the k-means file need not exist any more.
    """
    state, record = read_checkpoint(path)
    weights, sidecar = checkpoint_paths(path)
    config = checkpoint_config(path, record)
    planner = Planner(config.model, config.data.num_future, empty_anchors(config.model, config.data.num_future),
                      config.selection)
    load_weights(planner, state, weights, f"the config in {sidecar.name}")
    return planner.to(device).eval(), config


WORLD_FORMAT = "dynflowdrive-world-v1"
WORLD_PREFIXES = ("world_features.", "world_model.")  # PlannerModule attributes of the training-time world model
FROZEN_VAE_PREFIX = "world_features.vae."  # rebuilt from world_model.vae_path or the seed, never copied


def world_weights_path(path: str | Path) -> Path:
    """``NAME.world.safetensors`` beside the checkpoint named by ``path`` (either file or the stem)."""
    weights, _ = checkpoint_paths(path)
    return weights.with_name(weights.name.removesuffix(".safetensors") + ".world.safetensors")


def save_world_weights(path: str | Path, module_state: dict[str, torch.Tensor]) -> Path | None:
    """Write the world-model part of a PlannerModule state dict beside the checkpoint ``path`` (atomically).

    Args:
        path: the checkpoint, as for :func:`save_checkpoint`.
        module_state: the training module's state dict; keys under WORLD_PREFIXES are kept, the frozen VAE's not.
    Returns:
        The written file, or None (and nothing written) when the module has no world model.
    """
    state = {name: tensor.detach().cpu().contiguous() for name, tensor in module_state.items()
             if name.startswith(WORLD_PREFIXES) and not name.startswith(FROZEN_VAE_PREFIX)}
    if not state:
        return None
    target = world_weights_path(path)
    check_finite_state(state, target)
    write_safetensors(target, state, {"format": WORLD_FORMAT})
    return target


def read_world_weights(path: str | Path) -> dict[str, torch.Tensor] | None:
    """The state dict of :func:`save_world_weights` beside checkpoint ``path``, or None when there is no such file.

    Raises:
        CheckpointError: the file is not the one the checkpoint's sidecar binds (``bound_files.world_weights_of``).
    """
    from dynflowdrive.train.bound_files import world_weights_of

    target = world_weights_of(checkpoint_record(path), checkpoint_paths(path)[1], world_weights_path(path))
    return None if target is None else read_safetensors(target)[0]
