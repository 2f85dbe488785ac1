"""What a run's learned warp depth reads (``world_model.warp_depth: learned``; results/live_trunk/)

For the first N val samples, the inverse depth the head adds to each cell of the VAE latent, by cell row: its mean
and spread over samples, views and columns, next to the flat world's (1 / ground distance, 0 at infinity), and the
median depth the rows then have.

Usage: ``python research/warp_depth_stats.py CHECKPOINT DATA [N]`` from the repository root (N = 64).
"""

from __future__ import annotations

import argparse

import torch

from dynflowdrive.data.sample import collate
from dynflowdrive.data.sources import open_split
from dynflowdrive.evaluation.flow_world import load_flow_world
from dynflowdrive.model.world_features import sample_keys
from dynflowdrive.train.checkpoint import load_planner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("data")
    parser.add_argument("samples", type=int, nargs="?", default=64)
    args = parser.parse_args()
    _, config = load_planner(args.checkpoint)
    flow, note = load_flow_world(args.checkpoint, config)
    warp = flow.world_model.warp if flow is not None else None
    if warp is None or warp.depth is None:
        raise SystemExit(f"{args.checkpoint}: no learned warp depth ({note or 'world_model.warp_depth is ground'})")
    dataset = open_split(config, "val", args.data)
    count = min(args.samples, len(dataset))
    learned = []
    with torch.inference_mode():
        for start in range(0, count, 16):
            batch = collate([dataset[i] for i in range(start, min(start + 16, count))])
            fine = flow.features.fine_grid(batch.images, sample_keys(batch))  # (B, V, h, w, D)
            learned.append(warp.depth_offset(fine))  # (B, V, h, w)
    learned = torch.cat(learned)
    views, rows, columns = learned.shape[1:]
    flat = warp.flat_inverse_depth((rows, columns)).reshape(views, rows, columns)
    total = (flat + learned).clamp_min(0.0)
    print(f"head: bias {warp.depth.bias.item():+.4f} 1/m, |weight| {warp.depth.weight.norm().item():.4f}")
    print("row | flat inverse depth (1/m) | learned: mean, std | median depth (m)")
    for row in range(rows):
        median = total[:, :, row].median().item()
        depth = f"{1 / median:.1f}" if median > 0 else "infinity"
        print(f"{row} | {flat[:, row].mean().item():.4f} | {learned[:, :, row].mean().item():+.4f}, "
              f"{learned[:, :, row].std().item():.4f} | {depth}")


if __name__ == "__main__":
    main()
