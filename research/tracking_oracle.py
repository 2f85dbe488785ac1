"""Where is the simulator's danger: at a mode's waypoints, or where the ego would drive them? (results/choice/)

On the logged BEV future of every val key frame, the ego box's overlap with road users and its share off the
drivable area (``model/bev_world_model.step_safety``), read at each mode's own waypoints and at the poses the PDM
score's LQR tracker and bicycle drive from the logged ego state; for each, the AUROC with which it ranks the
unsafe mode (NC < 1, DAC < 1) of close pairs higher (ADE within 0.3 m), at 1 m and 2 m cells.

Usage: ``python research/tracking_oracle.py RUN_DIR DATA LABELS`` (LABELS: the val labels of the run's modes,
research/choice_ceiling.py's cache).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from bev_safety import pair_auroc
from choice_ceiling import build, read_run  # the sibling script's (research/ is the script's folder)

from dynflowdrive.data.bev import BevSpec, pooled
from dynflowdrive.data.sources import open_split
from dynflowdrive.losses import trajectory_distance
from dynflowdrive.metrics import pdm
from dynflowdrive.model.bev_world_model import step_safety
from dynflowdrive.train.bev_stage import bev_inputs
from dynflowdrive.train.pdm_stage import mode_labels


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("data")
    parser.add_argument("labels", type=Path)
    args = parser.parse_args()
    state, stored = read_run(args.run)
    module, config = build(stored, state, ["model.bev_world=true", "model.bev_pool=1"])
    val = open_split(config, "val", args.data)
    held = bev_inputs(module.planner, val, config, 1)
    labels = mode_labels(val, held["meta"], held["modes"].double(), config, args.labels).numpy()
    ade = trajectory_distance(held["modes"], held["gt"], torch.ones(held["gt"].shape[:2], dtype=torch.bool)).numpy()
    unsafe = {"collision": labels[..., pdm.SCORE_KEYS.index("nc")] < 1,
              "off_road": labels[..., pdm.SCORE_KEYS.index("dac")] < 1}
    modes = held["modes"].shape[1]
    for pool in (1, 2):
        future = torch.from_numpy(pooled(held["bev"].numpy(), pool))[:, 1:, None]
        future = future.expand(-1, -1, modes, -1, -1, -1).transpose(1, 2)
        for name, status in (("waypoints", None), ("tracked", held["ego_status"])):
            reading = step_safety(future, held["modes"], BevSpec(), pool, status).amax(-2).numpy()
            print(f"{pool} m cells, {name}:", {kind: pair_auroc(reading[..., i], unsafe[kind], ade)
                                               for i, kind in enumerate(unsafe)})


if __name__ == "__main__":
    main()
