"""The BEV world model's fit (``model.bev_world``, ``train.bev_epochs``, ``train.bev_stride``; docs/design.md 3.2).

Like the PDM and refine heads, the BEV world model is frozen while the planner trains and fitted once the steps
are done, on the frozen planner: one pass over every ``train.bev_stride``-th train key frame reads the scene
queries and the logged trajectory, the synthetic world's logs give each key frame's BEV raster from t to 4 s
(``data/bev.py``, pooled by ``model.bev_pool``), and the model learns the present raster and the flow toward the
future (``BevWorldModel.losses``, their sum) for ``train.bev_epochs`` epochs (AdamW at BEV_LR, batches of
BEV_BATCH, a generator of its own seeded by ``seed``). The planner's other tensors do not change.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.utils.data import Subset

from dynflowdrive.config import Config
from dynflowdrive.data.bev import BevSpec, bev_targets
from dynflowdrive.data.synthetic.logs import pdm_logs
from dynflowdrive.errors import UserError
from dynflowdrive.model.planner import Planner
from dynflowdrive.train.refine_stage import fit_frozen_head, frozen_outputs

BEV_LR = 1e-3
BEV_BATCH = 32
SEED_OFFSET = 15485863  # the stage's generator differs from the other stages'


def bev_inputs(planner: Planner, dataset, config: Config, stride: int, progress: bool = False) -> dict[str, Tensor]:
    """Every ``stride``-th sample of ``dataset``: scene (S, Ns, D), gt (S, T, 3), modes (S, N, T, 3), scores (S, N),
    ego_status (S, E), bev (S, K + 1, C, h, w) the logged raster, and meta. The planner runs in eval mode; it is
    left as it was.

    Raises:
        UserError: when the data carries no scene logs and maps (only the synthetic world's do).
    """
    logs, note = pdm_logs(dataset)
    if logs is None:  # before the planner's pass
        raise UserError(f"model.bev_world is fitted on the BEV world state of the train split: {note}")
    subset = Subset(dataset, range(0, len(dataset), stride))
    columns: dict[str, list[Tensor]] = {"scene": [], "gt": [], "modes": [], "scores": [], "ego_status": []}
    metas: list[dict] = []
    for batch, output in frozen_outputs(planner, subset, config.data.workers, "BEV stage: reading the planner",
                                        progress):
        metas.extend(batch.meta)
        columns["scene"].append(output.scene.float().cpu())
        columns["gt"].append(batch.gt_trajectory.float().cpu())
        columns["modes"].append(output.trajectories.float().cpu())
        columns["scores"].append(output.scores.float().cpu())
        columns["ego_status"].append(batch.ego_status.float().cpu())
    data = {key: torch.cat(values) for key, values in columns.items()}
    data["bev"] = torch.from_numpy(bev_targets(subset, metas, BevSpec(), config.model.bev_pool))
    data["meta"] = metas
    return data


def fit_bev_world(planner: Planner, dataset, config: Config, progress: bool = False,
                  data: dict[str, Tensor] | None = None) -> list[float]:
    """Fit ``planner.bev_world`` for ``config.train.bev_epochs`` epochs on ``dataset`` (the train split), or on
    ``data`` (:func:`bev_inputs`' output) when given.

    Returns:
        The mean loss (present + flow) over each epoch's batches.
    Raises:
        ValueError: when the planner has no BEV world model (``model.bev_world`` is false).
    """
    model = planner.bev_world
    if model is None:
        raise ValueError("the planner has no BEV world model: model.bev_world is false")
    if data is None:
        data = bev_inputs(planner, dataset, config, config.train.bev_stride, progress)
    device = next(model.parameters()).device
    flow_times = torch.Generator().manual_seed(config.seed + SEED_OFFSET + 1)

    def batch_loss(index: Tensor) -> Tensor:
        scene, bev, gt = (data[key][index].to(device) for key in ("scene", "bev", "gt"))
        losses = model.losses(scene, bev, gt, flow_times)
        return losses["present"] + losses["flow"]

    return fit_frozen_head(model, len(data["bev"]), batch_loss, config.train.bev_epochs, BEV_LR, BEV_BATCH,
                           config.seed + SEED_OFFSET, config.train.weight_decay, "BEV stage: fitting", progress)
