"""How much of the GT future can the scene explain beyond the ego status? (results/scene_headroom/)

Fits one MLP per feature set of growing privilege on a synthetic world's train split and reads the VAD L2 avg
on its val split (test is never read). The features are exact quantities from the world's logs, which no
camera planner has; the gap between the rows bounds what reading the scene can add to the ego-status MLP at
this amount of training data:

- ``ego``: the ego status and the command (what the ego-status MLP row reads);
- ``+route``: the first 10 route centreline points (20 m ahead, 2 m apart), the road's geometry;
- ``+agents``: the nearest road user ahead on the route (< 2 m from it), the nearest pedestrian near it (< 4 m)
  and the nearest one in the ego's lane (|y| < 2 m), each as (distance ahead, present);
- ``+red light``: the ego's stop line while its junction entry is refused (the world does not render lights);
- ``+agent motion``: every listed road user's displacement over the next 0.5 s (no single frame shows it).

Usage: ``python research/headroom.py DATA [--out FILE]``; a two-layer MLP of 256, 6,000 AdamW steps of 128, lr
1e-3 with cosine decay, weight decay 1e-2, inputs standardised on train, L1 on the valid GT steps, seed 0.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from dynflowdrive.config import DataConfig
from dynflowdrive.data.sample import PEDESTRIAN
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.geometry import planar as geo
from dynflowdrive.io.files import atomic_write_text
from dynflowdrive.metrics.open_loop import planning_metrics
from dynflowdrive.model.ego_mlp import MlpRecipe, fit_l1

ROUTE_POINTS, NEAREST = 10, 10
RECIPE = MlpRecipe(steps=6000, batch_size=128, hidden=256)  # lr 1e-3 with cosine decay, weight decay 1e-2
FEATURE_SETS = {"ego": ["ego"], "+route": ["ego", "route"], "+agents": ["ego", "route", "agents"],
                "+red light": ["ego", "route", "agents", "red"],
                "+agent motion": ["ego", "route", "agents", "red", "motion"]}


def _nearest_ahead(boxes: np.ndarray, chosen: np.ndarray) -> list[float]:
    """(distance ahead, 1) of the nearest chosen road user ahead of the ego, else (60 m, 0)."""
    chosen = chosen & (boxes[:, 0] > 0)
    if not chosen.any():
        return [60.0, 0.0]
    return [float(boxes[chosen, 0].min()), 1.0]


def features(root: Path, split: str) -> dict[str, np.ndarray]:
    """Every feature group, the GT and what the VAD metric needs, for each key frame of ``split``."""
    dataset = SyntheticDataset(root, split, DataConfig(), verify="none")
    rows: dict[str, list] = {k: [] for k in ("ego", "command", "route", "agents", "red", "motion", "gt", "mask",
                                             "boxes", "boxes_mask")}
    for scene_index, k in tqdm(dataset.index, desc=f"reading {split}", unit="key frame"):
        sample = dataset.compose(scene_index, k)
        log = dataset.scene(scene_index).log
        t = int(log["keyframe_steps"][k])
        boxes, present = sample.agent_boxes, sample.agent_mask
        route = sample.route[:ROUTE_POINTS]
        from_route = np.hypot(boxes[:, None, 0] - route[None, :, 0], boxes[:, None, 1] - route[None, :, 1]).min(1)
        pedestrian = sample.agent_types == PEDESTRIAN
        agents = (_nearest_ahead(boxes, present & (from_route < 2.0))
                  + _nearest_ahead(boxes, present & (from_route < 4.0) & pedestrian)
                  + _nearest_ahead(boxes, present & (np.abs(boxes[:, 1]) < 2.0)))
        red = np.zeros(3, np.float32)
        stop_line = log["ego_red_light"][t]
        if np.isfinite(stop_line).all():
            red[:2] = geo.to_frame(stop_line[None].astype(np.float64), log["ego"][t, :3])[0]
            red[2] = 1.0
        motion = np.zeros((NEAREST, 2), np.float32)
        moving = sample.agent_future_mask[0, :NEAREST]
        motion[moving] = sample.agent_boxes_future[0, :NEAREST][moving, :2] - boxes[:NEAREST][moving, :2]
        for name, value in (("ego", sample.ego_status), ("command", sample.command), ("route", route.reshape(-1)),
                            ("agents", np.array(agents, np.float32)), ("red", red), ("motion", motion.reshape(-1)),
                            ("gt", sample.gt_trajectory[:, :2]), ("mask", sample.gt_trajectory_mask),
                            ("boxes", sample.agent_boxes_future), ("boxes_mask", sample.agent_future_mask)):
            rows[name].append(value)
    return {name: np.stack(values) for name, values in rows.items()}


def _inputs(data: dict[str, np.ndarray], groups: list[str]) -> torch.Tensor:
    one_hot = np.eye(3, dtype=np.float32)[data["command"]]
    return torch.tensor(np.concatenate([data[g] for g in groups] + [one_hot], axis=1))


def fit_and_score(train: dict[str, np.ndarray], val: dict[str, np.ndarray], groups: list[str],
                  seed: int = 0) -> dict[str, float]:
    """Fit the MLP on train's ``groups``; its VAD L2 avg on val and on train (metres)."""
    x_train, x_val = _inputs(train, groups), _inputs(val, groups)
    mean, std = x_train.mean(0), x_train.std(0) + 1e-3
    x_train, x_val = (x_train - mean) / std, (x_val - mean) / std
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(x_train.shape[1], 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(),
                        nn.Linear(256, 12))
    fit_l1(net, x_train, torch.tensor(train["gt"]), torch.tensor(train["mask"]), RECIPE, seed, " ".join(groups))

    def l2(data: dict[str, np.ndarray], x: torch.Tensor) -> float:
        with torch.no_grad():
            plan = net(x).view(-1, 6, 2).numpy()
        metrics = planning_metrics(plan, data["gt"], data["mask"].all(1), data["boxes"], data["boxes_mask"], "vad")
        return float(metrics["l2_avg"])

    return {"val_l2_avg": l2(val, x_val), "train_l2_avg": l2(train, x_train)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path, help="a folder written by `dynflowdrive generate`")
    parser.add_argument("--out", type=Path, help="JSON to write (atomically)")
    args = parser.parse_args()
    train, val = features(args.data, "train"), features(args.data, "val")
    table = {}
    for name, groups in FEATURE_SETS.items():
        table[name] = fit_and_score(train, val, groups)
        print(f"{name:>14}: val L2 avg {table[name]['val_l2_avg']:.3f} m, train {table[name]['train_l2_avg']:.3f}")
    if args.out:
        result = {"data": args.data.name, "train_key_frames": len(train["gt"]), "rows": table}
        atomic_write_text(args.out, json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
