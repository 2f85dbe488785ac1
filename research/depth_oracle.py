"""How far would the ego-motion warp rank trajectories with the world's true depth? (results/ranking_probes/)

The warp (model/ego_warp.py) ends every ray on the flat ground or at infinity; the learned depth head of
``warp_depth: learned`` settled on a near-constant offset (research/warp_depth_stats.py). This measures what a
better depth could give before anything is trained for it. For the first N samples of the val split and each of
world-health's perturbations of the GT (left, right, slower, faster, another sample's GT), the world renders the
cameras at t + delta from the pose the trajectory reaches, with the inverse depth of every pixel
(``Renderer.render(with_depth=True)``), and the warp of the run's world model moves the VAE latent at t with:

- ``flat``: the flat world (the warp the run trained with);
- ``depth at t``: the true inverse depth of each cell at t, read at the same cell index at t + delta, which is
  what a per-cell head that reads the frame at t could learn at best;
- ``depth at t + delta``: the true inverse depth each cell sees from the pose the trajectory reaches (it uses the
  future, so no model has it: the ceiling of any depth).

Each start is scored alone (the warp as the prediction) and with the run's trained field rolled out from it:
the counterfactual ranking on the logged future per kind, and the effect of switching from the GT to the
perturbation against its rendered effect (median norm ratio, mean cosine; world_health.rendered_effects).

Usage: ``python research/depth_oracle.py CKPT DATA OUT.json [N]`` from the repository root, CKPT a run with
``world_model.ego_warp`` and ``warp_source: latent`` (one ray per cell), N the val samples (default all). It writes
OUT.json and beside it OUT.png, the ranking per kind of every start; ``python research/depth_oracle.py --chart
OUT.json`` draws the chart again from the JSON.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from dynflowdrive.data.sample import collate
from dynflowdrive.data.sources import open_split
from dynflowdrive.data.synthetic.counterfactual import FutureRenderer
from dynflowdrive.evaluation.flow_world import load_flow_world
from dynflowdrive.evaluation.world_health import (
    PERTURBATIONS,
    batch_perturbations,
    has_same_command,
    rendered_effects,
    scored_samples,
)
from dynflowdrive.io.files import atomic_write_text
from dynflowdrive.model.ego_warp import PixelSource
from dynflowdrive.model.world_features import encode_views
from dynflowdrive.selection import reconstruction_error
from dynflowdrive.train.checkpoint import load_planner
from dynflowdrive.train.world_terms import world_terms

STARTS = ("flat", "depth at t", "depth at t + delta", "unpooled latent, flat", "pixels, flat",
          "pixels, depth at t + delta")
BATCH = 16


def render_batch(dataset, indices: list[int], conditions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sample: the frames (C, V, 3, H, W) at t + delta under each condition (C, T, 3), their inverse depth
    (C, V, H, W), and the inverse depth (V, H, W) the cameras see at t."""
    delta = dataset.data.delta
    frames, future_depth, present_depth = [], [], []
    renderer, scene_of = None, None
    for row, i in enumerate(indices):
        scene_index, k = dataset.index[i]
        if scene_index != scene_of:
            renderer = FutureRenderer(dataset.root / dataset.scene_names[scene_index], dataset.manifest["world"])
            scene_of = scene_index
        if k + delta >= renderer.keyframes:
            shape = renderer.image_shape
            frames.append(np.zeros((len(conditions[row]), *shape), np.uint8))
            future_depth.append(np.zeros((len(conditions[row]), shape[0], *shape[2:]), np.float32))
            present_depth.append(np.zeros((shape[0], *shape[2:]), np.float32))
            continue
        images, depth = renderer.render(k, conditions[row], delta, with_depth=True)
        frames.append(images)
        future_depth.append(depth)
        log, step = renderer.log, int(renderer.log["keyframe_steps"][k])
        shown = log["present"][step]
        present_depth.append(renderer.renderer.render(renderer.ground, log["ego"][step, :3],
                                                      log["boxes"][step, shown][:, :7].astype(np.float64),
                                                      log["colours"][shown], with_depth=True)[1])
    return np.stack(frames), np.stack(future_depth), np.stack(present_depth)


def cell_depth(depth: torch.Tensor, cells: tuple[int, int]) -> torch.Tensor:
    """(..., V, H, W) inverse depth per pixel -> (..., V*h*w) its mean over each cell of the fine latent grid."""
    lead, (views, height, width) = depth.shape[:-3], depth.shape[-3:]
    pooled = F.adaptive_avg_pool2d(depth.reshape(-1, height, width), cells)  # (N*V, h, w)
    return pooled.reshape(*lead, views * cells[0] * cells[1])


def flat_depth(world, cells: tuple[int, int], conditions: torch.Tensor) -> torch.Tensor:
    """(B, C, P) the flat world's inverse depth of every cell of a ``cells`` grid, given explicitly (a learned depth
    head of the run is left out: it reads latent cells)."""
    return world.warp.flat_inverse_depth(cells)[None, None].expand(*conditions.shape[:2], -1)


def unpooled_source(features, images: torch.Tensor) -> torch.Tensor:
    """(B, V, h, w, D) the lifted VAE latent before ``latent_pool``: the latent warp at the VAE's own resolution."""
    return encode_views(features.vae, images, 1).permute(0, 1, 3, 4, 2) @ features.lift


def chart(result: dict, path: Path) -> Path:
    """Grouped bars: the counterfactual ranking per perturbation kind of every start, alone and with the field."""
    from matplotlib.figure import Figure

    from dynflowdrive.viz.plotting import save_png

    rows = result["rows"]
    fig = Figure(figsize=(10, 4.2))
    axes = fig.subplots(1, 2, sharey=True)
    width = 0.8 / len(STARTS)
    for ax, field in zip(axes, (False, True), strict=True):
        for j, start in enumerate(STARTS):
            row = next(r for r in rows if r["start"] == start and r["field"] == field)
            x = np.arange(len(PERTURBATIONS) + 1) + (j - (len(STARTS) - 1) / 2) * width
            ax.bar(x, [row["by_kind"][k] for k in PERTURBATIONS] + [row["ranking"]], width, label=start)
        ax.axhline(0.8, color="black", lw=0.8, ls="--")
        ax.axhline(0.5, color="grey", lw=0.6, ls=":")
        ax.set_xticks(np.arange(len(PERTURBATIONS) + 1), [*PERTURBATIONS, "all"])
        ax.set_ylim(0.3, 1.02)
        ax.set_title("the warp alone" if not field else "the run's trained field from it")
    axes[0].set_ylabel("counterfactual ranking (0.5 chance, 0.8 target)")
    axes[1].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"{result['samples']} val samples: where the warp's start is made, and with which depth")
    fig.tight_layout()
    return save_png(fig, path)


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--chart":
        path = Path(sys.argv[2])
        print(f"wrote {chart(json.loads(path.read_text()), path.with_suffix('.png'))}")
        return
    if len(sys.argv) not in (4, 5):
        sys.exit(__doc__.split("Usage: ")[1].split("\n\n")[0])
    checkpoint, data, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    planner, config = load_planner(checkpoint)
    flow, note = load_flow_world(checkpoint, config)
    if flow is None or flow.world_model.warp is None or config.world_model.warp_source != "latent":
        sys.exit(f"{checkpoint}: needs a flow world model with ego_warp and warp_source latent ({note})")
    if flow.world_model.warp.subpoints != 1:
        sys.exit(f"{checkpoint}: the measurement gives one depth per cell; the run traces "
                 f"{flow.world_model.warp.subpoints} rays per cell")
    world = flow.world_model
    dataset = open_split(config, "val", data)
    count = len(dataset) if len(sys.argv) == 4 else min(int(sys.argv[4]), len(dataset))
    times = torch.arange(1, config.data.num_future + 1, dtype=torch.float32) / config.world.keyframe_hz
    wins = {(start, field, kind): [] for start in STARTS for field in (False, True) for kind in PERTURBATIONS}
    effects = {(start, field, kind): {"ratio": [], "cosine": []} for start, field, kind in wins}
    for first in range(0, count, BATCH):
        indices = list(range(first, min(first + BATCH, count)))
        batch = collate([dataset[i] for i in indices])
        with torch.inference_mode():
            output = planner.forward_batch(batch)
            terms = world_terms(world, flow.features, config, batch, output, planner.encoder, with_flow_loss=False)
            conditions = torch.cat([batch.gt_trajectory[:, None], batch_perturbations(batch, times)], dim=1)
            frames, future, present = render_batch(dataset, indices, conditions.numpy())
            rendered = flow.features.read(flow.features.latents(torch.from_numpy(frames).flatten(0, 1)))
            futures = torch.cat([terms.z_next[:, None], rendered.unflatten(0, conditions.shape[:2])[:, 1:]], dim=1)
            cells = tuple(terms.source.shape[2:4])
            depths = {"depth at t": cell_depth(torch.from_numpy(present), cells)[:, None].expand(
                          -1, conditions.shape[1], -1),
                      "depth at t + delta": cell_depth(torch.from_numpy(future), cells)}
            condition = world.condition(terms.z_t, conditions, terms.source)
            unpooled = unpooled_source(flow.features, batch.images)
            pixels = PixelSource(batch.images, flow.features.encode_frames)
            image_cells = tuple(batch.images.shape[-2:])
            starts = {"flat": condition.start,
                      **{name: world.start(terms.z_t, conditions, terms.source, depth)
                         for name, depth in depths.items()},
                      "unpooled latent, flat": world.start(terms.z_t, conditions, unpooled,
                                                           flat_depth(world, tuple(unpooled.shape[2:4]), conditions)),
                      "pixels, flat": world.start(terms.z_t, conditions, pixels,
                                                  flat_depth(world, image_cells, conditions)),
                      "pixels, depth at t + delta": world.start(terms.z_t, conditions, pixels,
                                                                torch.from_numpy(future).flatten(2))}
            keep = scored_samples(batch)
            other = keep & has_same_command(batch.command.numpy())
            for name, start in starts.items():
                condition.start = start
                rollout = world.rollout(terms.z_t, conditions, condition).final
                for field, prediction in ((False, start), (True, rollout)):
                    errors = reconstruction_error(prediction, terms.z_next)  # (B, 1 + P)
                    effect = rendered_effects(prediction, futures)
                    for p, kind in enumerate(PERTURBATIONS):
                        rows = other if kind == "other" else keep
                        wins[name, field, kind] += (errors[rows, 0] < errors[rows, p + 1]).tolist()
                        for key in ("ratio", "cosine"):
                            effects[name, field, kind][key] += effect[key][rows, p].tolist()
        print(f"{indices[-1] + 1}/{count} samples", flush=True)
    result = {"checkpoint": str(checkpoint), "samples": len(wins["flat", False, "left"]), "rows": []}
    for start in STARTS:
        for field in (False, True):
            by_kind = {kind: float(np.mean(wins[start, field, kind])) for kind in PERTURBATIONS}
            pooled = [w for kind in PERTURBATIONS for w in wins[start, field, kind]]
            result["rows"].append({
                "start": start, "field": field, "ranking": float(np.mean(pooled)), "by_kind": by_kind,
                "norm_ratio": {k: float(np.median(effects[start, field, k]["ratio"])) for k in PERTURBATIONS},
                "cosine": {k: float(np.mean(effects[start, field, k]["cosine"])) for k in PERTURBATIONS}})
    atomic_write_text(out, json.dumps(result, indent=1) + "\n")
    chart(result, out.with_suffix(".png"))
    print(f"| start | field | ranking | {' / '.join(PERTURBATIONS)} | cosine {' / '.join(PERTURBATIONS)} |")
    print("|---|---|---|---|---|")
    for row in result["rows"]:
        print(f"| {row['start']} | {'trained' if row['field'] else 'none'} | {row['ranking']:.3f} | "
              + " / ".join(f"{row['by_kind'][k]:.2f}" for k in PERTURBATIONS) + " | "
              + " / ".join(f"{row['cosine'][k]:.2f}" for k in PERTURBATIONS) + " |")


if __name__ == "__main__":
    main()
