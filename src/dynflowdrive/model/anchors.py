"""K-means anchor trajectories from training trajectories (`dynflowdrive anchors`, docs/design.md section 3.2).

Trajectories are clustered on their flattened (x, y) waypoints with scikit-learn's KMeans at a fixed seed,
either per command (Nm x N centres, the World4Drive / SparseDrive setting) or globally (N centres shared by
all commands, the WoTE / DiffusionDrive setting). A centre's pose is the mean position of its members and
the circular mean of their yaw. Centres are ordered by their final lateral offset, then their final
forward offset, so the file reads the same for every run.

Dimensions: S trajectories, T waypoints, Nm commands, N modes. Frame: ego at t, x forward, y left,
metres and radians. Only trajectories whose T steps are all valid are used.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.numpy import save as save_safetensors
from sklearn.cluster import KMeans

from dynflowdrive.data.sample import COMMAND_NAMES, Sample
from dynflowdrive.errors import MissingInputError, UserError
from dynflowdrive.io.files import atomic_write_bytes, atomic_write_text

FORMAT = "dynflowdrive-anchors-v1"
FRAME = "ego frame at t: x forward, y left, metres; yaw radians; 0.5 s steps"


def _cluster(trajectories: np.ndarray, modes: int, seed: int, what: str) -> np.ndarray:
    """N centres (N, T, 3) of trajectories (S, T, 3), ordered by final (y, x)."""
    if len(trajectories) < modes:
        raise UserError(f"{what} has {len(trajectories)} complete trajectories, need at least modes={modes}")
    features = trajectories[:, :, :2].reshape(len(trajectories), -1)  # (S, T*2)
    kmeans = KMeans(n_clusters=modes, n_init=4, random_state=seed).fit(features)
    centres = np.zeros((modes, *trajectories.shape[1:]), dtype=np.float64)  # (N, T, 3)
    for n in range(modes):
        members = trajectories[kmeans.labels_ == n]  # (S_n, T, 3)
        centres[n, :, :2] = members[:, :, :2].mean(axis=0)
        centres[n, :, 2] = np.arctan2(np.sin(members[:, :, 2]).mean(0), np.cos(members[:, :, 2]).mean(0))
    order = np.lexsort((centres[:, -1, 0], centres[:, -1, 1]))  # primary key: final y
    return centres[order]


def compute_anchors(trajectories: np.ndarray, commands: np.ndarray, modes: int, per_command: bool = True,
                    seed: int = 0, mask: np.ndarray | None = None) -> np.ndarray:
    """K-means anchor trajectories.

    Args:
        trajectories: (S, T, 3) GT poses (x, y, yaw).
        commands: (S,) int commands, 0 right, 1 left, 2 straight.
        modes: N centres per command.
        per_command: cluster each command's trajectories separately; otherwise cluster all of them once
            and give every command the same N centres.
        seed: KMeans random_state.
        mask: optional (S, T) bool validity; trajectories with an invalid step are left out.
    Returns:
        (Nm, N, T, 3) float32 anchors.
    """
    trajectories, commands = np.asarray(trajectories, dtype=np.float64), np.asarray(commands)
    if trajectories.ndim != 3 or trajectories.shape[2] != 3:
        raise ValueError(f"trajectories must be (S, T, 3), got {trajectories.shape}")
    if commands.shape != trajectories.shape[:1]:
        raise ValueError(f"commands must be (S,) with S={len(trajectories)}, got {commands.shape}")
    if modes < 1:
        raise ValueError(f"modes must be >= 1, got {modes}")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != trajectories.shape[:2]:
            raise ValueError(f"mask must be (S, T) = {trajectories.shape[:2]}, got {mask.shape}")
        complete = mask.all(axis=1)
        trajectories, commands = trajectories[complete], commands[complete]
    if per_command:
        centres = [_cluster(trajectories[commands == c], modes, seed, f"command {c} ({name})")
                   for c, name in enumerate(COMMAND_NAMES)]
    else:
        centres = [_cluster(trajectories, modes, seed, "the data")] * len(COMMAND_NAMES)
    return np.stack(centres).astype(np.float32)  # (Nm, N, T, 3)


def collect_trajectories(samples: Iterable[Sample]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GT trajectories (S, T, 3), masks (S, T) and commands (S,) of canonical samples."""
    trajectories, masks, commands = [], [], []
    for sample in samples:
        trajectories.append(sample.gt_trajectory)
        masks.append(sample.gt_trajectory_mask)
        commands.append(sample.command)
    if not trajectories:
        raise UserError("no samples to compute anchors from")
    return np.stack(trajectories), np.stack(masks), np.asarray(commands, dtype=np.int64)


def anchors_from_samples(samples: Iterable[Sample], modes: int, per_command: bool = True,
                         seed: int = 0) -> tuple[np.ndarray, dict]:
    """Anchors (Nm, N, T, 3) of a dataset's complete GT trajectories and the metadata to save with them."""
    trajectories, masks, commands = collect_trajectories(samples)
    anchors = compute_anchors(trajectories, commands, modes, per_command, seed, mask=masks)
    complete = masks.all(axis=1)
    metadata = {
        "format": FORMAT, "frame": FRAME, "modes": modes, "per_command": per_command, "seed": seed,
        "num_future": int(trajectories.shape[1]), "trajectories": int(complete.sum()),
        "per_command_counts": {name: int((commands[complete] == c).sum()) for c, name in enumerate(COMMAND_NAMES)},
        "algorithm": "sklearn.cluster.KMeans(n_init=4) on flattened (x, y) waypoints",
    }
    return anchors, metadata


def save_anchors(path: str | Path, anchors: np.ndarray, metadata: dict) -> Path:
    """Write anchors (Nm, N, T, 3) as ``.safetensors`` (metadata inside) or ``.npy`` (metadata in ``.json``)."""
    path = Path(path)
    anchors = np.ascontiguousarray(anchors, dtype=np.float32)
    if anchors.ndim != 4 or anchors.shape[0] != len(COMMAND_NAMES) or anchors.shape[3] != 3:
        raise ValueError(f"anchors must be (Nm={len(COMMAND_NAMES)}, N, T, 3), got {anchors.shape}")
    if path.suffix == ".safetensors":  # written through a temporary file and a rename, as every artefact
        data = save_safetensors({"anchors": anchors}, metadata={"dynflowdrive": json.dumps(metadata)})
        atomic_write_bytes(path, data)
    elif path.suffix == ".npy":
        buffer = io.BytesIO()
        np.save(buffer, anchors)
        atomic_write_bytes(path, buffer.getvalue())
        atomic_write_text(path.with_suffix(".json"), json.dumps(metadata, indent=2) + "\n")
    else:
        raise UserError(f"anchor file must end in .safetensors or .npy, got {path.name}")
    return path


def load_anchors(path: str | Path) -> tuple[np.ndarray, dict]:
    """Anchors (Nm, N, T, 3) float32 and their metadata from a file written by :func:`save_anchors`.

    A ``.npy`` file without a ``.json`` beside it (e.g. made by another tool) loads with empty metadata;
    it is read with ``allow_pickle=False``.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"anchor file {path} does not exist (make it with `dynflowdrive anchors`)")
    if path.suffix == ".safetensors":
        with safe_open(str(path), framework="numpy") as handle:
            anchors = handle.get_tensor("anchors")
            metadata = json.loads((handle.metadata() or {}).get("dynflowdrive", "{}"))
    elif path.suffix == ".npy":
        anchors = np.load(path, allow_pickle=False)
        sidecar = path.with_suffix(".json")
        metadata = json.loads(sidecar.read_text()) if sidecar.exists() else {}
    else:
        raise UserError(f"anchor file must end in .safetensors or .npy, got {path.name}")
    return anchors.astype(np.float32), metadata


def anchor_tensor(path: str | Path, modes: int, num_future: int) -> torch.Tensor:
    """The anchors of ``path`` as a (Nm, N, T, 3) tensor, checked against the model's N and T."""
    anchors, _ = load_anchors(path)
    expected = (len(COMMAND_NAMES), modes, num_future, 3)
    if anchors.shape != expected:
        raise UserError(f"{path}: anchors must be (Nm, N, T, 3) = {expected} for model.num_modes={modes} and "
                         f"data.num_future={num_future}, got {anchors.shape}")
    return torch.from_numpy(anchors)
