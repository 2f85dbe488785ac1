"""The ego-status MLP reference row (the NavSim paper's "Ego Status MLP"): no cameras at all.

An MLP maps the ego status (E) and the one-hot command to the T future poses. It shows how much of a
planner's score the ego's own motion explains, the shortcut that LAW/SSR users warn about.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import Tensor, nn
from tqdm import tqdm

from dynflowdrive.data.sample import Batch
from dynflowdrive.errors import CheckpointError, DatasetError
from dynflowdrive.io.files import atomic_write_text, read_safetensors, write_safetensors

NUM_COMMANDS = 3


class EgoMLP(nn.Module):
    """(ego status, command) -> (T, 3) future poses in the ego frame."""

    def __init__(self, status_dim: int = 5, num_future: int = 6, hidden: int = 128) -> None:
        super().__init__()
        self.status_dim, self.num_future, self.hidden = status_dim, num_future, hidden
        self.net = nn.Sequential(nn.Linear(status_dim + NUM_COMMANDS, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, num_future * 3))

    def forward(self, ego_status: Tensor, command: Tensor) -> Tensor:
        """Args: ego_status (B, E), command (B,) int. Returns: (B, T, 3)."""
        one_hot = nn.functional.one_hot(command, NUM_COMMANDS).to(ego_status.dtype)
        out = self.net(torch.cat([ego_status, one_hot], dim=1))  # (B, T*3)
        return out.view(-1, self.num_future, 3)

    def plan(self, batch: Batch) -> Tensor:
        """The planned poses (B, T, 3) of a Batch (``evaluate.PlannerFn``)."""
        return self(batch.ego_status, batch.command)


def collect(batches) -> dict[str, Tensor]:
    """Ego status, command, GT and mask of every sample (one pass over the loader)."""
    parts: dict[str, list[Tensor]] = {"ego_status": [], "command": [], "gt": [], "mask": []}
    for batch in tqdm(batches, desc="reading ego status", unit="batch"):
        parts["ego_status"].append(batch.ego_status)
        parts["command"].append(batch.command)
        parts["gt"].append(batch.gt_trajectory)
        parts["mask"].append(batch.gt_trajectory_mask)
    return {k: torch.cat(v) for k, v in parts.items()}


def train_ego_mlp(batches, out_dir: str | Path, steps: int = 2000, batch_size: int = 64, lr: float = 1e-3,
                  seed: int = 0) -> Path:
    """Fit the MLP with L1 on the valid GT steps; writes ego_mlp.safetensors + .json, returns the weights path."""
    data = collect(batches)
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    count, num_future = data["gt"].shape[:2]
    model = EgoMLP(data["ego_status"].shape[1], num_future)
    optimiser = torch.optim.AdamW(model.parameters(), lr=lr)
    for _ in tqdm(range(steps), desc="training ego MLP", unit="step"):
        index = torch.randint(count, (batch_size,), generator=generator)
        pred = model(data["ego_status"][index], data["command"][index])
        mask = data["mask"][index][..., None].float()
        loss = ((pred - data["gt"][index]).abs() * mask).sum() / mask.sum().clamp(min=1) / 3
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    weights = out_dir / "ego_mlp.safetensors"
    digest = write_safetensors(weights, model.state_dict(), {"format": "dynflowdrive-ego-mlp-v1"})
    meta = {"kind": "ego_mlp", "status_dim": model.status_dim, "num_future": num_future, "hidden": model.hidden,
            "steps": steps, "seed": seed, "final_loss": loss.item(), "sha256": digest}
    atomic_write_text(out_dir / "ego_mlp.json", json.dumps(meta, indent=1))
    return weights


def load_ego_mlp(path: str | Path) -> EgoMLP:
    """The MLP from ``ego_mlp.safetensors`` and its JSON sidecar."""
    path = Path(path)
    sidecar = path.with_suffix(".json")
    if not sidecar.exists():
        raise DatasetError(f"{sidecar}: missing; an ego-MLP checkpoint is written by `dynflowdrive train-ego-mlp`")
    meta = json.loads(sidecar.read_text())
    if meta.get("kind") != "ego_mlp":
        raise DatasetError(f"{sidecar}: kind must be 'ego_mlp', got {meta.get('kind')!r}")
    model = EgoMLP(meta["status_dim"], meta["num_future"], meta["hidden"])
    tensors, _ = read_safetensors(path, meta.get("sha256"), origin=str(sidecar))  # the checked path
    try:
        model.load_state_dict(tensors)
    except RuntimeError as error:
        raise CheckpointError(f"{path}: does not fit the ego MLP its sidecar describes ({error})") from None
    return model.eval()

