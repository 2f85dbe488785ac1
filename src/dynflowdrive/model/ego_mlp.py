"""The ego-status MLP reference row (the NavSim paper's "Ego Status MLP"): no cameras at all.

An MLP maps the ego status (E) and the one-hot command to the T future poses. It shows how much of a
planner's score the ego's own motion explains, the shortcut that LAW/SSR users warn about. A baseline is only
worth beating when it is trained well, so the default recipe (``RECIPES["tuned"]``) was chosen on the default
world's val split (results/ego_mlp_baseline/README.md); ``RECIPES["v1"]`` is the recipe of every
result written before it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from torch import Tensor, nn
from tqdm import tqdm

from dynflowdrive.data.sample import Batch
from dynflowdrive.errors import CheckpointError, DatasetError
from dynflowdrive.io.files import atomic_write_text, read_safetensors, write_safetensors

NUM_COMMANDS = 3


@dataclass(frozen=True)
class MlpRecipe:
    """How the MLP is fitted: AdamW steps over random batches of the train split, L1 on the valid GT steps."""

    steps: int = 6000
    batch_size: int = 256
    hidden: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-2
    schedule: Literal["cosine", "constant"] = "cosine"  # cosine: the lr decays to 0 at the last step
    standardise: bool = True  # inputs scaled by the train split's mean and std (stored in the weights)


RECIPES = {
    "tuned": MlpRecipe(),
    # results written before the tuned recipe (2,000 steps of 64, raw inputs, constant lr)
    "v1": MlpRecipe(steps=2000, batch_size=64, hidden=128, schedule="constant", standardise=False),
}


class EgoMLP(nn.Module):
    """(ego status, command) -> (T, 3) future poses in the ego frame."""

    def __init__(self, status_dim: int = 5, num_future: int = 6, hidden: int = 128) -> None:
        super().__init__()
        self.status_dim, self.num_future, self.hidden = status_dim, num_future, hidden
        width = status_dim + NUM_COMMANDS
        self.net = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, num_future * 3))
        # the inputs' standardisation (identity unless the recipe standardises)
        self.register_buffer("input_mean", torch.zeros(width))
        self.register_buffer("input_std", torch.ones(width))

    def inputs(self, ego_status: Tensor, command: Tensor) -> Tensor:
        """The raw network input (B, E + 3): the ego status and the one-hot command."""
        one_hot = nn.functional.one_hot(command, NUM_COMMANDS).to(ego_status.dtype)
        return torch.cat([ego_status, one_hot], dim=1)

    def forward(self, ego_status: Tensor, command: Tensor) -> Tensor:
        """Args: ego_status (B, E), command (B,) int. Returns: (B, T, 3)."""
        x = (self.inputs(ego_status, command) - self.input_mean) / self.input_std
        return self.net(x).view(-1, self.num_future, 3)  # (B, T*3) -> (B, T, 3)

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


def fit_l1(net: nn.Module, inputs: Tensor, target: Tensor, mask: Tensor, recipe: MlpRecipe, seed: int = 0,
           desc: str = "training ego MLP") -> float:
    """Fit ``net`` to ``target`` with L1 on the valid steps; returns the last batch's loss.

    Args:
        net: maps (B, F) inputs to (B, T*C) outputs.
        inputs: (N, F), already as ``net`` reads them.
        target: (N, T, C).
        mask: (N, T) bool, the valid target steps.
        recipe: steps, batch size, lr, weight decay and schedule (``hidden`` and ``standardise`` are the
            caller's).
        seed: draws the batches.
        desc: the progress bar's label.
    """
    generator = torch.Generator().manual_seed(seed)
    count, steps, channels = target.shape
    optimiser = torch.optim.AdamW(net.parameters(), lr=recipe.lr, weight_decay=recipe.weight_decay)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, recipe.steps) \
        if recipe.schedule == "cosine" else None
    loss = torch.zeros(())
    for _ in tqdm(range(recipe.steps), desc=desc, unit="step", leave=False):
        index = torch.randint(count, (recipe.batch_size,), generator=generator)
        weight = mask[index][..., None].float()  # (B, T, 1)
        error = (net(inputs[index]).view(-1, steps, channels) - target[index]).abs() * weight
        loss = error.sum() / weight.sum().clamp(min=1) / channels
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if schedule is not None:
            schedule.step()
    return loss.item()


def fit_ego_mlp(data: dict[str, Tensor], recipe: MlpRecipe, seed: int = 0) -> tuple[EgoMLP, float]:
    """The MLP fitted with ``recipe`` on ``collect``'s tensors, and its last batch's loss."""
    torch.manual_seed(seed)
    model = EgoMLP(data["ego_status"].shape[1], data["gt"].shape[1], recipe.hidden)
    raw = model.inputs(data["ego_status"], data["command"])  # (N, E + 3)
    if recipe.standardise:
        model.input_mean.copy_(raw.mean(0))
        model.input_std.copy_(raw.std(0) + 1e-3)  # a constant input (an unused command) stays finite
    inputs = (raw - model.input_mean) / model.input_std
    return model, fit_l1(model.net, inputs, data["gt"], data["mask"], recipe, seed)


def train_ego_mlp(batches, out_dir: str | Path, recipe: MlpRecipe = RECIPES["tuned"], seed: int = 0) -> Path:
    """Fit the MLP with ``recipe``; writes ego_mlp.safetensors + .json, returns the weights path."""
    model, loss = fit_ego_mlp(collect(batches), recipe, seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    weights = out_dir / "ego_mlp.safetensors"
    digest = write_safetensors(weights, model.state_dict(), {"format": "dynflowdrive-ego-mlp-v1"})
    meta = {"kind": "ego_mlp", "status_dim": model.status_dim, "num_future": model.num_future, "hidden": model.hidden,
            "steps": recipe.steps, "recipe": dataclasses.asdict(recipe), "seed": seed, "final_loss": loss,
            "sha256": digest}
    atomic_write_text(out_dir / "ego_mlp.json", json.dumps(meta, indent=1))
    return weights


def train_ego_mlp_on(config, data_root: str | Path, out_dir: str | Path, recipe: MlpRecipe = RECIPES["tuned"]
                     ) -> Path:
    """Fit the MLP on the train split of ``data_root`` (composed as ``config``'s data section says, seed
    ``config.seed``); writes into ``out_dir`` and returns the weights path."""
    from dynflowdrive.data.loader import make_loader
    from dynflowdrive.data.sources import open_split

    loader = make_loader(open_split(config, "train", data_root), 64, shuffle=False, workers=config.data.workers)
    return train_ego_mlp(loader, out_dir, recipe, seed=config.seed)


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
    if "recipe" not in meta:  # written before the recipes: raw inputs, no standardisation stored
        tensors = {**tensors, "input_mean": model.input_mean, "input_std": model.input_std}
    try:
        model.load_state_dict(tensors)
    except RuntimeError as error:
        raise CheckpointError(f"{path}: does not fit the ego MLP its sidecar describes ({error})") from None
    return model.eval()

