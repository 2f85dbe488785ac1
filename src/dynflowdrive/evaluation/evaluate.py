"""Open-loop (and, where the data allows, closed-loop PDM) evaluation of any planner over a dataset split,
in the docs/metrics.md JSON layout.

A planner here is a function from a Batch to predicted ego-frame poses (B, T, 3) or positions (B, T, 2).
The reference rows are such functions too: the expert replays the GT, constant velocity drives
straight on at the current speed; the ego-status MLP and trained planners come from checkpoints.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from dynflowdrive.config import Config
from dynflowdrive.data.sample import Batch
from dynflowdrive.data.synthetic.logs import SyntheticLogs
from dynflowdrive.errors import UserError
from dynflowdrive.io.files import atomic_write_bytes, atomic_write_text
from dynflowdrive.metrics import OpenLoopAccumulator
from dynflowdrive.metrics.closed_loop import ClosedLoopAccumulator

PlannerFn = Callable[[Batch], Tensor]
OPEN_LOOP_STEPS = 6  # the nuScenes-style metrics score 3 s at 0.5 s
VAD_WINDOW = (30.0, 15.0)  # |x forward| < 30 m and |y left| < 15 m on the agent's current centre


def expert(batch: Batch) -> Tensor:
    """The GT future poses (B, T, 3): the reference row that every metric should score as near perfect."""
    return batch.gt_trajectory


def constant_velocity(batch: Batch) -> Tensor:
    """Straight ahead at the current speed: (B, T, 3) with x = v t, y = 0, yaw = 0."""
    steps = batch.gt_trajectory.shape[1]
    t = 0.5 * torch.arange(1, steps + 1, dtype=torch.float32)
    speed = batch.ego_status[:, 0:1]  # vx, m/s
    out = torch.zeros(len(batch), steps, 3)
    out[..., 0] = speed * t
    return out


def planner_function(planner: str, checkpoint: str | Path | None, config: Config
                     ) -> tuple[Callable[[Batch], Tensor], str, Config]:
    """(planner function, its name, the config whose data source and data section compose its samples): the
    checkpoint's config for a trained planner (``model``), else ``config``."""
    scripted = {"expert": expert, "constant_velocity": constant_velocity}
    if planner in scripted:
        return scripted[planner], planner, config
    if checkpoint is None:
        raise UserError(f"--planner {planner} needs --checkpoint")
    if planner == "ego_mlp":
        from dynflowdrive.model.ego_mlp import load_ego_mlp

        return load_ego_mlp(checkpoint).plan, "ego_mlp", config
    from dynflowdrive.train.checkpoint import load_planner

    model, trained = load_planner(checkpoint)
    return model.plan, f"model:{checkpoint}", trained


def scored_agents(batch: Batch) -> Tensor:
    """(B, 6, A) mask of the agents the collision metrics count: present at step k and, as in the VAD
    protocol, with their current centre inside |x| < 30 m, |y| < 15 m of the ego (every type counts)."""
    x, y = batch.agent_boxes[..., 0], batch.agent_boxes[..., 1]
    window = (x.abs() < VAD_WINDOW[0]) & (y.abs() < VAD_WINDOW[1]) & batch.agent_mask
    return batch.agent_future_mask[:, :OPEN_LOOP_STEPS] & window[:, None, :]


def evaluate_open_loop(batches, predict: PlannerFn, progress: bool = True,
                       save_predictions: str | Path | None = None, closed_loop: SyntheticLogs | None = None) -> dict:
    """Score ``predict`` over every batch of ``batches`` (an iterable of Batch).

    Args:
        batches: a DataLoader or any iterable of Batch, with at least 6 future steps.
        predict: the planner.
        progress: show a progress bar.
        save_predictions: optional .npz path for the predictions, GT and sample tokens.
        closed_loop: the split's PDM scenes (``pdm_logs``); every sample's plan is then also scored by the
            PDM score at 4 s (``metrics.closed_loop`` says how a shorter horizon is extended).
    Returns:
        {"open_loop": {protocol: metrics}, "per_command": {command: {protocol: metrics}}, "samples": int},
        with ``closed_loop`` also "closed_loop" (PDMS and sub-scores, 0-100) and "closed_loop_per_scene".
    """
    accumulator = OpenLoopAccumulator()
    pdm_accumulator = ClosedLoopAccumulator(closed_loop) if closed_loop is not None else None
    dataset = getattr(batches, "dataset", None)
    if isinstance(closed_loop, SyntheticLogs) and Path(getattr(dataset, "root", "")) == closed_loop.root \
            and hasattr(dataset, "index"):
        closed_loop.prefetch(dataset)  # the split's EP references on every CPU; the scoring below plans none
    saved: dict[str, list] = {"pred": [], "gt": [], "valid": [], "command": [], "token": []}
    total = len(batches) if hasattr(batches, "__len__") else None
    for batch in tqdm(batches, total=total, desc="evaluating", unit="batch", disable=not progress):
        if batch.gt_trajectory.shape[1] < OPEN_LOOP_STEPS:
            raise UserError(f"open-loop metrics need >= {OPEN_LOOP_STEPS} future steps, "
                             f"got {batch.gt_trajectory.shape[1]} (data.num_future)")
        with torch.no_grad():
            plan = predict(batch).float().cpu()  # (B, T, 3) or (B, T, 2)
        pred = plan[:, :OPEN_LOOP_STEPS, :2]
        if pdm_accumulator is not None:
            if plan.shape[-1] != 3:
                raise UserError(f"the PDM score needs poses (B, T, 3) with headings, got {tuple(plan.shape)}")
            pdm_accumulator.update(plan.double().numpy(), batch.meta)
        gt = batch.gt_trajectory[:, :OPEN_LOOP_STEPS, :2]
        valid = batch.gt_trajectory_mask[:, :OPEN_LOOP_STEPS].all(dim=1)
        boxes = batch.agent_boxes_future[:, :OPEN_LOOP_STEPS]
        accumulator.update(pred, gt, valid, boxes, scored_agents(batch), command=batch.command)
        if save_predictions is not None:
            for key, value in (("pred", pred), ("gt", gt), ("valid", valid), ("command", batch.command)):
                saved[key].append(value.numpy())
            saved["token"] += [m.get("token", "") for m in batch.meta]
    if save_predictions is not None:
        import io

        buffer = io.BytesIO()
        arrays = {k: np.concatenate(v) if k != "token" else np.array(v) for k, v in saved.items()}
        np.savez(buffer, **arrays, dynflowdrive_format=np.array("dynflowdrive-predictions-v1"))  # marks it ours
        atomic_write_bytes(Path(save_predictions), buffer.getvalue())
    result = {"open_loop": accumulator.compute(), "per_command": accumulator.compute_per_command(),
              "samples": accumulator.samples}
    if pdm_accumulator is not None:
        result["closed_loop"] = pdm_accumulator.compute()
        result["closed_loop_per_scene"] = pdm_accumulator.per_scene()
    return result


def write_metrics(path: str | Path, metrics: dict) -> None:
    """Write the metrics JSON atomically (NaN, e.g. from a split without valid samples, becomes null)."""

    def clean(value):
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items()}
        if isinstance(value, float) and not np.isfinite(value):
            return None
        if isinstance(value, np.generic):
            return clean(value.item())
        return value

    atomic_write_text(Path(path), json.dumps(clean(metrics), indent=1))
