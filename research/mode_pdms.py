"""How much could a choice among a planner's modes add to its PDM score? (results/pdm_choice/)

Scores each of the command's modes of a checkpoint on a synthetic split with the PDM simulator, each alone as
a plan is scored, and prints the mean PDMS (0-100) of: the planned trajectory (refined with ``model.refine``),
the highest-scoring mode, the L2-closest mode, the best mode by PDMS (an oracle no planner has), the mean over
the modes, and the logged expert trajectory.

Usage: ``python research/mode_pdms.py CKPT DATA [--split val] [--out FILE]`` (the test split is never tuned on).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from dynflowdrive.data.loader import make_loader
from dynflowdrive.data.sources import open_split
from dynflowdrive.data.synthetic.logs import pdm_logs
from dynflowdrive.io.files import atomic_write_text
from dynflowdrive.losses import trajectory_distance
from dynflowdrive.metrics import pdm
from dynflowdrive.metrics.closed_loop import extend_to_pdm_horizon
from dynflowdrive.train.checkpoint import load_planner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("data")
    parser.add_argument("--split", default="val")
    parser.add_argument("--out")
    args = parser.parse_args()
    planner, config = load_planner(args.checkpoint)
    planner.eval()
    dataset = open_split(config, args.split, args.data)
    logs, note = pdm_logs(dataset, config.pdm.velocity_regulariser)
    if logs is None:
        raise SystemExit(note)
    rows = {key: [] for key in ("plan", "highest", "closest", "oracle", "mean", "expert")}
    with torch.no_grad():
        for batch in make_loader(dataset, 32, shuffle=False, workers=0):
            output = planner.forward_batch(batch)
            closest = trajectory_distance(output.trajectories, batch.gt_trajectory, batch.gt_trajectory_mask).argmin(1)
            candidates = torch.cat([output.trajectories, output.best_trajectory[:, None], batch.gt_trajectory[:, None]],
                                   dim=1).double().numpy()  # (B, N + 2, T, 3)
            for i, meta in enumerate(batch.meta):
                scene, reference = logs.scene_and_reference(meta)
                scores = pdm.score_trajectories(scene, extend_to_pdm_horizon(candidates[i]), reference,
                                                logs.regulariser).pdms
                modes = scores[:-2]
                rows["plan"].append(scores[-2])
                rows["expert"].append(scores[-1])
                rows["highest"].append(modes[int(output.scores[i].argmax())])
                rows["closest"].append(modes[int(closest[i])])
                rows["oracle"].append(modes.max())
                rows["mean"].append(modes.mean())
    summary = {"checkpoint": args.checkpoint, "split": args.split, "samples": len(rows["plan"]),
               **{key: round(100 * float(np.mean(values)), 2) for key, values in rows.items()}}
    text = json.dumps(summary, indent=1)
    print(text)
    if args.out:
        atomic_write_text(Path(args.out), text + "\n")


if __name__ == "__main__":
    main()
