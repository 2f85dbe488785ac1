"""The main job (`dynflowdrive main`, the README's first command): the whole method on the embedded world.

It generates the default synthetic world (once; later runs reuse it), pretrains the world VAE (once),
trains the vanilla planner and DynFlowDrive with the same budget and seed, scores both and the reference
rows on the val and held-out test splits (open loop, VAD protocol, and the PDM score), and writes
``<out>/report.md``. Its first lines say whether the two planner rows are one planner (their checkpoints'
tensors compared bit for bit), the machine and the job's one duration (main_headline.py); then the comparison
table, a bar chart and pictures of DynFlowDrive's plans. Each step shows progress; finished steps are read, not
redone.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import time
from pathlib import Path

from dynflowdrive.compose import compose_config
from dynflowdrive.config import Config
from dynflowdrive.experiments.main_headline import (
    checkpoint_world,
    compare_checkpoints,
    duration_line,
    identity_lines,
    machine_line,
    reused_inputs,
)
from dynflowdrive.experiments.reports import bar_chart, paired_interval, summarise, write_command_config
from dynflowdrive.experiments.runs import data_rig, run_one
from dynflowdrive.experiments.suites import VARIANTS, Table, run_config
from dynflowdrive.io.files import atomic_write_text

# The main job's budget: minutes on two CPU cores; its report states the duration, bench/RESULTS.md measures it.
MAIN_SCALE = "main"
CONFIG_NAME = "report.config.yaml"  # the resolved config of the command, beside its report
# DynFlowDrive in its recommended reading (experiment=dfd_recommended; the paper's tables run its literal one)
MAIN_ROWS = (("Vanilla", "vanilla"), ("DynFlowDrive (Dyn-WM + MS)", "dfd_recommended"))
FLOW_ROW = MAIN_ROWS[1][1]
# the ablation suite's tables as the repository keeps them (read for the seed noise beside this job's one seed)
SUITE_RESULTS = Path("results")
# the suite summaries there that the report quotes, with the budget each ran at
NOISE_SOURCES = (("paper_suite_default/summary_default.json", "300 steps, this job's budget"),
                 ("paper_suite_trunk_mlp/summary.json",
                  "the suite's budget (scale trunk_mlp: 2,000 steps on a frozen trunk)"))
# the 600-step suite's summary there: the recommended reading's paired difference to vanilla
RECOMMENDED_SUMMARY = "recommended_long/summary_recommended.json"


def reference_rows(data_root: Path, config: Config, pdm: bool) -> dict[str, dict]:
    """Expert and constant velocity on val and test, scored by the same code as the planners."""
    from dynflowdrive.data.loader import make_loader
    from dynflowdrive.data.sources import open_split
    from dynflowdrive.data.synthetic.logs import pdm_logs
    from dynflowdrive.evaluation import evaluate

    rows = {}
    for name in ("expert", "constant_velocity"):
        row = {}
        for split in ("val", "test"):
            dataset = open_split(config, split, data_root)
            logs = pdm_logs(dataset, config.pdm.velocity_regulariser)[0] if pdm and split == "test" else None
            metrics = evaluate.evaluate_open_loop(make_loader(dataset, 32, shuffle=False, workers=0),
                                                  getattr(evaluate, name), progress=False, closed_loop=logs)
            vad = metrics["open_loop"]["vad"]
            row[split] = {"l2_avg": vad["l2_avg"], "collision_avg": vad["collision_avg"]}
            if "closed_loop" in metrics:
                row[split].update(pdms=metrics["closed_loop"]["pdms"], closed_loop=metrics["closed_loop"])
        rows[name] = row
    return rows


def _line(label: str, record: dict) -> str:
    test, val = record["test"], record["val"]
    pdms = f"{test['pdms']:.1f}" if "pdms" in test else "—"
    cells = [f"{test['l2_avg']:.3f}", f"{test['collision_avg']:.2f}", pdms, f"{val['l2_avg']:.3f}",
             f"{val['collision_avg']:.2f}"]
    return f"| {label} | " + " | ".join(cells) + " |"


def with_test_pdms(record: dict, data_root: Path, regulariser: str) -> dict:
    """The run's record with the test split's PDMS and sub-scores as today's scorer computes them."""
    from dynflowdrive.experiments.runs import evaluate_run
    from dynflowdrive.metrics.closed_loop import scorer_id

    if "closed_loop" in record["test"] and record["test"].get("pdm_scorer") == scorer_id(regulariser):
        return record
    metrics = evaluate_run(Path(record["checkpoint"]), data_root, "test", True, regulariser)
    return {**record, "test": {**record["test"], "pdms": metrics["closed_loop"]["pdms"],
                               "pdm_scorer": metrics["closed_loop"]["scorer"], "closed_loop": metrics["closed_loop"]}}


def same_planner_scores(record: dict, baseline: dict) -> dict:
    """``record`` with the baseline's test PDMS and sub-scores: its planner's tensors equal the baseline's bit for bit
    (:func:`compare_checkpoints`) and both are scored by the same code on the same split, so scoring it again would
    give the same numbers. The record says whose scores they are (``pdm_scored_as``)."""
    test = baseline["test"]
    return {**record, "test": {**record["test"], "pdms": test["pdms"], "pdm_scorer": test["pdm_scorer"],
                               "closed_loop": test["closed_loop"], "pdm_scored_as": baseline["checkpoint"]}}


def _suite_row(path: Path, table: str, key: str) -> dict | None:
    """Row ``key`` of ``table`` in a suite summary (``ablate``'s summary*.json), or None when there is none."""
    try:
        rows = json.loads(path.read_text())[table]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return next((row for row in rows if isinstance(row, dict) and row.get("key") == key), None)


def seed_noise(results: Path, records: dict[str, dict]) -> list[str]:
    """The report's section on seed noise: this job's one-seed difference beside the suite's spread of vanilla
    over seeds (at this job's budget and at the suite's) and the paired differences to vanilla that hold over
    seeds."""
    own = records[FLOW_ROW]["test"]["l2_avg"] - records["vanilla"]["test"]["l2_avg"]
    lines = ["## One seed against the seed noise", "",
             f"This job, one seed: DynFlowDrive − vanilla, test L2 avg {own:+.3f} m. The ablation suite's figures:", ""]
    for name, budget in NOISE_SOURCES:
        vanilla = _suite_row(results / name, "components", "vanilla")
        if vanilla is None or vanilla.get("seeds", 0) < 2:
            continue
        mean, std = vanilla["test_l2_avg"]
        line = (f"- {budget} ({results / name}): vanilla over {vanilla['seeds']} seeds, test L2 avg {mean:.3f} ± "
                f"{std:.3f} m, how far one seed lands from another (another CPU moves it too: README, Determinism)")
        flow = _suite_row(results / name, "components", "dynflowdrive")
        paired = _paired(flow)
        if paired is not None:
            line += f"; DynFlowDrive (the paper's reading) − vanilla, {paired}"
        lines.append(line + ".")
    paired = _paired(_suite_row(results / RECOMMENDED_SUMMARY, "recommended", FLOW_ROW))
    if paired is not None:
        lines.append(f"- 600 steps ({results / RECOMMENDED_SUMMARY}): DynFlowDrive's recommended reading − "
                     f"vanilla, {paired}.")
    if lines[-1] == "":
        lines.append(f"- none in {results}/: `dynflowdrive ablate --suite components` and `dynflowdrive ablate "
                     "--suite recommended --scale long` measure them.")
    return [*lines, ""]


def _paired(row: dict | None) -> str | None:
    """A summary row's paired test L2 difference to vanilla in words, or None when it has none over seeds."""
    paired = paired_interval(row, "test_l2_avg")
    if paired is None:
        return None
    low, high = paired["ci95"]
    return (f"paired (same seed) over seeds {', '.join(map(str, paired['seeds']))}: {paired['mean']:+.3f} m, "
            f"95 % t interval [{low:+.3f}, {high:+.3f}], the difference that holds over seeds")


def write_report(out: Path, records: dict[str, dict], references: dict[str, dict], pictures: list[str],
                 seconds: dict[str, float], command: str, health: str | None = None,
                 results: Path = SUITE_RESULTS, identity: list[str] | None = None,
                 reused: tuple[str, ...] = ()) -> Path:
    """``out/report.md``: whether the two rows are one planner (``identity``, :func:`identity_lines`), the machine,
    the job's duration (``seconds["total"]``; ``reused``: what this invocation read from an earlier one), then the
    comparison table, the chart, the pictures, the steps' wall times."""
    lines = ["# DynFlowDrive on the synthetic world", "", *(identity or []), machine_line(), "",
             duration_line(seconds["total"], reused), "",
              f"Command: `{command}`, {time.strftime('%Y-%m-%d')}.", "",
             "Open loop: VAD protocol (L2 and collision averaged over the steps up to 1, 2, 3 s, then over the "
             "three horizons). Closed loop: NavSim v1.1 PDM score (non-reactive) on the stored scene logs.", "",
             "| planner | test L2 avg (m) | test CR avg (%) | test PDMS | val L2 avg (m) | val CR avg (%) |",
             "|---|---|---|---|---|---|"]
    lines += [_line(name.replace("_", " "), row) for name, row in references.items()]
    lines += [_line(label, records[key]) for label, key in MAIN_ROWS]
    lines += ["", "Both planners: the ◇ setting (ego status on; one synthetic frame does not show the ego speed), "
              "the same seed, steps and learning rate. One seed: for seed noise see the ablation suite "
              "(`dynflowdrive ablate`, results/). DynFlowDrive runs its recommended reading, "
              "experiment=dfd_recommended "
              "(the frozen VAE latent grid as world latent, world losses on the logged trajectory; "
              "docs/world_model.md).", "", "![comparison](comparison.png)", ""]
    scored = [(name.replace("_", " "), row) for name, row in references.items()]
    scored += [(label, records[key]) for label, key in MAIN_ROWS]
    scored = [(label, row["test"]["closed_loop"]) for label, row in scored if "closed_loop" in row["test"]]
    if scored:
        lines += ["## Closed loop on the test split (NavSim v1.1 PDM score, 0-100)", "",
                  "| planner | PDMS | NC | DAC | TTC | EP | C |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {label} | " + " | ".join(f"{scores[k]:.1f}" for k in ("pdms", "nc", "dac", "ttc", "ep", "c"))
                  + " |" for label, scores in scored]
        lines += ["", "Plans of 6 waypoints (3 s), the expert's GT too, are extended to the PDM score's 4 s by "
                  "repeating their last step (metrics/closed_loop.py)."]
        lines += [f"{label}'s PDM scores are {MAIN_ROWS[0][0]}'s: its planner's tensors are {MAIN_ROWS[0][0]}'s bit "
                  "for bit, so they are scored once." for label, key in MAIN_ROWS[1:]
                  if "pdm_scored_as" in records[key]["test"]]
        lines += [""]
    lines += seed_noise(results, records)
    lines += ["## DynFlowDrive's plans", ""] + [f"![{p}]({p})" for p in pictures] + [""]
    if health:
        lines += ["## DynFlowDrive's world model (`dynflowdrive world-health`, the first val samples)", "",
                  health, "", "results/README.md explains what these say.", ""]
    lines += ["## Wall time", "", "| step | seconds |", "|---|---|"]
    lines += [f"| {step} | {value:.0f} |" for step, value in seconds.items()]
    lines += ["", "Each run's own training and scoring time, from its record (a run read, not redone, costs only its "
              "PDM scoring above):",
              ""] + [f"- {label}: trained in {records[key]['train_seconds']:.0f} s, scored in "
                     f"{records[key]['seconds'] - records[key]['train_seconds']:.0f} s" for label, key in MAIN_ROWS]
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def check_finished_rows(runs: Path, scale: str, seed: int, data_root: Path, extra: tuple[str, ...]) -> None:
    """Refuse a finished run of the job's rows (``RUNS/ROW/seedS/metrics.json``) that would not be reused as it is:
    of another config, weights or files (``runs.check_same_config``), or a flow run whose world weights or VAE,
    which the pictures and the world-health figures read, are not those its sidecar binds."""
    from dynflowdrive.evaluation.flow_world import check_world_files
    from dynflowdrive.experiments.runs import check_same_config

    for _, key in MAIN_ROWS:
        folder = Path(runs) / key / f"seed{seed}"
        if not (folder / "metrics.json").is_file():
            continue
        record = json.loads((folder / "metrics.json").read_text())
        check_same_config(folder, record, run_config(VARIANTS[key], scale, seed, extra=(*data_rig(data_root), *extra)))
        if key == FLOW_ROW:
            check_world_files(record["checkpoint"])


def main_job(config_path: str | Path | None, out: str | Path, pdm: bool = True, progress: bool = True,
             pictures: int = 3, extra: tuple[str, ...] = (), runs: str | Path | None = None,
             scale: str = MAIN_SCALE, overwrite: bool = False, results: str | Path = SUITE_RESULTS,
             command: str | None = None) -> Path:
    """Run the main job into ``out``; returns the report's path.

    ``runs`` is where the two runs live, as ``RUNS/VARIANT/seedN`` like the ablation suite's: pointing it at
    a suite's ``results/runs`` reuses that suite's seed runs of the same config instead of training again.
    ``results`` holds the suite's summaries the report quotes for the seed noise (the repository's results/).
    ``out`` must be new, empty or the main job's own (``overwrite``: write into another folder, deleting
    nothing there); a data folder that holds another dataset than the config's is refused, never replaced.
    The report names ``command`` (every word as given; by default the call's own words), and
    ``report.config.yaml`` beside it holds the resolved config of its ``--config`` and words.
    """
    from dynflowdrive.data.synthetic.generate import ensure_dataset, is_generated
    from dynflowdrive.evaluation.world_health import format_world_health
    from dynflowdrive.io.outputs import claim_folder
    from dynflowdrive.viz.figures import visualize_checkpoint

    config = compose_config(list(extra), config_path)
    data_root = Path(config.data.path)
    world_there = is_generated(data_root, config.world, config.seed)
    runs = Path(runs) if runs is not None else Path(out) / "runs"
    if world_there:  # a finished run that cannot be reused is refused before --out is made
        check_finished_rows(runs, scale, config.seed, data_root, extra)
    out = claim_folder(out, "main", overwrite, "the main job's report and runs", legacy=("main.json",),
                       writes={"report.md": "report", "main.json": "report", "comparison.png": "figure",
                               CONFIG_NAME: "report"})
    seconds: dict[str, float] = {}
    start = time.perf_counter()
    if not world_there:
        print(f"[1/5] generating the synthetic world into {data_root} (once)")
        ensure_dataset(data_root, config.world, config.seed, progress=progress)
    else:
        print(f"[1/5] synthetic world: {data_root} (already generated)")
    seconds["generate the world"] = time.perf_counter() - start
    records = {}
    flow_config = run_config(VARIANTS[FLOW_ROW], scale, config.seed, extra=(*data_rig(data_root), *extra))
    reused = reused_inputs(world_there, flow_config,
                           {label: runs / key / f"seed{config.seed}" for label, key in MAIN_ROWS})
    difference = None
    for step, (label, key) in enumerate(MAIN_ROWS, start=2):
        print(f"[{step}/5] {label}: train and evaluate" + (" (the VAE is pretrained first)" if step == 3 else ""))
        t = time.perf_counter()
        record = run_one(VARIANTS[key], config.seed, scale, data_root, runs / key / f"seed{config.seed}",
                         pdm=False, extra=extra, progress=progress)
        if key == FLOW_ROW:
            difference = compare_checkpoints(records[MAIN_ROWS[0][1]]["checkpoint"], record["checkpoint"])
        if pdm:
            record = same_planner_scores(record, records[MAIN_ROWS[0][1]]) if difference and difference.identical \
                else with_test_pdms(record, data_root, config.pdm.velocity_regulariser)
        records[key] = record
        seconds[f"{label}: train + evaluate"] = time.perf_counter() - t
    print("[4/5] reference rows: expert, constant velocity")
    t = time.perf_counter()
    references = reference_rows(data_root, config, pdm)
    seconds["reference rows"] = time.perf_counter() - t
    print("[5/5] report and pictures")
    t = time.perf_counter()
    summary = summarise((Table("main", "", MAIN_ROWS),), {k: [v] for k, v in records.items()})["main"]
    bar_chart(Table("main", "Vanilla vs DynFlowDrive (test split, one seed)", MAIN_ROWS), summary,
              out / "comparison.png")
    shown = visualize_checkpoint(records[FLOW_ROW]["checkpoint"], data_root, out / "pictures", pictures,
                                 "test", progress=False)
    names = [str(Path(p).relative_to(out)) for p in shown.images]
    health, nstar_changed = None, None
    if shown.health is not None:  # the flow world model is there: its figures on the first val samples
        from dynflowdrive.evaluation.world_health import world_health_of_checkpoint
        from dynflowdrive.experiments.suites import HEALTH_SAMPLES

        figures = world_health_of_checkpoint(records[FLOW_ROW]["checkpoint"], data_root, "val",
                                             limit=HEALTH_SAMPLES, progress=False)
        health, nstar_changed = format_world_health(figures), figures.get("nstar_changed")
    identity = identity_lines(MAIN_ROWS, records, difference, checkpoint_world(records[FLOW_ROW]["checkpoint"]),
                              nstar_changed)
    seconds["report, pictures and world-model health"] = time.perf_counter() - t
    seconds["total"] = time.perf_counter() - start
    if command is None:
        command = shlex.join(["dynflowdrive", "main", *(["--config", str(config_path)] if config_path else []),
                              "--out", str(out), *(["--runs", str(runs)] if runs != out / "runs" else []),
                              *([] if pdm else ["--no-pdm"]), *extra])
    write_command_config(out / CONFIG_NAME, command, config, "the world, data, seed and scoring of the main job; "
                         "each row's run composes experiment=ROW scale=SCALE and the command's words")
    report = write_report(out, records, references, names, seconds, command, health, Path(results),
                          identity, reused)
    atomic_write_text(out / "main.json", json.dumps({"runs": records, "references": references, "seconds": seconds,
                                                     "planners": dataclasses.asdict(difference)}, indent=1))
    return report
