"""A flow-only probe on the cached latents: does the live field rank the logged future, and which lever helps?
(docs/world_model.md "The rollout from the ego-motion warp"; results/ranking_probes/)

Trains the world model of a suite variant alone, without the planner, on the latent cache of the train split and
its counterfactual futures: train scenes 0-89, each step 32 key frames x the GT and the family's alternatives;
the key frames of scenes 90-99 are held out. Every ``--every`` steps it prints and keeps, on the held-out frames:
the counterfactual ranking (GT against world-health's perturbations, on the logged future), per kind; the rendered
ranking over the family; the field's effect of an alternative against the rendered effect (median norm ratio,
mean cosine, slope); the rollout skill.

Usage: ``python research/flow_probe.py OUT.json STEPS [--every N] [--silent] [--effect W] [KEY=VALUE ...]`` from the
repository root, after ``dynflowdrive generate --out data/synthetic``; KEY=VALUE are config overrides of the
variant (e.g. ``world_model.ego_warp=true world_model.warp_source=latent``). ``--silent`` zeroes the field's output
and trains nothing: the rollout is its start (z_w(t), or the warp), so STEPS 0 measures the warp alone.
``--effect W`` adds W x |(rollout(T_a) - rollout(GT)) - (z_a - z_logged)|^2, a loss on the effect itself.
``--train-frames N`` trains on a fixed random N of the train key frames (seeded) instead of all of them. With
``world_model.warp_source=pixels`` every start (the cameras at t warped to each trajectory's pose, encoded and read)
is computed once before training, for the training frames and the held-out ones (about 0.1 s a trajectory).
The counterfactual futures are rendered and encoded once into runs/latent_cache (about 15 min).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.evaluation.world_health import PERTURBATIONS, family_ranking, perturbed_trajectories
from dynflowdrive.experiments.suites import VARIANTS, run_config
from dynflowdrive.io.files import atomic_write_text
from dynflowdrive.model.ego_warp import PixelSource
from dynflowdrive.model.latent_store import prepare_counterfactuals, prepare_latents
from dynflowdrive.model.world_features import COUNTERFACTUAL_SUFFIX, NEXT_SUFFIX, build_world_features
from dynflowdrive.model.world_models import world_model_of
from dynflowdrive.selection import reconstruction_error

HELD_OUT_FROM = 90  # scenes from here on are held out
BATCH, CHUNK = 32, 64


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("steps", type=int)
    parser.add_argument("--every", type=int, default=100)
    parser.add_argument("--silent", action="store_true")
    parser.add_argument("--effect", type=float, default=0.0)
    parser.add_argument("--variant", default="dfd_live_cf_spread")
    parser.add_argument("--data", default="data/synthetic")
    parser.add_argument("--train-frames", type=int, default=0)
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_intermixed_args()
    torch.manual_seed(0)
    config = run_config(VARIANTS[args.variant], "trunk", 0, tuple(args.overrides))
    dataset = SyntheticDataset(args.data, "train", config.data)
    features = build_world_features(config.world_model, config.vae, config.model.width, config.model.max_views, 0)
    prepare_latents(features, dataset, "runs/latent_cache", progress=False)
    prepare_counterfactuals(features, dataset, "runs/latent_cache", config.world_model.counterfactuals or 4)

    rows = []
    for scene, k in dataset.index:
        token = dataset.token(scene, k)
        if token + COUNTERFACTUAL_SUFFIX not in features.cache:
            continue
        sample = dataset.compose(scene, k)
        if sample.next_valid and sample.gt_trajectory_mask.all():
            rows.append((scene, token, torch.from_numpy(sample.gt_trajectory), sample.command, k))
    tokens = [row[1] for row in rows]
    with torch.no_grad():
        latents = torch.stack([features.cache[t] for t in tokens]).float()  # (N, V, C, h, w)
        z_t = torch.cat([features.read(latents[i:i + 256]) for i in range(0, len(tokens), 256)])
        z_next = torch.cat([features.read(torch.stack([features.cache[t + NEXT_SUFFIX]
                                                       for t in tokens[i:i + 256]]).float())
                            for i in range(0, len(tokens), 256)])
        alt_z = torch.stack([features.read(features.cache[t + COUNTERFACTUAL_SUFFIX].float()) for t in tokens])
        fine = latents if config.world_model.warp_source == "latent" else None
    alt_traj = torch.stack([features.counterfactual_trajectories[t] for t in tokens]).float()
    gt = torch.stack([row[2] for row in rows]).float()
    commands, scenes = np.array([row[3] for row in rows]), np.array([row[0] for row in rows])
    train_index, held = np.nonzero(scenes < HELD_OUT_FROM)[0], np.nonzero(scenes >= HELD_OUT_FROM)[0]
    if args.train_frames:
        train_index = np.sort(np.random.default_rng(0).choice(train_index, args.train_frames, replace=False))
    other = torch.zeros_like(gt[held])
    for j, i in enumerate(held):  # another held-out sample's GT with the same command
        same = held[(commands[held] == commands[i]) & (held != i)]
        other[j] = gt[same[(j * 7) % len(same)]] if len(same) else gt[i]
    times = torch.arange(1, gt.shape[1] + 1, dtype=torch.float32) * 0.5
    print(f"{len(rows)} key frames, {len(held)} held out", flush=True)

    world = world_model_of(config)
    if args.silent:
        torch.nn.init.zeros_(world.network.output.weight)
        torch.nn.init.zeros_(world.network.output.bias)
    optimiser = torch.optim.AdamW(world.parameters(), lr=config.train.lr, weight_decay=1e-4)
    generator = torch.Generator().manual_seed(0)
    world_config = config.world_model

    def source(index: torch.Tensor) -> torch.Tensor | None:
        """What warp_source: latent warps: the lifted latent before the pooling (GridWorldFeatures.fine_grid)."""
        return None if fine is None else fine[index].permute(0, 1, 3, 4, 2) @ features.lift

    def condition_of(rows: torch.Tensor, conditions: torch.Tensor, starts: torch.Tensor | None = None):
        condition = world.condition(z_t[rows], conditions, source(rows))
        if starts is not None:  # warp_source pixels: the precomputed starts replace the (cells') warp
            condition.start = starts
        return condition

    pixels = world_config.ego_warp and world_config.warp_source == "pixels"

    def pixel_starts(index: np.ndarray, conditions: torch.Tensor) -> torch.Tensor:
        """(R, C, Ns, D) world.start from the warped cameras of key frames ``index`` under ``conditions``."""
        out = []
        for i in range(0, len(index), 8):
            chunk = index[i:i + 8]
            images = torch.stack([torch.from_numpy(np.asarray(dataset.scene(int(rows[j][0])).images[rows[j][4]]))
                                  for j in chunk])
            with torch.no_grad():
                out.append(world.start(z_t[torch.from_numpy(chunk)], conditions[i:i + 8],
                                       PixelSource(images, features.encode_frames)))
        return torch.cat(out)

    held_starts = {}
    train_starts = None
    if pixels:
        began = time.time()
        index = torch.from_numpy(held)
        held_starts["perturbed"] = pixel_starts(held, torch.cat(
            [gt[index][:, None], perturbed_trajectories(gt[index], times, other)], dim=1))
        held_starts["family"] = pixel_starts(held, torch.cat([gt[index][:, None], alt_traj[index]], dim=1))
        train_starts = torch.zeros(len(rows), 1 + alt_traj.shape[1], *z_t.shape[1:])
        index = torch.from_numpy(train_index)
        train_starts[index] = pixel_starts(train_index, torch.cat([gt[index][:, None], alt_traj[index]], dim=1))
        print(f"pixel starts of {len(held)} held-out and {len(train_index)} train key frames in "
              f"{time.time() - began:.0f} s", flush=True)

    def rollouts(index: torch.Tensor, conditions: torch.Tensor, starts: torch.Tensor | None = None) -> torch.Tensor:
        finals = []
        for i in range(0, len(index), CHUNK):
            rows_, chunk = index[i:i + CHUNK], conditions[i:i + CHUNK]
            part = None if starts is None else starts[i:i + CHUNK]
            finals.append(world.rollout(z_t[rows_], chunk, condition_of(rows_, chunk, part)).final)
        return torch.cat(finals)

    def evaluate() -> dict:
        world.eval()
        with torch.no_grad():
            index = torch.from_numpy(held)
            perturbed = torch.cat([gt[index][:, None], perturbed_trajectories(gt[index], times, other)], dim=1)
            final = rollouts(index, perturbed, held_starts.get("perturbed"))
            errors = reconstruction_error(final, z_next[index])  # (H, 1 + P)
            wins = (errors[:, :1] < errors[:, 1:]).double()
            family = rollouts(index, torch.cat([gt[index][:, None], alt_traj[index]], dim=1), held_starts.get("family"))
            futures = torch.cat([z_next[index][:, None], alt_z[index]], dim=1)
            predicted = (family[:, 1:] - family[:, :1]).flatten(2).double()
            rendered = (futures[:, 1:] - futures[:, :1]).flatten(2).double()
            copy = (z_t[index] - z_next[index]).pow(2).mean(dim=(1, 2))
        world.train()
        return {"ranking": float(wins.mean()),
                "by_kind": {kind: float(wins[:, j].mean()) for j, kind in enumerate(PERTURBATIONS)},
                "rendered_ranking": float(family_ranking(family, futures).mean()),
                "effect_ratio": float((predicted.norm(dim=2) / rendered.norm(dim=2)).median()),
                "effect_cosine": float(F.cosine_similarity(predicted, rendered, dim=2).mean()),
                "effect_slope": float((predicted * rendered).sum() / rendered.pow(2).sum()),
                "skill": float(1 - errors[:, 0].mean() / copy.mean())}

    log, start = [], time.time()
    if args.steps == 0:
        log.append({"step": 0, **evaluate()})
        print(json.dumps(log[-1]), flush=True)
    for step in range(1, args.steps + 1):
        pick = torch.from_numpy(np.random.default_rng(step).choice(train_index, BATCH, replace=False))
        conditions = torch.cat([gt[pick][:, None], alt_traj[pick]], dim=1)  # (B, 1+A, T, 3)
        targets = torch.cat([z_next[pick][:, None], alt_z[pick]], dim=1)  # (B, 1+A, Ns, D)
        condition = condition_of(pick, conditions, None if train_starts is None else train_starts[pick])
        flow = world.flow_loss(z_t[pick], targets, conditions, condition, generator).mean()
        final = world.rollout(z_t[pick], conditions, condition, generator=generator).final
        loss = world_config.rec_weight * reconstruction_error(final, targets).mean() + world_config.flow_weight * flow
        if args.effect:
            effect = (final[:, 1:] - final[:, :1]) - (targets[:, 1:] - targets[:, :1])
            loss = loss + args.effect * effect.pow(2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if step % args.every == 0 or step == args.steps:
            log.append({"step": step, "seconds": round(time.time() - start, 1), **evaluate()})
            print(json.dumps(log[-1]), flush=True)
    atomic_write_text(Path(args.out), json.dumps({"args": vars(args), "log": log}, indent=1) + "\n")


if __name__ == "__main__":
    main()
