"""The second stage's fit (``model.refine``, ``train.refine_epochs``; docs/design.md 3.2).

The refine head is frozen while the planner trains, so the planner learns exactly as without it. Once the
steps are done the head is fitted on the frozen planner's train split, on exactly the features it reads at
inference: one pass of the planner over the split, then ``train.refine_epochs`` epochs of the head alone
(AdamW at REFINE_LR, batches of REFINE_BATCH, a generator of its own seeded by ``seed``). Fitting it during
the steps instead, on features that keep moving, was measured worse (results/select_refine/README.md).
The planner's other tensors do not change.

Dimensions: S train samples, T waypoints, F = D + 3T the head's input width.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from dynflowdrive.config import Config
from dynflowdrive.data.loader import make_loader
from dynflowdrive.data.sample import Batch
from dynflowdrive.losses import winner_l1
from dynflowdrive.model.planner import Planner, PlannerOutput

REFINE_LR = 1e-3
REFINE_BATCH = 64
STAGE_BATCH = 64  # the planner's pass over the split, before a stage's fit
SEED_OFFSET = 7919  # the stage's generator differs from the data order's, which config.seed also seeds


def frozen_outputs(planner: Planner, dataset, workers: int, desc: str,
                   progress: bool = False) -> Iterator[tuple[Batch, PlannerOutput]]:
    """Each batch of ``dataset`` (in order, batches of STAGE_BATCH) on the planner's device with the planner's
    output, computed in eval mode without gradients; the planner is left in the mode it had."""
    device = next(planner.parameters()).device
    loader = make_loader(dataset, STAGE_BATCH, shuffle=False, workers=workers)
    training = planner.training
    planner.eval()
    try:
        for batch in tqdm(loader, desc=desc, unit="batch", disable=not progress):
            batch = batch.to(device)
            with torch.no_grad():
                output = planner.forward_batch(batch)
            yield batch, output
    finally:
        planner.train(training)


def refine_inputs(planner: Planner, dataset, config: Config, progress: bool = False) -> dict[str, Tensor]:
    """What the refine head reads on every sample of ``dataset``, in order: features (S, F), base (S, T, 3),
    gt (S, T, 3), mask (S, T). The planner runs in eval mode on its device; it is left in the mode it had."""
    columns: dict[str, list[Tensor]] = {"features": [], "base": [], "gt": [], "mask": []}
    for batch, output in frozen_outputs(planner, dataset, config.data.workers, "refine stage: reading the planner",
                                        progress):
        features, base = output.refine_inputs
        for key, value in (("features", features), ("base", base), ("gt", batch.gt_trajectory),
                           ("mask", batch.gt_trajectory_mask)):
            columns[key].append(value.float().cpu() if key != "mask" else value.cpu())
    return {key: torch.cat(values) for key, values in columns.items()}


def fit_refine_head(planner: Planner, dataset, config: Config, progress: bool = False) -> list[float]:
    """Fit ``planner.refine_head`` for ``config.train.refine_epochs`` epochs on ``dataset`` (the train split).

    Returns:
        The mean L1 of the refined plan (metres / radians, as L_traj) over each epoch's batches.
    Raises:
        ValueError: when the planner has no refine head (``model.refine`` is false).
    """
    head = planner.refine_head
    if head is None:
        raise ValueError("the planner has no refine head: model.refine is false")
    data = refine_inputs(planner, dataset, config, progress)
    device = next(head.parameters()).device

    def batch_loss(index: Tensor) -> Tensor:
        features, base, gt, mask = (data[key][index].to(device) for key in ("features", "base", "gt", "mask"))
        first = torch.zeros(len(index), dtype=torch.long, device=device)  # winner_l1's one mode
        return winner_l1(head.refine(features, base)[:, None], gt, mask, first)

    return fit_frozen_head(head, len(data["gt"]), batch_loss, config.train.refine_epochs, REFINE_LR, REFINE_BATCH,
                           config.seed + SEED_OFFSET, config.train.weight_decay, "refine stage: fitting", progress)


def fit_frozen_head(head: nn.Module, size: int, batch_loss: Callable[[Tensor], Tensor], epochs: int, lr: float,
                    batch: int, seed: int, weight_decay: float, desc: str, progress: bool) -> list[float]:
    """Fit a head that is frozen during the steps, alone, after them: ``epochs`` passes over ``size`` samples in
    batches of ``batch`` drawn by a generator seeded by ``seed``, AdamW at ``lr``; ``batch_loss(index)`` is the
    loss of the samples ``index``. The head is left frozen, in the mode it had.

    Returns:
        The mean loss over each epoch's batches.
    """
    generator = torch.Generator().manual_seed(seed)
    training = head.training
    head.train().requires_grad_(True)
    optimiser = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=weight_decay)
    history = []
    for _ in tqdm(range(epochs), desc=desc, unit="epoch", disable=not progress):
        losses = []
        for index in torch.randperm(size, generator=generator).split(batch):
            loss = batch_loss(index)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            losses.append(loss.item())
        history.append(sum(losses) / len(losses))
    head.train(training).requires_grad_(False)
    return history
