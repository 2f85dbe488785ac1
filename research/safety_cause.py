"""Why do the world terms not read safety? The close mode pairs of world-health, taken apart (results/safety_cause/)

world-health's ``safety_auroc_s`` / ``safety_auroc_rec`` ask, over pairs of one sample's modes whose ADE differs by
less than 0.3 m and of which one is unsafe, how well S and L_rec rank the unsafe mode higher. On the live reading
they do not (results/live_trunk_mlp/). This takes those pairs apart: for each pair, whether the unsafe mode collides or
leaves the road, and how each mode errs against the GT: e_lon, the mean over the steps of the absolute error along the
GT's heading at that step, and e_lat, across it. It reports, per kind of unsafe mode, the AUROC with which L_rec, S,
e_lat and e_lon rank the unsafe mode above the safe one (bootstrap 95 % intervals), and over every mode of every
sample how L_rec and S follow e_lat and e_lon (Pearson correlations of the values centred per sample). A world term
that reads one error direction more than the other, where unsafety lies along the other, ranks the unsafe mode low.

Usage: ``python research/safety_cause.py CKPT DATA OUT.json [N]`` from the repository root, CKPT a flow run's
checkpoint (beside its ``NAME.world.safetensors``), N the first val samples (default all). It writes OUT.json and
prints the table. ``python research/safety_cause.py --combine OUT_STEM SEED0.json SEED1.json ...`` writes the seeds'
files together as OUT_STEM.json and their tables as OUT_STEM.md.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

from dynflowdrive.data.sample import collate
from dynflowdrive.data.sources import open_split
from dynflowdrive.evaluation.flow_world import load_flow_world
from dynflowdrive.evaluation.world_health import (
    auroc,
    bootstrap_interval,
    scored_samples,
    similar_pairs,
    unsafe_kinds,
)
from dynflowdrive.io.files import atomic_write_text
from dynflowdrive.losses import trajectory_distance
from dynflowdrive.train.checkpoint import load_planner
from dynflowdrive.train.world_terms import world_terms

SCORES = ("L_rec", "S", "e_lat", "e_lon")
KINDS = ("any", "collision", "off_road")


def error_directions(trajectories: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """e_lat and e_lon (B, M): the mean over steps of the absolute position error of each mode against the GT,
    across and along the GT's heading at that step. trajectories (B, M, T, 3), gt (B, T, 3)."""
    error = trajectories[..., :2] - gt[:, None, :, :2]  # (B, M, T, 2)
    cos, sin = np.cos(gt[:, None, :, 2]), np.sin(gt[:, None, :, 2])
    along = error[..., 0] * cos + error[..., 1] * sin
    across = -error[..., 0] * sin + error[..., 1] * cos
    return np.abs(across).mean(axis=2), np.abs(along).mean(axis=2)


def collect(checkpoint: str, data: str, limit: int | None, batch_size: int = 16) -> dict[str, np.ndarray]:
    """Per scored sample (a frame at t + delta, a complete GT) and mode: ADE, L_rec, S, e_lat, e_lon, collides,
    off_road, each (S, M)."""
    from tqdm import tqdm

    planner, config = load_planner(checkpoint)
    flow, note = load_flow_world(checkpoint, config)
    if flow is None:
        raise SystemExit(f"{checkpoint}: {note}")
    dataset = open_split(config, "val", data)
    count = len(dataset) if limit is None else min(limit, len(dataset))
    generator = torch.Generator().manual_seed(config.seed)
    parts: dict[str, list[np.ndarray]] = {key: [] for key in ("ade", *SCORES, "collision", "off_road")}
    with torch.inference_mode():
        for start in tqdm(range(0, count, batch_size), desc="safety-cause", unit="batch"):
            batch = collate([dataset[i] for i in range(start, min(start + batch_size, count))])
            output = planner.forward_batch(batch)
            terms = world_terms(flow.world_model, flow.features, config, batch, output, planner.encoder,
                                with_flow_loss=False, generator=generator)
            keep = scored_samples(batch)
            modes, gt = output.trajectories.double().numpy(), batch.gt_trajectory.double().numpy()
            lateral, longitudinal = error_directions(modes, gt)
            collides, off_road = unsafe_kinds(modes, batch, config.data.drivable_resolution)
            ade = trajectory_distance(output.trajectories, batch.gt_trajectory, batch.gt_trajectory_mask).numpy()
            values = {"ade": ade, "L_rec": terms.reconstruction.double().numpy(),
                      "S": terms.stability.double().numpy(), "e_lat": lateral, "e_lon": longitudinal,
                      "collision": collides, "off_road": off_road}
            for key, value in values.items():
                parts[key].append(value[keep])
    return {key: np.concatenate(value) for key, value in parts.items()}


def analyse(terms: dict[str, np.ndarray]) -> dict:
    """The AUROCs per kind of unsafe mode over world-health's close pairs, and the correlations over all modes."""
    unsafe = terms["collision"] | terms["off_road"]
    pairs: dict[str, list[tuple[int, int, int]]] = {kind: [] for kind in KINDS}
    for i in range(len(unsafe)):
        for bad, good in zip(*similar_pairs(terms["ade"][i], unsafe[i]), strict=True):
            pairs["any"].append((i, bad, good))
            pairs["collision" if terms["collision"][i, bad] else "off_road"].append((i, bad, good))
    result: dict = {"samples": len(unsafe), "pairs": {}}
    for kind, found in pairs.items():
        entry = {"pairs": len(found)}
        if found:
            rows, bad, good = (np.array(column) for column in zip(*found, strict=True))
            for score in SCORES:
                high, low = terms[score][rows, bad], terms[score][rows, good]
                entry[score] = {"auroc": auroc(high, low), "ci95": list(bootstrap_interval(high, low))}
        result["pairs"][kind] = entry
    centred = {key: (terms[key] - terms[key].mean(axis=1, keepdims=True)).ravel() for key in SCORES}
    result["correlation"] = {world: {error: float(np.corrcoef(centred[world], centred[error])[0, 1])
                                     for error in ("e_lat", "e_lon")} for world in ("L_rec", "S")}
    return result


def table(result: dict) -> str:
    lines = ["| unsafe mode of the pair (pairs) | " + " | ".join(f"AUROC of {score}" for score in SCORES) + " |",
             "|---|" + "---|" * len(SCORES)]
    for kind, entry in result["pairs"].items():
        cells = [f"{entry[s]['auroc']:.2f} [{entry[s]['ci95'][0]:.2f}, {entry[s]['ci95'][1]:.2f}]" if s in entry
                 else "—" for s in SCORES]
        lines.append(f"| {kind.replace('_', ' ')} ({entry['pairs']}) | " + " | ".join(cells) + " |")
    correlation = result["correlation"]
    lines.append("")
    lines.append("Over every mode, centred per sample: " + "; ".join(
        f"{world} with e_lat {c['e_lat']:+.2f}, with e_lon {c['e_lon']:+.2f}"
        for world, c in correlation.items()))
    return "\n".join(lines)


def combine(stem: Path, paths: list[str]) -> str:
    """The per-seed results of ``paths`` as one JSON and one markdown file beside ``stem``; returns the markdown."""
    per_seed = {f"seed{seed}": json.loads(Path(path).read_text()) for seed, path in enumerate(paths)}
    text = "\n\n".join(f"### {seed} ({result['samples']} val samples; `{result['command']}`)\n\n{table(result)}"
                         for seed, result in per_seed.items())
    record = {"command": f"python research/safety_cause.py --combine {stem} {' '.join(paths)}", "per_seed": per_seed}
    atomic_write_text(stem.with_suffix(".json"), json.dumps(record, indent=1) + "\n")
    atomic_write_text(stem.with_suffix(".md"), text + "\n")
    return text


def main(argv: list[str]) -> None:
    if argv[:1] == ["--combine"] and len(argv) >= 3:
        print(combine(Path(argv[1]), argv[2:]))
        return
    if len(argv) not in (3, 4):
        raise SystemExit(__doc__.split("Usage: ")[1])
    checkpoint, data, out = argv[:3]
    result = analyse(collect(checkpoint, data, int(argv[3]) if len(argv) == 4 else None))
    result["command"] = f"python research/safety_cause.py {checkpoint} {data} {out}" + (
        f" {argv[3]}" if len(argv) == 4 else "")
    atomic_write_text(Path(out), json.dumps(result, indent=1) + "\n")
    print(table(result))


if __name__ == "__main__":
    main(sys.argv[1:])
