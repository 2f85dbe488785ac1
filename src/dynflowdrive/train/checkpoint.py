"""Checkpoints: the planner's weights as safetensors plus a JSON sidecar, and loading them for prediction.

``NAME.safetensors`` holds only the planner's state dict, the inference model (no optimiser, no world
model). ``NAME.json`` beside it holds the resolved config (``config_to_dict``), the git revision, the
metrics so far, the epoch and the step. Nothing is pickled, so loading runs no code; weight files that
are pickled (torchvision ``.pth``) are only ever read with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
import subprocess
from importlib.metadata import version
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

import dynflowdrive
from dynflowdrive.config import Config, config_from_dict, config_to_dict
from dynflowdrive.model.planner import Planner, empty_anchors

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
                    **extra: Any) -> Path:
    """Write the planner's weights and the sidecar; returns the weights path.

    Args:
        path: ``NAME``, ``NAME.safetensors`` or ``NAME.json``.
        planner: the model to save.
        config: the resolved config of the run.
        metrics: metrics so far (plain floats).
        **extra: more JSON-serialisable sidecar entries (epoch, step, history, ...).
    """
    weights, sidecar = checkpoint_paths(path)
    weights.parent.mkdir(parents=True, exist_ok=True)
    state = {name: tensor.detach().cpu().contiguous() for name, tensor in planner.state_dict().items()}
    save_file(state, str(weights), metadata={"format": FORMAT})
    record = {"format": FORMAT, "config": config_to_dict(config), "git": git_revision(),
              "metrics": metrics or {}, "versions": {"dynflowdrive": version("dynflowdrive"),
                                                     "torch": torch.__version__}, **extra}
    sidecar.write_text(json.dumps(record, indent=2) + "\n")
    return weights


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The state dict and the sidecar record of a checkpoint."""
    weights, sidecar = checkpoint_paths(path)
    for file in (weights, sidecar):
        if not file.is_file():
            raise FileNotFoundError(f"checkpoint file {file} does not exist")
    record = json.loads(sidecar.read_text())
    if record.get("format") != FORMAT:
        raise ValueError(f"{sidecar} is not a {FORMAT} sidecar (format {record.get('format')!r})")
    return load_file(str(weights)), record


def load_planner(path: str | Path, device: str | torch.device = "cpu") -> tuple[Planner, Config]:
    """The planner of a checkpoint, in eval mode on ``device``, and the run's config.

    The anchors come from the weights, so the k-means file need not exist any more.
    """
    state, record = read_checkpoint(path)
    config = config_from_dict(record["config"])
    planner = Planner(config.model, config.data.num_future, empty_anchors(config.model, config.data.num_future))
    planner.load_state_dict(state, strict=True)
    return planner.to(device).eval(), config
