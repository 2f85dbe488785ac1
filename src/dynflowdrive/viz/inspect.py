"""`dynflowdrive inspect`: statistics of a generated dataset and a contact sheet of one sample."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynflowdrive.config import DataConfig
from dynflowdrive.data.sample import COMMAND_NAMES, Sample
from dynflowdrive.data.store import read_manifest
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.errors import DatasetError, UserError
from dynflowdrive.io.outputs import check_file_output

SPEED_BINS = (0.0, 0.5, 3.0, 6.0, 9.0, 12.0, 20.0)


def split_statistics(dataset: SyntheticDataset) -> dict:
    """Counts, command and speed histograms and agents per frame, computed from the logs."""
    commands = np.zeros(3, np.int64)
    speeds, agents = [], []
    for scene_index in range(len(dataset.scene_names)):
        log = dataset.scene(scene_index).log
        steps = log["keyframe_steps"]
        for k in range(len(steps)):
            commands[dataset.compose(scene_index, k).command] += 1
        speeds.append(log["ego"][steps, 3])
        agents.append(log["present"][steps].sum(axis=1))
    speeds, agents = np.concatenate(speeds), np.concatenate(agents)
    hist, _ = np.histogram(speeds, bins=SPEED_BINS)
    return {
        "samples": len(dataset),
        "scenes": len(dataset.scene_names),
        "commands": {COMMAND_NAMES[i]: int(commands[i]) for i in range(3)},
        "speed_histogram": {f"{lo:g}-{hi:g} m/s": int(n) for lo, hi, n in zip(SPEED_BINS[:-1], SPEED_BINS[1:],
                                                                             hist, strict=True)},
        "agents_per_frame": {"mean": float(agents.mean()), "min": int(agents.min()), "max": int(agents.max())},
    }


def format_statistics(split: str, stats: dict) -> str:
    """Readable text of ``split_statistics``."""
    total = max(stats["samples"], 1)
    lines = [f"[{split}] {stats['scenes']} scenes, {stats['samples']} key frames"]
    lines.append("  commands: " + ", ".join(f"{k} {v} ({100 * v / total:.0f}%)"
                                             for k, v in stats["commands"].items()))
    lines.append("  ego speed: " + ", ".join(f"{k}: {v}" for k, v in stats["speed_histogram"].items()))
    a = stats["agents_per_frame"]
    lines.append(f"  road users per key frame: mean {a['mean']:.1f}, min {a['min']}, max {a['max']}")
    return "\n".join(lines)


def contact_sheet(sample: Sample, camera_names: tuple[str, ...], path: Path, cell_size: float = 1.0) -> None:
    """PNG of the sample's camera views beside a BEV plot (drivable area, road users, route, ego future).

    Args:
        sample: the sample to show.
        camera_names: names of its views, in order.
        path: the PNG to write (atomically).
        cell_size: metres per cell of the sample's drivable-area raster.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dynflowdrive.geometry.cameras import tile_views
    from dynflowdrive.viz import plotting

    fig = plt.figure(figsize=(15, 5.6))
    ax_cam = fig.add_axes([0.01, 0.05, 0.62, 0.9])
    ax_cam.imshow(tile_views(sample.images, camera_names))
    ax_cam.set_title(f"{sample.meta.get('token', '')}: cameras at t", fontsize=10)
    ax_cam.axis("off")
    ax = fig.add_axes([0.66, 0.08, 0.32, 0.84])
    half = plotting.draw_drivable(ax, sample.drivable_area, cell_size)
    plotting.draw_boxes(ax, sample.agent_boxes, sample.agent_types, sample.agent_mask)
    plotting.draw_path(ax, sample.route, "--", color="tab:green", lw=1.5, label="route", zorder=3)
    gt = sample.gt_trajectory[sample.gt_trajectory_mask]
    plotting.draw_path(ax, np.r_[np.zeros((1, 2)), gt[:, :2]], "o-", color="tab:orange", ms=3,
                       label="ego future (GT)", zorder=5)
    plotting.draw_ego(ax)
    ax.legend(handles=plotting.agent_handles() + ax.get_lines(), loc="lower left", fontsize=7)
    plotting.set_bev_axes(ax, half)
    command = ("right", "left", "straight")[sample.command]
    ax.set_title(f"BEV, command: {command}, speed {sample.ego_status[0]:.1f} m/s", fontsize=10)
    plotting.save_png(fig, path, dpi=110)
    plt.close(fig)


def inspect_dataset(root: str | Path, png: str | Path | None = None, sample_index: int | None = None,
                    data: DataConfig | None = None, overwrite: bool = False) -> tuple[str, dict]:
    """Statistics of every split as text and data; writes the contact sheet PNG (default DIR/inspect.png).

    Raises:
        UserError: ``sample_index`` is out of range, or ``png`` is a file of another kind than a figure, or
            one dynflowdrive did not write (unless ``overwrite``); checked before any statistics.
    """
    root = Path(root)
    manifest = read_manifest(root)
    png = Path(png) if png is not None else root / "inspect.png"
    check_file_output(png, "figure", overwrite, "--png")
    data = data or DataConfig()
    texts, stats = [], {}
    for split in manifest["splits"]:
        dataset = SyntheticDataset(root, split, data)
        if len(dataset) == 0:
            continue
        stats[split] = split_statistics(dataset)
        texts.append(format_statistics(split, stats[split]))
    if not stats:
        raise DatasetError(f"{root}: no split holds any samples")
    split = "train" if stats.get("train") else next(iter(stats))
    train = SyntheticDataset(root, split, data)
    index = sample_index if sample_index is not None else min(len(train) - 1, 12)
    if not 0 <= index < len(train):
        raise UserError(f"--sample must be in [0, {len(train) - 1}] (the {split} split of {root} holds "
                        f"{len(train)} samples), got {index}")
    names = tuple(str(n) for n in train.scene(train.index[index][0]).log["camera_names"])
    contact_sheet(train[index], names, png, data.drivable_resolution)
    size = sum(r["bytes"] for r in manifest["files"].values())
    samples = sum(s["keyframes"] for s in manifest["splits"].values())
    texts.append(f"disk: {size / 2**20:.1f} MiB, {size / 2**20 / max(samples, 1) * 1000:.1f} MiB per 1,000 samples")
    texts.append(f"contact sheet: {png}")
    return "\n".join(texts), stats
