"""Which recipe trains the ego-status MLP well? (results/ego_mlp_baseline/)

Fits the package's ego-status MLP (model/ego_mlp.py, ``fit_ego_mlp``) with each recipe below and five
seeds on a synthetic world's train split and reads the VAD L2 avg and CR avg on its val split; the test split is
never read. ``RECIPES["tuned"]``, the package's default, is the row chosen here.

Usage: ``python research/ego_mlp_recipes.py DATA [--out FILE]`` (about 10 min at one torch thread).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from dynflowdrive.compose import compose_config
from dynflowdrive.data.loader import make_loader
from dynflowdrive.data.sources import open_split
from dynflowdrive.evaluation.evaluate import OPEN_LOOP_STEPS, scored_agents
from dynflowdrive.io.files import atomic_write_text
from dynflowdrive.metrics import OpenLoopAccumulator
from dynflowdrive.model.ego_mlp import RECIPES, MlpRecipe, collect, fit_ego_mlp

V1 = RECIPES["v1"]
GRID = {
    "v1": V1,
    "v1, standardised": dataclasses.replace(V1, standardise=True),
    "v1, cosine lr": dataclasses.replace(V1, schedule="cosine"),
    "v1, 20,000 steps": dataclasses.replace(V1, steps=20000),
    "128 wide, 6,000 of 128, cosine, standardised": MlpRecipe(hidden=128, batch_size=128),
    "256 wide, 3,000 of 128": MlpRecipe(steps=3000, batch_size=128),
    "256 wide, 6,000 of 128": MlpRecipe(batch_size=128),
    "256 wide, 6,000 of 128, lr 3e-3": MlpRecipe(batch_size=128, lr=3e-3),
    "256 wide, 20,000 of 128": MlpRecipe(steps=20000, batch_size=128),
    "512 wide, 6,000 of 128": MlpRecipe(hidden=512, batch_size=128),
    "tuned: 256 wide, 6,000 of 256": RECIPES["tuned"],
}
SEEDS = 5


def loader(root: Path, split: str):
    """The split's batches of 64, in order."""
    return make_loader(open_split(compose_config(), split, root), 64, shuffle=False, workers=0)


def read_val(root: Path) -> list:
    """The val batches with the images dropped: what the MLP reads and the VAD metric needs."""
    return [{"ego_status": batch.ego_status, "command": batch.command, "gt": batch.gt_trajectory,
             "mask": batch.gt_trajectory_mask, "boxes": batch.agent_boxes_future[:, :OPEN_LOOP_STEPS],
             "scored": scored_agents(batch)} for batch in loader(root, "val")]


def fit_and_score(train: dict, val: list, recipe: MlpRecipe, seed: int) -> dict[str, float]:
    """The same fit as ``train_ego_mlp`` on ``collect``'s train tensors; the VAD metrics on val."""
    model, _ = fit_ego_mlp(train, recipe, seed)
    accumulator = OpenLoopAccumulator()
    with torch.no_grad():
        for b in val:
            plan = model(b["ego_status"], b["command"])[:, :OPEN_LOOP_STEPS, :2]
            accumulator.update(plan, b["gt"][:, :OPEN_LOOP_STEPS, :2], b["mask"][:, :OPEN_LOOP_STEPS].all(1),
                               b["boxes"], b["scored"], command=b["command"])
    vad = accumulator.compute()["vad"]
    return {"val_l2_avg": float(vad["l2_avg"]), "val_collision_avg": float(vad["collision_avg"])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path, help="a folder written by `dynflowdrive generate`")
    parser.add_argument("--out", type=Path, help="JSON to write (atomically)")
    args = parser.parse_args()
    train, val = collect(loader(args.data, "train")), read_val(args.data)
    rows = {}
    for name, recipe in GRID.items():
        seeds = [fit_and_score(train, val, recipe, seed) for seed in range(SEEDS)]
        l2 = np.array([s["val_l2_avg"] for s in seeds])
        rows[name] = {"recipe": dataclasses.asdict(recipe), "per_seed": seeds, "val_l2_mean": float(l2.mean()),
                      "val_l2_std": float(l2.std(ddof=1))}
        print(f"{name:>46}: val L2 avg {l2.mean():.4f} ± {l2.std(ddof=1):.4f} m over {SEEDS} seeds")
    if args.out:
        result = {"data": args.data.name, "seeds": SEEDS, "rows": rows}
        atomic_write_text(args.out, json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
