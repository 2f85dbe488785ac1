"""`dynflowdrive visualize`: pictures of a trained planner on samples of a dataset split.

Per sample, files ``NNN_TOKEN_KIND.png`` in the output folder:

- ``bev``: lanes, drivable area, road users with faded boxes at their future steps (ghosts), the GT, every
  candidate mode of the command coloured by its softmax score (colour bar), the chosen mode highlighted;
- ``camera``: the front camera (the view whose optical axis points most along ego x) with the chosen
  trajectory and the GT on the ground z = 0 projected through the sample's intrinsics and camera-to-ego
  extrinsics; points behind the camera are dropped;
- ``flow``, for checkpoints with ``world_model.kind: flow``: stability S_n against L2 per mode, and the latent
  rollout z_0..z_K of a few modes projected onto the first two principal axes of all modes' rollouts.

Over all samples ``flow_stability_vs_l2.png``, and ``index.md`` lists every image. The flow figures need the
training-time world model, which the planner checkpoint does not hold: training writes it beside the
checkpoint as ``NAME.world.safetensors`` (``train/checkpoint.py``); without it they are skipped with a note.

Dimensions: M modes, T waypoints, K flow steps, Ns latent tokens, D width. Ego frame at t (x forward,
y left, z up), metres; camera frame x right, y down, z forward; pixels (column, row), continuous.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from dynflowdrive.config import Config
from dynflowdrive.data.sample import COMMAND_NAMES, Sample, collate
from dynflowdrive.errors import UserError
from dynflowdrive.evaluation.flow_world import FlowModes, check_world_files, load_flow_world
from dynflowdrive.geometry import planar as geo
from dynflowdrive.geometry.cameras import NEAR_PLANE, CameraRig, project_points
from dynflowdrive.io.files import atomic_write_text, read_json
from dynflowdrive.model.planner import Planner
from dynflowdrive.viz import plotting

GT_COLOUR = "#ff7f0e"  # tab:orange
CHOSEN_COLOUR = "#e6007e"  # magenta: apart from the viridis modes and the road-user colours
SHOWN_PATHS = 4  # modes whose latent rollout the flow figure draws
PICTURES_LEGACY = ("index.md",)  # marks a pictures folder written before output markers
PICTURES_FILES = {"index.md": "report"}  # the fixed names it writes (relative path -> kind); its PNGs carry theirs


# --- geometry -------------------------------------------------------------------------------------------

def front_view(extrinsics: np.ndarray) -> int:
    """Index of the camera whose optical axis (camera z) points most along ego x.

    Args:
        extrinsics: (V, 4, 4) camera-to-ego transforms.
    """
    if extrinsics.ndim != 3 or extrinsics.shape[1:] != (4, 4):
        raise ValueError(f"extrinsics must be (V, 4, 4), got {tuple(extrinsics.shape)}")
    return int(np.argmax(extrinsics[:, 0, 2]))


def project_to_image(points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray, height: int,
                     width: int) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame points in one camera's pixels.

    Args:
        points: (N, 3) ego frame, metres.
        intrinsics: (3, 3) pinhole matrix in pixels.
        extrinsics: (4, 4) camera-to-ego.
        height: H pixels.
        width: W pixels.
    Returns:
        uv: (N, 2) continuous pixel coordinates (column, row), NaN behind the camera.
        in_front: (N,) depth > NEAR_PLANE; points outside the image are kept (the axes clip them).
    """
    rig = CameraRig(("view",), np.asarray(intrinsics, np.float32)[None], np.asarray(extrinsics, np.float32)[None],
                    height, width)
    uv, depth, _ = project_points(rig, points)  # (1, N, 2), (1, N)
    return uv[0], depth[0] > NEAR_PLANE


def ground_polyline(xy: np.ndarray, spacing: float = 0.25) -> np.ndarray:
    """Points every ``spacing`` metres on the ground z = 0 from the ego origin through waypoints (T, 2); (n, 3).

    Dense points let a line that starts behind the camera be clipped at the near plane by dropping points.
    """
    knots = np.concatenate([np.zeros((1, 2)), np.asarray(xy, np.float64)])  # (T+1, 2)
    s = geo.arc_length(knots)
    dense = np.arange(0.0, s[-1] + 1e-9, spacing) if s[-1] > 0 else np.zeros(1)
    dense = np.union1d(dense, s)
    return np.stack([np.interp(dense, s, knots[:, 0]), np.interp(dense, s, knots[:, 1]), np.zeros_like(dense)], 1)


def visible_runs(uv: np.ndarray, keep: np.ndarray) -> list[np.ndarray]:
    """Contiguous runs of at least two kept points of a projected polyline (N, 2), each (n, 2)."""
    runs, start = [], None
    for i, ok in enumerate(list(keep) + [False]):
        if ok and start is None:
            start = i
        elif not ok and start is not None:
            if i - start >= 2:
                runs.append(uv[start:i])
            start = None
    return runs


# --- flow diagnostics (pure) ----------------------------------------------------------------------------


def pca_2d(points: Tensor) -> tuple[Tensor, Tensor]:
    """Points projected onto their first two principal axes (centred, exact SVD).

    Args:
        points: (P, F).
    Returns:
        coordinates: (P, 2) float64 (zeros where there is no second axis).
        explained: (2,) fraction of the variance along each axis.
    """
    if points.ndim != 2:
        raise ValueError(f"points must be (P, F), got {tuple(points.shape)}")
    centred = points.double() - points.double().mean(dim=0)
    _, singular, vh = torch.linalg.svd(centred, full_matrices=False)
    axes = min(2, vh.shape[0])
    coordinates = torch.zeros(len(points), 2, dtype=torch.float64)
    coordinates[:, :axes] = centred @ vh[:axes].T
    explained = torch.zeros(2, dtype=torch.float64)
    explained[:axes] = singular[:axes] ** 2 / (singular**2).sum().clamp(min=1e-30)
    return coordinates, explained


# --- figures --------------------------------------------------------------------------------------------

def _figure(width: float, height: float, layout: str | None = "constrained"):
    from matplotlib.figure import Figure  # no pyplot: no backend state, no display; PNGs render with Agg

    return Figure(figsize=(width, height), layout=layout)


def _softmax(scores: np.ndarray) -> np.ndarray:
    exp = np.exp(scores - scores.max())
    return exp / exp.sum()


def bev_figure(sample: Sample, trajectories: np.ndarray, probabilities: np.ndarray, chosen: int, cell_size: float,
               lanes: list[np.ndarray], label: str, path: Path, refined: np.ndarray | None = None) -> Path:
    """The BEV picture of one sample and its command's modes (trajectories (M, T, 3), probabilities (M,)); with
    ``model.refine`` also the plan, the chosen mode refined (``refined`` (T, 3))."""
    from matplotlib import colormaps, patheffects
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    fig = _figure(7.2, 6.4)
    ax = fig.add_subplot()
    half = plotting.draw_drivable(ax, sample.drivable_area, cell_size)
    for lane in lanes:
        plotting.draw_path(ax, lane, ":", color="white", lw=0.8, zorder=1)
    mask, steps = sample.agent_mask, len(sample.gt_trajectory)
    for t in range(steps):  # ghosts, fading with time
        plotting.draw_boxes(ax, sample.agent_boxes_future[t], sample.agent_types, mask & sample.agent_future_mask[t],
                            alpha=0.05 + 0.3 * (1 - (t + 1) / (steps + 1)), zorder=1.5)
    plotting.draw_boxes(ax, sample.agent_boxes, sample.agent_types, mask)
    plotting.draw_path(ax, sample.route, "--", color="tab:green", lw=1.2, label="route", zorder=3)
    norm, cmap = Normalize(0.0, float(probabilities.max())), colormaps["viridis"]
    origin = np.zeros((1, 2))
    for m in np.argsort(probabilities):  # the likeliest on top
        plotting.draw_path(ax, np.r_[origin, trajectories[m, :, :2]], "-", color=cmap(norm(probabilities[m])),
                           lw=1.4, zorder=5)
    gt = sample.gt_trajectory[sample.gt_trajectory_mask]
    plotting.draw_path(ax, np.r_[origin, gt[:, :2]], "o-", color=GT_COLOUR, ms=3, lw=1.8, label="GT", zorder=6)
    line = plotting.draw_path(ax, np.r_[origin, trajectories[chosen, :, :2]], "-", color=CHOSEN_COLOUR, lw=2.6,
                              label=f"chosen (mode {chosen}, p={probabilities[chosen]:.2f})", zorder=7)
    line.set_path_effects([patheffects.withStroke(linewidth=4.2, foreground="white")])
    plan = trajectories[chosen] if refined is None else refined
    if refined is not None:
        plotting.draw_path(ax, np.r_[origin, refined[:, :2]], "--", color=CHOSEN_COLOUR, lw=1.8,
                           label="plan (the chosen mode refined)", zorder=8)
    plotting.draw_ego(ax)
    reach = np.abs(np.r_[trajectories[..., :2].reshape(-1, 2), gt[:, :2]]).max(initial=0.0) + 3.0
    plotting.set_bev_axes(ax, max(half, float(reach)))
    labelled = [line for line in ax.get_lines() if not line.get_label().startswith("_")]  # route, GT, chosen, plan
    ax.legend(handles=plotting.agent_handles() + labelled, loc="lower left", fontsize=7)
    colour_bar = fig.colorbar(ScalarMappable(norm, cmap), ax=ax, shrink=0.9)
    colour_bar.set_label("score (softmax over the command's modes)")
    l2 = float(np.linalg.norm(plan[sample.gt_trajectory_mask, :2] - gt[:, :2], axis=1).mean() if len(gt) else 0.0)
    ax.set_title(f"{label}  command {COMMAND_NAMES[sample.command]}, "
                 f"{sample.ego_status[0]:.1f} m/s, L2 of the {'chosen mode' if refined is None else 'plan'} "
                 f"{l2:.2f} m", fontsize=9)
    return plotting.save_png(fig, path)


def camera_figure(sample: Sample, chosen: np.ndarray, label: str, path: Path) -> Path:
    """The front camera with the plan (T, 3; the chosen mode, refined with ``model.refine``) and the GT on the
    ground projected into it."""
    view = front_view(sample.extrinsics)
    image = sample.images[view].transpose(1, 2, 0)  # (H, W, 3)
    height, width = image.shape[:2]
    fig = _figure(7.0, 7.0 * height / width + 0.5)
    ax = fig.add_subplot()
    ax.imshow(image, extent=(0, width, height, 0), interpolation="nearest")  # pixel i covers [i, i + 1)
    gt = sample.gt_trajectory[sample.gt_trajectory_mask]
    for xy, colour, label in ((gt[:, :2], GT_COLOUR, "GT"), (chosen[:, :2], CHOSEN_COLOUR, "chosen")):
        for k, run in enumerate(visible_runs(*project_to_image(ground_polyline(xy), sample.intrinsics[view],
                                                                sample.extrinsics[view], height, width))):
            ax.plot(run[:, 0], run[:, 1], "-", color=colour, lw=2.2, label=None if k else label)
        waypoints = np.c_[xy, np.zeros(len(xy))]
        uv, ok = project_to_image(waypoints, sample.intrinsics[view], sample.extrinsics[view], height, width)
        ax.plot(uv[ok, 0], uv[ok, 1], "o", color=colour, ms=4)
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.axis("off")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"{label}: camera {view} (front), trajectories on the ground z = 0",
                 fontsize=9)
    return plotting.save_png(fig, path)


def _path_modes(probabilities: np.ndarray, chosen: int, winner: int, closest: int) -> list[int]:
    """The chosen mode, n*, the L2-closest one, then the likeliest others: SHOWN_PATHS distinct modes."""
    order = [chosen, winner, closest] + [int(m) for m in np.argsort(-probabilities)]
    return list(dict.fromkeys(order))[:SHOWN_PATHS]


def flow_figure(modes: FlowModes, probabilities: np.ndarray, chosen: int, title: str, path: Path) -> Path:
    """Stability against L2 per mode, and the latent rollouts of a few modes in their first two principal axes."""
    fig = _figure(11.0, 4.6)
    ax, ax_path = fig.subplots(1, 2)
    points = ax.scatter(modes.l2, modes.stability, c=probabilities, cmap="viridis", vmin=0.0, s=40, zorder=3)
    fig.colorbar(points, ax=ax, label="score (softmax)")
    ax.scatter(modes.l2[chosen], modes.stability[chosen], s=160, facecolors="none", edgecolors=CHOSEN_COLOUR, lw=2,
               label="chosen (argmax score)", zorder=4)
    ax.scatter(modes.l2[modes.winner], modes.stability[modes.winner], s=90, marker="x", color="black",
               label="n* (training criterion)", zorder=5)
    for m, (x, y) in enumerate(zip(modes.l2, modes.stability, strict=True)):
        ax.annotate(str(m), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xlabel("L2 to the GT, m")
    ax.set_ylabel("stability S (mean turn of the velocity), rad")
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.legend(fontsize=7)
    shown = _path_modes(probabilities, chosen, modes.winner, int(np.argmin(modes.l2)))
    count, steps = modes.path.shape[:2]
    flat = modes.path.reshape(count * steps, -1)
    if modes.target is not None:
        flat = np.concatenate([flat, modes.target[None]])
    coordinates, explained = pca_2d(torch.from_numpy(flat))
    coordinates = coordinates.numpy()
    for m in shown:
        xy = coordinates[m * steps:(m + 1) * steps]
        colour = CHOSEN_COLOUR if m == chosen else None
        ax_path.plot(xy[:, 0], xy[:, 1], "o-", ms=3, color=colour, label=f"mode {m} (S={modes.stability[m]:.2f})")
    if modes.target is not None:
        ax_path.plot(*coordinates[-1], "*", color="gold", mec="black", ms=13, label="z_w(t+delta)", zorder=6)
    ax_path.plot(*coordinates[shown[0] * steps], "s", mfc="none", mec="black", mew=1.5, ms=10, label="z_0",
                 zorder=7)
    ax_path.set_xlabel(f"PC 1 ({100 * explained[0]:.0f}% of the variance)")
    ax_path.set_ylabel(f"PC 2 ({100 * explained[1]:.0f}%)")
    ax_path.legend(fontsize=7)
    ax_path.set_title(f"latent rollout, K={steps - 1} steps", fontsize=9)
    ax.set_title(title, fontsize=9)
    return plotting.save_png(fig, path)


def flow_summary_figure(stability: np.ndarray, l2: np.ndarray, chosen: np.ndarray, path: Path) -> Path:
    """Stability against L2 over every mode of every sample ((S, M) each; chosen (S,) mode indices)."""
    fig = _figure(6.4, 4.8)
    ax = fig.add_subplot()
    ax.scatter(l2.ravel(), stability.ravel(), s=12, alpha=0.5, label="every mode")
    rows = np.arange(len(chosen))
    ax.scatter(l2[rows, chosen], stability[rows, chosen], s=30, color=CHOSEN_COLOUR, label="chosen")
    correlation = np.corrcoef(l2.ravel(), stability.ravel())[0, 1] if l2.size > 1 else float("nan")
    ax.set_title(f"stability vs L2, {len(chosen)} samples x {l2.shape[1]} modes (Pearson r = {correlation:.2f})",
                 fontsize=9)
    ax.set_xlabel("L2 to the GT, m")
    ax.set_ylabel("stability S, rad")
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.legend(fontsize=8)
    return plotting.save_png(fig, path)


# --- the command ----------------------------------------------------------------------------------------

def sample_indices(length: int, count: int) -> list[int]:
    """``count`` indices spread evenly over a split of ``length`` samples (all of them when it has fewer)."""
    if length <= 0 or count <= 0:
        return []
    return sorted({int(i) for i in np.linspace(0, length - 1, min(count, length)).round()})


def scene_lanes(dataset: Dataset, index: int) -> list[np.ndarray]:
    """Lane centrelines (n, 2) of a synthetic sample's map in its ego frame; [] for sources without maps."""
    from dynflowdrive.data.synthetic.dataset import SyntheticDataset

    if not isinstance(dataset, SyntheticDataset):
        return []
    scene_index, k = dataset.index[index]
    log = dataset.scene(scene_index).log
    pose = log["ego"][int(log["keyframe_steps"][k]), :3]
    road_map = read_json(dataset.root / dataset.scene_names[scene_index] / "map.json")
    return [geo.to_frame(np.asarray(lane["centreline"], np.float64), pose) for lane in road_map["lanes"]]


@dataclass
class Pictures:
    """What :func:`visualize` wrote: every PNG, the index and the notes printed about skipped parts."""

    images: list[Path] = field(default_factory=list)
    index: Path | None = None
    notes: list[str] = field(default_factory=list)
    health: dict | None = None  # world_health of the pictured samples, with a flow world model


def _name(rank: int, sample: Sample, index: int) -> str:
    token = str(sample.meta.get("token", f"sample{index:05d}"))
    return f"{rank:03d}_{re.sub(r'[^A-Za-z0-9_.-]', '_', token)}"


def visualize(planner: Planner, config: Config, dataset: Dataset, out: str | Path, samples: int = 8,
              checkpoint: str | Path | None = None, progress: bool = True) -> Pictures:
    """Write the pictures of ``samples`` samples spread over ``dataset`` and ``out/index.md``.

    Args:
        planner: the trained planner (CPU, eval mode).
        config: its run's config (``data.drivable_resolution``, the world model and selection sections).
        dataset: canonical samples composed with ``config.data``.
        out: output folder (created).
        samples: how many samples.
        checkpoint: the checkpoint the planner came from; its ``NAME.world.safetensors`` enables the flow figures.
        progress: show a tqdm bar over samples.
    """
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result = Pictures()
    flow, note = load_flow_world(checkpoint, config) if checkpoint is not None else (None, "no flow diagnostics: "
                                                                                         "no checkpoint given")
    if note is not None:
        result.notes.append(note)
    from dynflowdrive.evaluation.world_health import HealthAccumulator, measure_batch

    rows, summary = [], {"stability": [], "l2": [], "chosen": []}
    health = HealthAccumulator(config.data.drivable_resolution)
    times = torch.arange(1, config.data.num_future + 1, dtype=torch.float32) / config.world.keyframe_hz
    for rank, index in enumerate(tqdm(sample_indices(len(dataset), samples), desc="visualize", unit="sample",
                                      disable=not progress)):
        sample = dataset[index]
        batch = collate([sample])
        with torch.inference_mode():
            output = planner.forward_batch(batch)
        trajectories, scores = output.trajectories[0].numpy(), output.scores[0].float().numpy()
        probabilities, chosen = _softmax(scores), int(output.best_mode[0])
        name = _name(rank, sample, index)
        label = str(sample.meta.get("token", f"sample {index}"))
        refined = None if output.refined is None else output.refined[0].numpy()
        images = [bev_figure(sample, trajectories, probabilities, chosen, config.data.drivable_resolution,
                             scene_lanes(dataset, index), label, out / f"{name}_bev.png", refined),
                  camera_figure(sample, output.best_trajectory[0].numpy(), label, out / f"{name}_camera.png")]
        if flow is not None:
            modes = flow.modes(batch, output, planner)
            measure_batch(flow, planner, batch, health, times, output)
            title = f"{label}: per mode (n* = {modes.winner}, chosen = {chosen})"
            images.append(flow_figure(modes, probabilities, chosen, title, out / f"{name}_flow.png"))
            for key, value in (("stability", modes.stability), ("l2", modes.l2), ("chosen", chosen)):
                summary[key].append(value)
        result.images += images
        rows.append((name, COMMAND_NAMES[sample.command], images))
    if flow is not None:
        result.health = health.compute()
    if summary["chosen"]:
        result.images.append(flow_summary_figure(np.stack(summary["stability"]), np.stack(summary["l2"]),
                                                 np.array(summary["chosen"]), out / "flow_stability_vs_l2.png"))
    result.index = _write_index(out, rows, result, checkpoint)
    return result


def _write_index(out: Path, rows: list, result: Pictures, checkpoint: str | Path | None) -> Path:
    from dynflowdrive.evaluation.world_health import format_world_health

    lines = ["# dynflowdrive visualize", "", f"checkpoint: `{checkpoint}`", ""]
    lines += [f"> {note}" for note in result.notes] + ([""] if result.notes else [])
    for name, command, images in rows:
        lines += [f"## {name} (command {command})", ""] + [f"![{p.stem}]({p.name})" for p in images] + [""]
    if (out / "flow_stability_vs_l2.png") in result.images:
        lines += ["## all samples", "", "![flow_stability_vs_l2](flow_stability_vs_l2.png)", ""]
    if result.health is not None:
        lines += [format_world_health(result.health), ""]
    lines += ["## files", ""] + [f"- [{p.name}]({p.name})" for p in result.images]
    path = out / "index.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def visualize_checkpoint(checkpoint: str | Path, data: str | Path, out: str | Path, samples: int = 8,
                         split: str = "val", progress: bool = True, overwrite: bool = False) -> Pictures:
    """:func:`visualize` of a checkpoint on a split of a synthetic dataset (the library side of the command).

    ``out`` must be new, empty or a folder of pictures this package wrote (``overwrite``: any folder; nothing
    there is deleted); it is claimed only once the checkpoint and the data have been checked.
    """
    from dynflowdrive.data.sources import open_split
    from dynflowdrive.io.outputs import check_folder_output, claim_folder, is_own_output
    from dynflowdrive.train.checkpoint import checkpoint_record, load_planner
    from dynflowdrive.train.run_folder import check_inputs

    if samples < 1:
        raise UserError(f"--samples must be >= 1, got {samples}")
    check_folder_output(out, partial(is_own_output, legacy=PICTURES_LEGACY), overwrite, "pictures",
                        writes=PICTURES_FILES)  # before any work
    planner, config = load_planner(checkpoint)
    dataset = open_split(config, split, data)
    if len(dataset) == 0:
        raise UserError(f"{data}: split {split!r} has no samples")
    check_inputs(checkpoint_record(checkpoint).get("inputs"), dataset[0], Path(checkpoint), f"{data} ({split})")
    check_world_files(checkpoint)  # the world weights and the VAE the flow figures read, before --out is made
    claim_folder(out, "visualize", overwrite, "pictures", legacy=PICTURES_LEGACY, writes=PICTURES_FILES)
    return visualize(planner, config, dataset, out, samples, checkpoint=checkpoint, progress=progress)
