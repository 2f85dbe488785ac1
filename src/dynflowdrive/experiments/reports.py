"""A suite's tables: means and stds over seeds, paired differences against vanilla, bar charts, the verdict."""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path
from typing import Any

import numpy as np

from dynflowdrive.experiments.suites import HEALTH_SAMPLES, HEALTH_SUITES, RETUNE_GRID, RETUNED, Table
from dynflowdrive.io.files import atomic_write_text
from dynflowdrive.io.outputs import record_files


def _stats(values: list[float]) -> tuple[float, float]:
    array = np.asarray(values, dtype=np.float64)
    return float(array.mean()), float(array.std(ddof=1)) if len(array) > 1 else 0.0


def retuned_runs(results: dict[str, list[dict]]) -> tuple[str, list[dict]]:
    """The vanilla learning rate with the lowest mean val L2 over the seeds every candidate has, and its runs."""
    grid = [k for k in RETUNE_GRID if results.get(k)]
    common = set.intersection(*({r["seed"] for r in results[k]} for k in grid))  # compare like with like

    def val_l2(key: str) -> float:
        return _stats([r["val"]["l2_avg"] for r in results[key] if r["seed"] in common])[0]

    best = min(grid, key=val_l2)
    return best, results[best]


TEST_METRICS = ("l2_avg", "collision_avg", "pdms")


def t_interval(differences: list[float]) -> list[float] | None:
    """The 95 % Student-t interval of the mean of ``differences`` (n - 1 degrees of freedom); None below 2."""
    from scipy import stats

    if len(differences) < 2:
        return None
    array = np.asarray(differences, dtype=np.float64)
    half = float(stats.t.ppf(0.975, len(array) - 1) * array.std(ddof=1) / math.sqrt(len(array)))
    return [float(array.mean()) - half, float(array.mean()) + half]


def seed_difference(ours: dict[int, float | None], theirs: dict[int, float | None]) -> dict | None:
    """A value minus the base's (vanilla's) seed by seed, over the seeds where both have one: the mean
    difference, its 95 % t interval (None with one seed) and those seeds (paired seeds, train/module.py);
    None where no seed pairs."""
    seeds = sorted(s for s in ours.keys() & theirs.keys() if ours[s] is not None and theirs[s] is not None)
    if not seeds:
        return None
    differences = [ours[s] - theirs[s] for s in seeds]
    return {"mean": float(np.mean(differences)), "ci95": t_interval(differences), "seeds": seeds}


def paired_difference(runs: list[dict], base: list[dict]) -> dict[str, dict]:
    """Per test metric, :func:`seed_difference` of the variant's runs against the base's."""
    out = {}
    for metric in TEST_METRICS:
        paired = seed_difference({r["seed"]: r["test"].get(metric) for r in runs},
                                 {r["seed"]: r["test"].get(metric) for r in base})
        if paired is not None:
            out[f"test_{metric}"] = paired
    return out


def summarise(tables: tuple[Table, ...], results: dict[str, list[dict]]) -> dict[str, list[dict]]:
    """Per table, per row: mean and std over seeds (the first ``max_seeds`` of them) of the test (and val)
    metrics, each seed's test metrics (``per_seed``) and the paired difference to vanilla
    (``paired_vs_vanilla``, when the suite has vanilla)."""
    out: dict[str, list[dict]] = {}
    base = results.get("vanilla", [])
    for table in tables:
        rows = []
        for label, key in table.rows:
            if key == RETUNED and not base:
                continue
            source, runs = (retuned_runs(results) if key == RETUNED else (key, results.get(key, [])))
            if table.max_seeds is not None:  # a run shared with a table of more seeds: this one reads its own
                runs = [r for r in runs if r["seed"] < table.max_seeds]
            if not runs:
                continue
            row = {"label": label, "key": key, "source": source, "seeds": len(runs),
                   "paper": table.paper.get(key)}
            for split in ("val", "test"):
                for metric in TEST_METRICS:
                    values = [r[split][metric] for r in runs if metric in r[split]]
                    if values:
                        row[f"{split}_{metric}"] = _stats(values)
            scored = [r["test"]["pdm_subscores"] for r in runs if "pdm_subscores" in r["test"]]
            if scored and len(scored) == len(runs):
                row["test_pdm_subscores"] = {key: _stats([sub[key] for sub in scored]) for key in scored[0]}
            tested = [f"test_{m}" for m in TEST_METRICS if f"test_{m}" in row]
            row["per_seed"] = [{"seed": r["seed"], **{f"test_{m}": r["test"][m] for m in TEST_METRICS
                                                      if m in r["test"]},
                                **({"test_pdm_subscores": r["test"]["pdm_subscores"]}
                                   if "pdm_subscores" in r["test"] else {})} for r in runs]
            row["mean"] = {name: row[name][0] for name in tested}
            row["std"] = {name: row[name][1] for name in tested}
            if base and source != "vanilla":
                row["paired_vs_vanilla"] = paired_difference(runs, base)
            rows.append(row)
        out[table.name] = rows
    return out


def _paired_cell(row: dict, metric: str, digits: int) -> str:
    """The paired difference to vanilla: mean [95 % interval] (seeds); — for vanilla itself or without one."""
    paired = row.get("paired_vs_vanilla", {}).get(metric)
    if paired is None:
        return "—"
    interval = paired["ci95"]
    spread = "" if interval is None else f" [{interval[0]:+.{digits}f}, {interval[1]:+.{digits}f}]"
    return f"{paired['mean']:+.{digits}f}{spread} ({len(paired['seeds'])})"


def _cell(stat: tuple[float, float] | None, digits: int) -> str:
    return "—" if stat is None else f"{stat[0]:.{digits}f} ± {stat[1]:.{digits}f}"


def _subscore_lines(rows: list[dict]) -> list[str]:
    """The test PDMS sub-scores (mean ± std over seeds) of the rows that have them, as a table; [] if none."""
    from dynflowdrive.metrics.closed_loop import SCORE_NAMES

    scored = [row for row in rows if "test_pdm_subscores" in row]
    if not scored:
        return []
    keys = [key for key in SCORE_NAMES if key != "pdms" and key in scored[0]["test_pdm_subscores"]]
    lines = ["Test PDMS sub-scores:", "", "| variant | PDMS | " + " | ".join(SCORE_NAMES[k] for k in keys) + " |",
             "|---|---|" + "---|" * len(keys)]
    for row in scored:
        cells = [_cell(row["test_pdm_subscores"].get(key), 1) for key in keys]
        lines.append(f"| {row['label']} | {_cell(row.get('test_pdms'), 1)} | " + " | ".join(cells) + " |")
    return lines + [""]


def markdown_tables(tables: tuple[Table, ...], summary: dict[str, list[dict]]) -> str:
    """The suite's tables: test L2 / CR / PDMS mean ± std, val L2, and the paper's nuScenes row."""
    lines = []
    for table in tables:
        lines += [f"### {table.title}", "",
                  "| variant | test L2 avg (m) | test CR avg (%) | test PDMS | val L2 avg (m) | seeds | "
                  "test L2 − vanilla, paired (m) | test CR − vanilla, paired (%) | test PDMS − vanilla, paired | "
                  "paper, nuScenes: L2 / CR |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for row in summary.get(table.name, []):
            paper = "—" if row["paper"] is None else f"{row['paper'][0]:.2f} / {row['paper'][1]:.2f}"
            label = row["label"] + (f" ({row['source']})" if row["key"] == RETUNED else "")
            lines.append(f"| {label} | {_cell(row.get('test_l2_avg'), 3)} | {_cell(row.get('test_collision_avg'), 2)}"
                         f" | {_cell(row.get('test_pdms'), 1)} | {_cell(row.get('val_l2_avg'), 3)} | {row['seeds']} "
                         f"| {_paired_cell(row, 'test_l2_avg', 3)} | {_paired_cell(row, 'test_collision_avg', 2)} "
                         f"| {_paired_cell(row, 'test_pdms', 1)} | {paper} |")
        lines.append("")
        lines += _subscore_lines(summary.get(table.name, []))
    lines.append("Paired columns: the variant minus vanilla seed by seed (the same seed gives both the same planner "
                 "initialisation, data order and augmentation), mean [95 % Student-t interval over seeds] (seeds); "
                 "an interval that holds 0 is no effect at this seed count.")
    lines.append("")
    lines.append("The paper's columns are real nuScenes (a different dataset, different model scale), printed only "
                 "for orientation; our numbers are the synthetic world's held-out test split.")
    return "\n".join(lines) + "\n"


def ordering_verdict(summary: dict[str, list[dict]]) -> str:
    """Whether the paper's order (Dyn-WM + MS < Dyn-WM, MS < Static-WM < vanilla on L2) holds on the means, and
    each row's paired difference to vanilla with its 95 % interval over seeds."""
    rows = {row["key"]: row for row in summary.get("components", []) if "test_l2_avg" in row}
    if len(rows) < 2:
        return "not enough component rows to compare\n"
    ranked = sorted(rows.values(), key=lambda r: r["test_l2_avg"][0])
    lines = ["Test L2 avg, best first: " + " < ".join(f"{r['label']} {r['test_l2_avg'][0]:.3f}" for r in ranked)]
    paper = ["dynflowdrive", "ms_only", "dyn_wm", "static_wm", "vanilla"]
    ours = [r["key"] for r in ranked]
    lines.append("paper order reproduced" if [k for k in paper if k in ours] == ours else "paper order NOT reproduced")
    for row in rows.values():
        paired = row.get("paired_vs_vanilla", {}).get("test_l2_avg")
        if paired is None:
            continue
        seeds, interval = len(paired["seeds"]), paired["ci95"]
        if interval is None:
            verdict = "one seed: no interval"
        elif interval[1] < 0:
            verdict = "better than vanilla beyond seed noise"
        elif interval[0] > 0:
            verdict = "worse than vanilla beyond seed noise"
        else:
            verdict = "no difference at this seed count (the interval holds 0)"
        spread = "" if interval is None else f", 95 % interval [{interval[0]:+.3f}, {interval[1]:+.3f}]"
        lines.append(f"- {row['label']} − vanilla, paired over {seeds} seed(s): {paired['mean']:+.3f} m{spread}: "
                     f"{verdict}")
    return "\n".join(lines) + "\n"


def bar_chart(table: Table, rows: list[dict], path: Path) -> Path:
    """Test L2, CR and, when every row has it, PDMS (mean ± std over seeds) per row of one table, as a PNG.
    When rows hold a paired difference to vanilla over several seeds, a second line of panels shows each one's
    mean with its 95 % interval beside zero: the effect that the seed-to-seed spread above would hide."""
    from matplotlib.figure import Figure

    from dynflowdrive.viz.plotting import save_png

    panels = [("test_l2_avg", "L2 avg (m)"), ("test_collision_avg", "CR avg (%)")]
    if all(row.get("test_pdms") is not None for row in rows):
        panels.append(("test_pdms", "PDMS"))
    paired = any(paired_interval(row, metric) is not None for row in rows for metric, _ in panels)
    lines = 2 if paired else 1
    fig = Figure(figsize=(1.5 * len(panels) + 0.55 * len(panels) * len(rows), 3.6 + 2.8 * (lines - 1)),
                 layout="constrained")
    labels = [textwrap.fill(row["label"].split(" (")[0], 26) for row in rows]  # a long label must not run off
    for i, (metric, unit) in enumerate(panels):
        ax = fig.add_subplot(lines, len(panels), i + 1)
        means = [row[metric][0] for row in rows]
        stds = [row[metric][1] for row in rows]
        ax.bar(range(len(rows)), means, yerr=stds, capsize=3,
               color=["#8c8c8c" if row.get("key") == "vanilla" else "#3b75af" for row in rows])
        ax.set_xticks(range(len(rows)), labels, rotation=30, ha="right", fontsize=7)
        ax.set_ylabel(f"test {unit}")
        if not paired:
            continue
        ax = fig.add_subplot(lines, len(panels), len(panels) + i + 1)
        ax.axhline(0.0, color="#8c8c8c", linewidth=0.8)
        for j, row in enumerate(rows):
            found = paired_interval(row, metric)
            if found is not None:
                mean, (low, high) = found["mean"], found["ci95"]
                ax.errorbar(j, mean, yerr=[[mean - low], [high - mean]], fmt="o", capsize=3, color="#3b75af")
        ax.set_xlim(-0.5, len(rows) - 0.5)
        ax.set_xticks(range(len(rows)), labels, rotation=30, ha="right", fontsize=7)
        ax.set_ylabel(f"{unit} − vanilla, paired", fontsize=8)
    fig.suptitle(table.title + (" (below: paired difference to vanilla, 95 % t interval over seeds)" if paired
                                else ""), fontsize=9)
    return save_png(fig, path)


def paired_interval(row: dict | None, metric: str) -> dict | None:
    """A summary row's paired difference to vanilla in ``metric`` (``mean``, ``ci95``, ``seeds``), or None when it
    has none with an interval (vanilla itself, one seed, no row)."""
    paired = (row or {}).get("paired_vs_vanilla", {}).get(metric)
    return paired if paired is not None and paired.get("ci95") is not None else None


def write_results(out: Path, tables: tuple[Table, ...], results: dict[str, list[dict]], header: str,
                  suite: str = "paper") -> Path:
    """``out/tables.md``, ``out/summary.json`` and a bar chart per table (``tables_SUITE.md`` and
    ``summary_SUITE.json`` for a suite other than ``paper``, so suites sharing ``out`` keep their own)."""
    suffix = _suffix(suite, "paper")
    summary = summarise(tables, results)
    figures = []
    for table in tables:
        rows = [r for r in summary.get(table.name, []) if "test_l2_avg" in r]
        if rows:
            figures.append(bar_chart(table, rows, out / f"{table.name}.png").name)
    verdict = "\n## Ordering\n\n" + ordering_verdict(summary) if "components" in summary else ""
    text = header + "\n## Tables\n\n" + markdown_tables(tables, summary) + verdict + "\n" + \
        "".join(f"![{name}]({name})\n" for name in figures)
    atomic_write_text(out / f"summary{suffix}.json", json.dumps(summary, indent=1))
    atomic_write_text(out / f"tables{suffix}.md", text)
    record_files(out, "ablate", {**{name: "figure" for name in figures}, **suite_files(suite)})
    return out / f"tables{suffix}.md"


def suite_files(suite: str) -> dict[str, str]:
    """The tables a suite writes into its ``out`` (relative path -> kind, ``dynflowdrive.io.kinds``)."""
    suffix = _suffix(suite, "paper")
    files = {f"summary{suffix}.json": "table", f"tables{suffix}.md": "table", config_name(suite): "table"}
    if suite in HEALTH_SUITES:
        health = _suffix(suite, "health")
        files.update({f"world_health{health}.md": "table", f"world_health{health}.json": "table"})
    return files


def config_name(suite: str) -> str:
    """The name of the file beside a suite's tables that holds its command's resolved config."""
    return f"tables{_suffix(suite, 'paper')}.config.yaml"


def write_command_config(path: Path, command: str, config: Any, what: str) -> Path:
    """Write ``path``: the resolved config of ``command`` (its ``--config`` and words over the package's groups),
    every field, under a header naming the command and ``what`` the config decides."""
    import yaml

    from dynflowdrive.config import config_to_dict

    header = f"# The resolved config of `{command}`: {what}.\n"
    atomic_write_text(path, header + yaml.safe_dump(config_to_dict(config), sort_keys=False))
    return path


def _seed_cell(values: list[float], spec: str) -> str:
    """A table cell: the mean over seeds, with ± their std when there are several; — when none."""
    if not values:
        return "—"
    mean, std = _stats(values)
    return format(mean, spec) if len(values) == 1 else f"{format(mean, spec)} ± {format(std, spec)}"


def _suffix(suite: str, home: str) -> str:
    """The file-name suffix of a suite's tables: none for the suite whose files they are, else ``_SUITE``."""
    return "" if suite == home else f"_{suite}"


HEALTH_KEYS = ("latent_change", "rollout_skill", "counterfactual_ranking", "rendered_ranking", "mode_spread_s",
               "mode_spread_rec", "safety_auroc_s", "safety_auroc_rec", "nstar_changed", "nstar_unsafe",
               "closest_unsafe")


def write_health_table(out: Path, results: dict[str, list[dict]], table: Table, suite: str = "health") -> Path:
    """``out/world_health.md``: every row's world-health figures (seed mean, ± std over several) beside its
    test L2; every run's figures in ``out/world_health.json`` (``world_health_SUITE.*`` for another suite)."""
    head = "| variant | test L2 avg (m) | " + " | ".join(HEALTH_KEYS) + " | seeds |"
    lines = [f"# {table.title}", "", f"World-health figures on the first {HEALTH_SAMPLES} val samples "
             "(`dynflowdrive world-health`; targets: latent_change >= 0.1, rollout_skill >= 0.2, "
             "counterfactual_ranking >= 0.8, mode_spread_s >= 0.01 rad, safety_auroc_s >= 0.6).", "", head,
             "|" + "---|" * (len(HEALTH_KEYS) + 3)]
    for label, key in table.rows:
        runs = results.get(key, [])
        if not runs:
            continue
        l2 = [run["test"]["l2_avg"] for run in runs]
        cells = []
        for name in HEALTH_KEYS:
            values = [run["world_health"][name] for run in runs if run.get("world_health")
                      and run["world_health"].get(name) is not None]
            cells.append(_seed_cell(values, ".3g"))
        lines.append(f"| {label} | {_seed_cell(l2, '.3f')} | " + " | ".join(cells) + f" | {len(runs)} |")
    suffix = _suffix(suite, "health")
    path = out / f"world_health{suffix}.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    def entry(run: dict) -> dict:
        return {"seed": run["seed"], "test_l2_avg": run["test"]["l2_avg"], "world_health": run.get("world_health")}

    figures = {key: [entry(run) for run in runs] for key, runs in results.items() if runs}
    atomic_write_text(out / f"world_health{suffix}.json", json.dumps({"format": "dynflowdrive world-health table v1",
                                                             "runs": figures}, indent=1) + "\n")
    return path
