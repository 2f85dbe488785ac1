"""Closed-loop reference rows (``dynflowdrive closed-loop``; docs/metrics.md "Driving in the loop").

Every row drives the test split's scenes in the loop, in log and in reactive traffic: the world's expert (its
logged future tracked by the LQR), constant velocity, the ego-status MLP, and the seed runs of vanilla and of
DynFlowDrive in its recommended and its literal reading. Trained rows are paired over the suite's seeds (seed s:
the same planner initialisation and data order, ``train/module.py``), so each is compared with vanilla seed by
seed. Episodes land in ``OUT/TRAFFIC/ROW[/seedN]`` (resumable: a finished folder is read, not driven again, when
it was driven with the same options and weights of the same SHA-256);
the table goes to ``RESULTS/closed_loop.md`` and ``.json`` and a few GIFs to ``RESULTS/closed_loop/``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynflowdrive.config import Config
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.errors import MissingInputError, UserError
from dynflowdrive.evaluation.drive import (
    FORMAT,
    REPLAN_STEPS,
    DriveOptions,
    PlannerFn,
    SceneWorld,
    check_time_limit,
    drive,
)
from dynflowdrive.evaluation.evaluate import planner_function, write_metrics
from dynflowdrive.experiments.reports import seed_difference, t_interval
from dynflowdrive.io.files import atomic_write_bytes, atomic_write_text, sha256
from dynflowdrive.io.outputs import claim_folder, output_lock
from dynflowdrive.metrics import driving

TRAFFIC = ("log", "reactive")
SUMMARY = "summary.json"


@dataclass(frozen=True)
class DriveRow:
    """One row of the table: a planner and, for a trained one, the suite variant whose seed runs it drives."""

    label: str
    planner: str
    variant: str | None = None

    @property
    def key(self) -> str:
        return self.variant or self.planner


ROWS = (
    DriveRow("Expert (logged future, LQR-tracked)", "expert"),
    DriveRow("Constant velocity", "constant_velocity"),
    DriveRow("Ego-status MLP", "ego_mlp"),
    DriveRow("Vanilla", "model", "vanilla"),
    DriveRow("DynFlowDrive, recommended reading", "model", "dfd_recommended"),
    DriveRow("DynFlowDrive, paper's literal reading", "model", "dynflowdrive"),
)
BASE = "vanilla"
# GIFs of seed 0's first episodes in reactive traffic: the expert and two planners that drive differently (the
# recommended reading's planner is vanilla's to the bit at this budget, results/recommended_long/README.md)
VIDEO_ROWS = ("expert", "vanilla", "dynflowdrive")
# (summary key, column header, digits, scale): what the table shows of each run
COLUMNS = (
    ("driving_score", "DS", 1, 1.0),
    ("route_completion", "RC %", 1, 1.0),
    ("at_fault_collisions_per_km", "at-fault coll./km", 2, 1.0),
    ("off_road_episodes", "off-road ep.", 1, 1.0),
    ("red_light_infractions_per_km", "red lights/km", 2, 1.0),
    ("ttc_violation_rate", "TTC viol. %", 1, 100.0),
    ("comfort_violation_rate", "comfort viol. %", 1, 100.0),
    ("max_deviation_m", "max dev. from log (m)", 2, 1.0),
)
PAIRED = ("driving_score", "route_completion", "at_fault_collisions_per_km", "off_road_episodes")
EPISODE_DS = "driving_score_by_episode"
BETTER = {"driving_score": 1, "route_completion": 1, "at_fault_collisions_per_km": -1, "off_road_episodes": -1,
          EPISODE_DS: 1}


def write_drive(out: Path, dataset: SyntheticDataset, planner: PlannerFn, config: Config, options: DriveOptions,
                header: dict, scenes: int | None = None, expert: bool = False, videos: int = 0, label: str = "",
                progress: bool = True) -> dict:
    """Drive the split's scenes into ``out`` (claimed and locked by the caller): ``scenes/<scene>.json``,
    ``summary.json`` last (its presence marks a finished folder) and ``videos/<scene>.gif`` for the first
    ``videos`` episodes (``options.record`` must be set for them). An earlier drive's episodes there are removed
    first (:func:`remove_episodes`), so the folder describes this drive alone. Returns the summary."""
    records, episodes, summary = drive(dataset, planner, config, options, scenes, expert=expert, progress=progress)
    remove_episodes(out)
    (out / "scenes").mkdir(exist_ok=True)
    for record in records:
        write_metrics(out / "scenes" / f"{record['scene'].rsplit('/', 1)[-1]}.json", {**header, **record})
    if videos:
        from dynflowdrive.viz.drive_video import write_episode_gif
        from dynflowdrive.viz.figures import front_view

        (out / "videos").mkdir(exist_ok=True)
        for index, episode in enumerate(episodes[:videos]):
            world = SceneWorld.from_dataset(dataset, index)
            write_episode_gif(out / "videos" / f"{episode.scene.rsplit('/', 1)[-1]}.gif", world.map.drivable_area,
                              episode, front_view(world.log["extrinsics"]), label)
    write_metrics(out / SUMMARY, {**header, **summary})
    return json.loads((out / SUMMARY).read_text())


def remove_episodes(out: Path) -> list[Path]:
    """Remove the episodes an earlier drive wrote into ``out``: its summary, its per-scene records
    (``scenes/*.json`` of the episodes' kind) and its GIFs (``videos/*.gif`` of the figures' kind,
    ``io.kinds.file_kind``); every other file is kept. Returns what was removed."""
    from dynflowdrive.io.kinds import file_kind

    removed = [path for path in (out / SUMMARY, *sorted((out / "scenes").glob("*.json")))
               if path.is_file() and file_kind(path) == "episodes"]
    removed += [path for path in sorted((out / "videos").glob("*.gif")) if file_kind(path) == "figure"]
    for path in removed:
        path.unlink()
    return removed


def check_drivable(dataset, planner: str, checkpoint: Path | None) -> SyntheticDataset:
    """Refuse, in one line, a dataset without scene logs and maps or a checkpoint of another input rig."""
    if not isinstance(dataset, SyntheticDataset):
        raise UserError(f"{dataset.root}: closed-loop driving needs the synthetic world's scene logs and maps (a "
                        f"dataset of `dynflowdrive generate`), got a {type(dataset).__name__}")
    if planner == "model":
        from dynflowdrive.train.checkpoint import checkpoint_record
        from dynflowdrive.train.run_folder import check_inputs

        check_inputs(checkpoint_record(checkpoint).get("inputs"), dataset[0], checkpoint,
                     f"{dataset.root} ({dataset.split})")
    return dataset


def _seeds(row: DriveRow, seeds: int) -> list[int | None]:
    return list(range(seeds)) if row.variant else [None]


def run_folder(out: Path, traffic: str, row: DriveRow, seed: int | None) -> Path:
    """Where one row's episodes of one traffic mode (and seed) live."""
    folder = out / traffic / row.key
    return folder if seed is None else folder / f"seed{seed}"


def checkpoint_of(row: DriveRow, seed: int | None, runs: Path, ego_mlp: Path | None) -> Path | None:
    """The weights a row drives (None for a scripted planner); a missing file is reported by the caller."""
    if row.planner == "ego_mlp":
        return ego_mlp
    if row.variant is None:
        return None
    return runs / row.variant / f"seed{seed}" / "checkpoints" / "last.safetensors"


def weights_record(checkpoint: Path | None) -> dict | None:
    """The weights a row drives as its episodes record them: path and SHA-256 (None for a scripted planner; a
    missing file has the SHA-256 "missing")."""
    if checkpoint is None:
        return None
    return {"path": str(checkpoint.resolve()), "sha256": sha256(checkpoint) if checkpoint.is_file() else "missing"}


def data_record(dataset: SyntheticDataset) -> dict:
    """The data a row drives as its episodes record them: folder, split and the SHA-256 of its manifest (which
    holds the SHA-256 of every file of the dataset)."""
    return {"path": str(dataset.root), "split": dataset.split,
            "manifest_sha256": sha256(dataset.root / "manifest.json")}


def drive_row(row: DriveRow, seed: int | None, traffic: str, dataset: SyntheticDataset, config: Config,
              runs: Path, ego_mlp: Path | None, out: Path, seconds: float, scenes: int | None, videos: int,
              progress: bool) -> dict | None:
    """One row's summary, driven unless its folder is finished; None where its checkpoint does not exist.

    A finished folder is read only when it was driven with what this call asks for: the same seconds, episodes,
    data (its manifest's SHA-256) and split, and weights of the same SHA-256.
    """
    folder = run_folder(out, traffic, row, seed)
    if not (folder / SUMMARY).is_file() and not _drive_new(row, seed, traffic, dataset, config, runs, ego_mlp,
                                                            folder, seconds, scenes, videos, progress):
        return None
    summary = json.loads((folder / SUMMARY).read_text())
    count = len(dataset.scene_names) if scenes is None else min(scenes, len(dataset.scene_names))
    weights = weights_record(checkpoint_of(row, seed, runs, ego_mlp))
    expected = {"seconds": seconds, "episodes": count, "data": str(dataset.root.resolve()), "split": dataset.split,
                "manifest": data_record(dataset)["manifest_sha256"],
                "weights": None if weights is None else weights["sha256"]}
    data = summary.get("data") or {}
    found = {"seconds": summary.get("seconds"), "episodes": summary.get("episodes"),
             "data": str(Path(data.get("path", "")).resolve()), "split": data.get("split"),
             "manifest": data.get("manifest_sha256"), "weights": (summary.get("weights") or {}).get("sha256")}
    differs = [f"weights {weights['path']}" if key == "weights" else key for key in expected
               if found[key] != expected[key]]
    if differs:
        raise UserError(f"{folder / SUMMARY}: driven with {found}, this call asks for {expected} (other "
                        f"{', '.join(differs)}); choose another --out (a finished folder is read, never driven again)")
    return {**summary, "episode_scores": episode_scores(folder)}


def episode_scores(folder: Path) -> dict[str, float]:
    """Scene -> driving score of a finished folder's episodes."""
    records = (json.loads(path.read_text()) for path in sorted((folder / "scenes").glob("*.json")))
    return {record["scene"]: record["driving_score"] for record in records}


def _drive_new(row: DriveRow, seed: int | None, traffic: str, dataset: SyntheticDataset, config: Config,
               runs: Path, ego_mlp: Path | None, folder: Path, seconds: float, scenes: int | None, videos: int,
               progress: bool) -> bool:
    """Drive one row into ``folder``; False (nothing written) where its checkpoint does not exist."""
    checkpoint = checkpoint_of(row, seed, runs, ego_mlp)
    if row.planner in ("model", "ego_mlp") and (checkpoint is None or not checkpoint.is_file()):
        return False
    planner, name, source = planner_function(row.planner, checkpoint, config)
    check_drivable(dataset, row.planner, checkpoint)
    record = videos > 0 and traffic == "reactive" and row.key in VIDEO_ROWS and seed in (None, 0)
    options = DriveOptions(seconds=seconds, traffic=traffic, record=record)
    check_time_limit(dataset, options, REPLAN_STEPS * source.data.num_future if row.planner == "expert" else 0)
    claim_folder(folder, "closed-loop", False, "closed-loop episodes", writes={SUMMARY: "episodes"})
    header = {"format": FORMAT, "planner": name, "traffic": traffic, "seconds": seconds,
              "start_keyframe": options.start_keyframe, "seed": seed,
              "data": data_record(dataset), "weights": weights_record(checkpoint)}
    with output_lock(folder):
        if progress:
            print(f"{row.label}{'' if seed is None else f', seed {seed}'}: {traffic} traffic")
        write_drive(folder, dataset, planner, source, options, header, scenes, expert=row.planner == "expert",
                    videos=videos if record else 0, label=f"{row.label}, {traffic}", progress=progress)
    return True


def _stats(values: Sequence[float]) -> dict:
    array = np.asarray([np.nan if v is None else v for v in values], dtype=np.float64)
    return {"mean": float(np.nanmean(array)) if np.isfinite(array).any() else None,
            "std": float(np.nanstd(array, ddof=1)) if np.isfinite(array).sum() > 1 else None}


def paired_vs_base(summaries: dict[int, dict], base: dict[int, dict]) -> dict[str, dict]:
    """Per metric, the row minus vanilla seed by seed: the mean difference, its 95 % Student-t interval over the
    seeds both have (None with one seed) and those seeds; and ``EPISODE_DS``, the driving score's difference
    paired by seed and scene, its t interval over those pairs (tighter, but it treats the episodes of one seed's
    planner as independent)."""
    seeds = sorted(summaries.keys() & base.keys())
    out = {}
    for metric in PAIRED:
        paired = seed_difference({s: v[metric] for s, v in summaries.items()}, {s: v[metric] for s, v in base.items()})
        if paired is not None:
            out[metric] = paired
    episodes = [summaries[s]["episode_scores"][scene] - base[s]["episode_scores"][scene] for s in seeds
                if "episode_scores" in summaries[s] and "episode_scores" in base[s]
                for scene in sorted(summaries[s]["episode_scores"].keys() & base[s]["episode_scores"].keys())]
    if episodes:
        out[EPISODE_DS] = {"mean": float(np.mean(episodes)), "ci95": t_interval(episodes), "seeds": seeds,
                           "pairs": len(episodes)}
    return out


def tabulate(summaries: dict[str, dict[str, dict]], seeds: int) -> dict:
    """Per traffic mode and row: per-seed summaries' metrics, mean and std over seeds, the paired difference
    against vanilla, and the worst wall time of one 20-scene drive."""
    table: dict = {}
    for traffic in TRAFFIC:
        rows = {}
        base = {s: summaries[traffic][f"{BASE}/seed{s}"] for s in range(seeds)
                if f"{BASE}/seed{s}" in summaries[traffic]}
        for row in ROWS:
            driven = summaries[traffic]
            found = {s: driven[_name(row, s)] for s in _seeds(row, seeds) if _name(row, s) in driven}
            if not found:
                continue
            entry = {"label": row.label, "seeds": [s for s in found if s is not None],
                     "per_seed": {str(s): {k: v[k] for k, *_ in COLUMNS} for s, v in found.items()},
                     **{k: _stats([v[k] for v in found.values()]) for k, *_ in COLUMNS},
                     "episodes": sum(v["episodes"] for v in found.values()),
                     "km": sum(v["km"] for v in found.values()),
                     "at_fault_collisions": {kind: sum(v["at_fault_collisions"][kind] for v in found.values())
                                             for kind in next(iter(found.values()))["at_fault_collisions"]},
                     "wall_seconds_max": max(v["wall_seconds"] for v in found.values()),
                     "simulated_seconds_per_wall_second": _stats([v["simulated_seconds_per_wall_second"]
                                                                  for v in found.values()])["mean"]}
            if row.variant and row.variant != BASE and base:
                entry["paired_vs_vanilla"] = paired_vs_base({s: v for s, v in found.items() if s is not None}, base)
            rows[row.key] = entry
        table[traffic] = rows
    return table


def _name(row: DriveRow, seed: int | None) -> str:
    return row.key if seed is None else f"{row.key}/seed{seed}"


def _cell(stat: dict, digits: int, scale: float) -> str:
    if stat["mean"] is None:
        return "–"
    text = f"{stat['mean'] * scale:.{digits}f}"
    return text + (f" ± {stat['std'] * scale:.{digits}f}" if stat["std"] is not None else "")


def _paired_cell(paired: dict | None, digits: int) -> str:
    if not paired:
        return "–"
    interval = paired["ci95"]
    text = f"{paired['mean']:+.{digits}f}"
    return text + (f" [{interval[0]:+.{digits}f}, {interval[1]:+.{digits}f}]" if interval else "")


def markdown(table: dict, seeds: int, scenes: int, seconds: float) -> str:
    """The tables of ``tabulate`` as Markdown."""
    lines = [f"Each cell: mean ± std over seeds ({seeds} paired seeds for trained rows, one run for the others), "
             f"{scenes} test scenes × {seconds:g} s per run. Driving score and its parts: docs/metrics.md "
             "\"Driving in the loop\"; what the rows show: results/closed_loop/README.md.", ""]
    for traffic in TRAFFIC:
        rows = table.get(traffic, {})
        lines += [f"## {traffic.capitalize()} traffic", "",
                  "| Row | " + " | ".join(header for _, header, *_ in COLUMNS)
                  + f" | at-fault ({'/'.join(driving.COLLISION_KINDS)}) |",
                  "|" + "---|" * (len(COLUMNS) + 2)]
        for entry in rows.values():
            kinds = "/".join(str(n) for n in entry["at_fault_collisions"].values())
            cells = [_cell(entry[k], digits, scale) for k, _, digits, scale in COLUMNS]
            lines.append(f"| {entry['label']} | " + " | ".join(cells) + f" | {kinds} |")
        paired = [e for e in rows.values() if "paired_vs_vanilla" in e]
        if paired:
            metrics = (*PAIRED, EPISODE_DS)
            lines += ["", "Paired difference against vanilla (same seed), mean [95 % Student-t interval over seeds; "
                      "the last column over the (seed, scene) pairs of episodes]:",
                      "", "| Row | seeds | " + " | ".join(_header(m) for m in metrics) + " |",
                      "|" + "---|" * (len(metrics) + 2)]
            for entry in paired:
                diff = entry["paired_vs_vanilla"]
                seeds_used = next(iter(diff.values()))["seeds"] if diff else []
                lines.append(f"| {entry['label']} | {len(seeds_used)} | "
                             + " | ".join(_paired_cell(diff.get(m), _digits(m)) for m in metrics) + " |")
        lines.append("")
    return "\n".join(lines)


def verdict(table: dict) -> list[str]:
    """One computed line per traffic mode and compared row: for each paired metric, whether its 95 % interval
    excludes zero and in which direction, or that the row drove exactly as vanilla on every seed."""
    lines = []
    for traffic in TRAFFIC:
        for entry in table.get(traffic, {}).values():
            paired = entry.get("paired_vs_vanilla", {})
            if not paired:
                continue
            if all(d["mean"] == 0 and d["ci95"] == [0.0, 0.0] for d in paired.values()):
                lines.append(f"- {traffic} traffic, {entry['label']}: the same episodes as vanilla on every seed.")
                continue
            parts = []
            for metric, diff in paired.items():
                if not diff["ci95"]:
                    continue
                low, high = diff["ci95"]
                if low > 0 or high < 0:
                    word = "better" if (low > 0) == (BETTER[metric] > 0) else "worse"
                    parts.append(f"{_header(metric)} {word} than vanilla ({diff['mean']:+.2f}, interval excludes 0)")
                else:
                    parts.append(f"{_header(metric)} indistinguishable")
            if parts:
                lines.append(f"- {traffic} traffic, {entry['label']}: " + "; ".join(parts) + ".")
    return lines


def _header(metric: str) -> str:
    if metric == EPISODE_DS:
        return "DS by episode"
    return next(header for key, header, *_ in COLUMNS if key == metric)


def _digits(metric: str) -> int:
    return 1 if metric == EPISODE_DS else next(digits for key, _, digits, _ in COLUMNS if key == metric)


def copy_videos(out: Path, results: Path) -> list[str]:
    """Copy the recorded GIFs into ``results/closed_loop/`` as ``ROW-scene_N.gif``; their names."""
    names = []
    for gif in sorted(out.glob("reactive/*/**/videos/*.gif")):
        row = gif.parents[1].relative_to(out / "reactive").parts[0]
        if row not in VIDEO_ROWS:
            continue
        name = f"{row}-{gif.stem}.gif"
        atomic_write_bytes(results / "closed_loop" / name, gif.read_bytes())
        names.append(name)
    return names


def check_ego_mlp(ego_mlp: Path | None) -> None:
    """Refuse an ego-status MLP file that does not exist (None: its row is left out).

    Raises:
        MissingInputError: one line naming the file.
    """
    if ego_mlp is not None and not Path(ego_mlp).is_file():
        raise MissingInputError(f"--ego-mlp {ego_mlp}: no such file (the ego-status MLP's weights, written by "
                                "`dynflowdrive train-ego-mlp --data DIR --out DIR`)")


def closed_loop_suite(dataset: SyntheticDataset, config: Config, runs: Path, ego_mlp: Path | None, out: Path,
                      results: Path, seeds: int = 3, seconds: float = 20.0, scenes: int | None = None,
                      videos: int = 3, progress: bool = True) -> Path:
    """Drive every row (resumably) and write ``results/closed_loop.md`` and ``.json``; returns the Markdown's path.

    Trained rows whose checkpoint does not exist yet are left out of the table and named in it; without
    ``ego_mlp`` so is the ego-status MLP's row.

    Raises:
        MissingInputError: ``ego_mlp`` names a file that does not exist.
    """
    check_ego_mlp(ego_mlp)
    summaries: dict[str, dict[str, dict]] = {traffic: {} for traffic in TRAFFIC}
    missing = []
    for traffic in TRAFFIC:
        for row in ROWS:
            for seed in _seeds(row, seeds):
                summary = drive_row(row, seed, traffic, dataset, config, runs, ego_mlp, out, seconds, scenes,
                                    videos, progress)
                if summary is None:
                    missing.append(f"{traffic}: {_name(row, seed)}")
                else:
                    summaries[traffic][_name(row, seed)] = summary
    table = tabulate(summaries, seeds)
    count = scenes if scenes is not None else len(dataset.scene_names)
    text = "# Closed loop: driving in the embedded world\n\n" + markdown(table, seeds, count, seconds)
    lines = verdict(table)
    if lines:
        text += "\n## What the paired seeds say\n\n" + "\n".join(lines) + "\n"
    names = copy_videos(out, results) if videos else []
    if names:
        text += "\n## Episodes (reactive traffic, seed 0)\n\n" + "\n".join(
            f"![{name}](closed_loop/{name})" for name in names) + "\n"
    if missing:
        text += "\nNot yet driven (no checkpoint): " + ", ".join(missing) + "\n"
    results.mkdir(parents=True, exist_ok=True)
    atomic_write_text(results / "closed_loop.json", json.dumps({"seconds": seconds, "scenes": count, "seeds": seeds,
                                                                "rows": table, "missing": missing}, indent=1))
    path = results / "closed_loop.md"
    atomic_write_text(path, text)
    return path

