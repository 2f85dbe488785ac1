"""One val sample's modes on the logged and the predicted BEV future, and the mode each rule picks (results/choice/).

Left: the logged BEV world state at 4 s (drivable area grey, lane boundaries light, road users over the 4 s
darker as time goes on) with the six modes where the ego would drive them (the PDM score's tracker), each
labelled with its PDM score. Right: the BEV world model's predicted future of the mode it picks. Markers: the
score head's choice, the PDM head's, the world model's, and the best mode by PDMS.

Usage: ``python research/choice_figure.py WORLD_CKPT PDM_CKPT DATA LABELS OUT.png [--sample K]`` (WORLD_CKPT from
bev_safety.py, PDM_CKPT from choice_ceiling.py, LABELS the val labels both scored).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

from dynflowdrive.data.bev import BevSpec, bev_from_scene  # noqa: E402
from dynflowdrive.data.loader import make_loader  # noqa: E402
from dynflowdrive.data.sources import open_split  # noqa: E402
from dynflowdrive.data.synthetic.logs import SyntheticLogs  # noqa: E402
from dynflowdrive.metrics import pdm  # noqa: E402
from dynflowdrive.model.bev_world_model import tracked_poses  # noqa: E402
from dynflowdrive.train.checkpoint import load_planner  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("world")
    parser.add_argument("pdm_head")
    parser.add_argument("data")
    parser.add_argument("labels")
    parser.add_argument("out", type=Path)
    parser.add_argument("--sample", type=int, default=None, help="val sample (default: the first where the "
                        "score head's mode is unsafe and another is safe)")
    args = parser.parse_args()
    world, config = load_planner(args.world)
    head, _ = load_planner(args.pdm_head)
    dataset = open_split(config, "val", args.data)
    labels = load_file(args.labels)["labels"].numpy()
    pdms, nc, dac = (labels[..., pdm.SCORE_KEYS.index(key)] for key in ("pdms", "nc", "dac"))
    loader = make_loader(dataset, 32, shuffle=False, workers=0)
    picks = {"score head": [], "PDM head": [], "world model": []}
    modes, status, metas = [], [], []
    with torch.no_grad():
        for batch in loader:
            out_world, out_head = world.forward_batch(batch), head.forward_batch(batch)
            picks["score head"].append(out_world.scores.argmax(1))
            picks["world model"].append(out_world.best_mode)
            picks["PDM head"].append(out_head.best_mode)
            modes.append(out_world.trajectories)
            status.append(batch.ego_status[:, :5])
            metas.extend(batch.meta)
    picks = {key: torch.cat(value).numpy() for key, value in picks.items()}
    modes, status = torch.cat(modes), torch.cat(status)
    rows = np.arange(len(pdms))
    unsafe = (nc < 1) | (dac < 1)
    k = args.sample
    if k is None:
        candidates = np.flatnonzero(unsafe[rows, picks["score head"]] & (~unsafe).any(1)
                                    & (picks["world model"] != picks["score head"]))
        k = int(candidates[0]) if len(candidates) else 0
    spec = BevSpec()
    scene = SyntheticLogs(args.data).scene(metas[k])
    logged = bev_from_scene(scene, spec)
    tracked = tracked_poses(modes[k:k + 1], status[k:k + 1], 8)[0].numpy()  # (N, 8, 3)
    with torch.no_grad():
        scene_queries = world.forward_batch(collate_one(dataset, k)).scene
        future, _ = world.bev_world.rollout(scene_queries, modes[k:k + 1])
    chosen = int(picks["world model"][k])
    predicted = future[0, chosen].numpy()  # (K, C, h, w)
    behind, ahead, right, left = spec.extent
    extent = (left, -right, -behind, ahead)  # image x: y to the left of the page is +y; image up: x forward
    figure, axes = plt.subplots(1, 2, figsize=(9, 7))
    for axis, raster, title in ((axes[0], logged[1:], "logged future (0.5-4 s)"),
                                (axes[1], predicted, f"world model's future of mode {chosen}")):
        image = 0.35 * raster[-1, 0] + 0.2 * raster[-1, 1]
        users = raster[:, 2:].max(axis=1)  # (K, h, w)
        weights = np.linspace(0.3, 1.0, len(users))[:, None, None]
        image = np.maximum(image, (users * weights).max(axis=0))
        axis.imshow(image[::-1, ::-1], extent=extent, cmap="Greys", vmin=0, vmax=1, aspect="equal")
        axis.set_title(title, fontsize=10)
        axis.set_xlabel("y (m, left)")
        axis.set_ylabel("x (m, ahead)")
    marks = {"score head": "o", "PDM head": "s", "world model": "^"}
    best = int(pdms[k].argmax())
    for n, path in enumerate(tracked):
        colour = "tab:red" if unsafe[k, n] else "tab:green"
        for axis in axes:
            axis.plot(path[:, 1], path[:, 0], color=colour, lw=1.5 if n != best else 3)
        axes[0].annotate(f"{n}: {100 * pdms[k, n]:.0f}", (path[-1, 1], path[-1, 0]), fontsize=7)
    for name, marker in marks.items():
        n = int(picks[name][k])
        axes[0].plot(tracked[n, -1, 1], tracked[n, -1, 0], marker, ms=9, mfc="none", color="tab:blue",
                     label=f"{name}: mode {n}")
    axes[0].plot([], [], color="k", lw=3, label=f"best by PDMS: mode {best}")
    axes[0].legend(loc="lower left", fontsize=7)
    figure.suptitle(f"val sample {k} ({metas[k]['scene']}, key frame {metas[k]['keyframe']}): red modes unsafe "
                    "by the simulator", fontsize=10)
    figure.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out, dpi=110)
    print(args.out, "sample", k)


def collate_one(dataset, index: int):
    from dynflowdrive.data.sample import collate

    return collate([dataset[index]])


if __name__ == "__main__":
    main()
