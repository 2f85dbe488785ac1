"""The PDM head's fit (``model.pdm_head``, ``train.pdm_epochs``, ``train.pdm_stride``; docs/design.md 3.2).

Like the refine head, the PDM head is frozen while the planner trains and fitted once the steps are done, on
the frozen planner: one pass over every ``train.pdm_stride``-th train key frame reads what the head reads of
each of the command's modes, and the PDM simulator scores every mode on the key frame's logged scene (the
synthetic world's logs, ``data.synthetic.logs``; a planner never sees them). The head then learns each mode's
score by binary cross-entropy for ``train.pdm_epochs`` epochs (AdamW at PDM_LR, batches of PDM_BATCH, a
generator of its own seeded by ``seed``). It runs before the refine stage, which then refines the mode the head
chooses. The planner's other tensors do not change.

Dimensions: S scored key frames, N modes, F = D + 3T the head's input width.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.utils.data import Subset

from dynflowdrive.config import Config
from dynflowdrive.data.synthetic.logs import pdm_logs
from dynflowdrive.errors import UserError
from dynflowdrive.metrics import pdm
from dynflowdrive.metrics.closed_loop import extend_to_pdm_horizon
from dynflowdrive.model.planner import Planner
from dynflowdrive.train.refine_stage import fit_frozen_head, frozen_outputs

PDM_LR = 1e-3
PDM_BATCH = 64
SEED_OFFSET = 104729  # the stage's generator differs from the data order's and the refine stage's


def pdm_targets(planner: Planner, dataset, config: Config, progress: bool = False) -> dict[str, Tensor]:
    """Every ``train.pdm_stride``-th sample of ``dataset``: features (S, N, F), what the PDM head reads of each
    mode, and pdms (S, N), each mode's PDM score in [0, 1] (NavSim v1.1, ``config.pdm.velocity_regulariser``).
    The planner runs in eval mode on its device; it is left in the mode it had.

    Raises:
        UserError: when ``dataset`` carries no PDM scenes (only the stored synthetic world does).
    """
    logs, note = pdm_logs(dataset, config.pdm.velocity_regulariser)
    if logs is None:
        raise UserError(f"model.pdm_head is fitted on the PDM scores of the train split's modes: {note}")
    subset = Subset(dataset, range(0, len(dataset), config.train.pdm_stride))
    features, scores = [], []
    for batch, output in frozen_outputs(planner, subset, config.data.workers, "PDM stage: scoring the modes",
                                        progress):
        features.append(output.pdm_inputs.float().cpu())
        for modes, meta in zip(output.trajectories.double().cpu().numpy(), batch.meta, strict=True):
            scene, reference = logs.scene_and_reference(meta)
            # (N, 8, 3) in one call: each mode's EP is against the reference alone, so each gets the score it
            # would get as the plan (tests/test_pdm_head.py)
            plans = extend_to_pdm_horizon(modes)
            scores.append(torch.from_numpy(pdm.score_trajectories(scene, plans, reference, logs.regulariser).pdms))
    return {"features": torch.cat(features), "pdms": torch.stack(scores).float()}


def fit_pdm_head(planner: Planner, dataset, config: Config, progress: bool = False) -> list[float]:
    """Fit ``planner.pdm_head`` for ``config.train.pdm_epochs`` epochs on ``dataset`` (the train split).

    Returns:
        The mean binary cross-entropy of the predicted PDM scores over each epoch's batches.
    Raises:
        ValueError: when the planner has no PDM head (``model.pdm_head`` is false).
    """
    head = planner.pdm_head
    if head is None:
        raise ValueError("the planner has no PDM head: model.pdm_head is false")
    data = pdm_targets(planner, dataset, config, progress)
    device = next(head.parameters()).device

    def batch_loss(index: Tensor) -> Tensor:
        features, target = data["features"][index].to(device), data["pdms"][index].to(device)
        return torch.nn.functional.binary_cross_entropy_with_logits(head.logits(features), target)

    return fit_frozen_head(head, len(data["pdms"]), batch_loss, config.train.pdm_epochs, PDM_LR, PDM_BATCH,
                           config.seed + SEED_OFFSET, config.train.weight_decay, "PDM stage: fitting", progress)
