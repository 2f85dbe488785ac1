"""The `dynflowdrive` command: generate the synthetic world, train, evaluate and drive planners, and run the
studies. Each command composes its config (the package's groups, --config, GROUP=NAME and section.key=value
words), validates it and calls one library function.

Heavy imports happen inside the subcommands so that `--help` is instant. Errors in the user's input (config,
data, checkpoint, a path) print one line and exit with status 2; `--debug` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import NoReturn

from dynflowdrive import __version__
from dynflowdrive.errors import UserError


def _count(low: int):
    """An argparse type: an integer >= ``low``, else a message naming the bound."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


POSITIVE, NONNEGATIVE = _count(1), _count(0)
EGO_MLP = Path("runs/ego_mlp/ego_mlp.safetensors")  # closed-loop's ego-status MLP when --ego-mlp is not given
PLANNERS = ("model", "expert", "constant_velocity", "ego_mlp")  # evaluation.evaluate.planner_function


def _composed(args: argparse.Namespace, extra: tuple[str, ...] = ()):
    """The command's config composed from the package's groups, ``--config``, ``--config-dir`` and its
    GROUP=NAME / section.key=value words."""
    from dynflowdrive.compose import compose
    from dynflowdrive.config import experimental_notes

    composed = compose([*(getattr(args, "overrides", []) or []), *extra], args.config, tuple(args.config_dir))
    check_world_model_of(composed.config, composed.source)
    if not extra:  # once per command
        for note in experimental_notes(composed.config):
            print(f"note: {note}", file=sys.stderr)
    return composed


def check_world_model_of(config, where: str) -> None:
    """What the config asks of its world model, checked against what the world model's class declares (the config
    layer cannot read the classes), with the same one-line error naming where the config came from."""
    from dynflowdrive.config import ConfigError
    from dynflowdrive.model.world_models import check_world_model

    try:
        check_world_model(config)
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from None


def _config(args: argparse.Namespace):
    return _composed(args).config


def cmd_generate(args: argparse.Namespace) -> int:
    """Generate the synthetic world."""
    import dataclasses

    from dynflowdrive.data.synthetic.generate import generate_dataset, is_generated

    config = _config(args)
    world = config.world
    changes = {k: v for k, v in (("train_scenes", args.train_scenes), ("val_scenes", args.val_scenes),
                                 ("test_scenes", args.test_scenes), ("workers", args.workers)) if v is not None}
    world = dataclasses.replace(world, **changes)
    seed = config.seed if args.seed is None else args.seed
    out = Path(args.out) if args.out is not None else Path(config.data.path)
    if not (args.force or args.overwrite) and is_generated(out, world, seed):
        print(f"{out}: already holds this dataset (same config and seed); use --force to regenerate")
        return 0
    manifest = generate_dataset(out, world, seed, progress=not args.quiet, overwrite=args.overwrite)
    counts = ", ".join(f"{s}: {v['scenes']} scenes / {v['keyframes']} key frames" for s, v in
                       manifest["splits"].items())
    print(f"wrote {out.resolve()} ({counts}; {manifest['generate_seconds']:.0f} s, "
          f"{manifest['redrawn_scenes']} scenes redrawn)")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    """Print dataset statistics and write a contact sheet."""
    from dynflowdrive.viz.inspect import inspect_dataset

    config = _config(args)
    root = args.data if args.data is not None else Path(config.data.path)
    text, _ = inspect_dataset(root, args.png, args.sample, config.data, overwrite=args.overwrite)
    print(text)
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    """Train a planner on a generated dataset or a prepared nuScenes cache (``--data``, or the config's)."""
    from dynflowdrive.data.sources import check_pretrained, data_location, data_source_of, open_split
    from dynflowdrive.train.loop import train

    if args.resume:
        _as_stored(args)
    composed = _composed(args)
    root = data_location(composed.config, args.data)
    if composed.prepare:  # the scale trains on a trunk donor or an ego-status MLP: built (or read) first
        from dynflowdrive.experiments.runs import prepared_overrides

        extra = prepared_overrides(composed.prepare, root, args.prepared, not args.quiet, tuple(args.config_dir))
        composed = _composed(args, extra)
    config = composed.config
    if data_source_of(config, args.data) == "nuscenes":  # real data: pretrained weights, or said otherwise
        check_pretrained(config, f"nuScenes ({data_location(config, args.data)})")
    data_train = open_split(config, "train", args.data)
    data_val = open_split(config, "val", args.data)
    weights = train(config, args.out, data_train, data_val if len(data_val) else None, verbose=not args.quiet,
                    resume=args.resume, overwrite=args.overwrite)
    from lightning.pytorch.utilities import rank_zero_only

    if rank_zero_only.rank == 0:  # under DDP every process returns here
        print(f"checkpoint: {weights}")
    return 0


def _as_stored(args: argparse.Namespace) -> None:
    """``train --resume`` told neither ``--config`` nor GROUP=NAME words continues the run as it was made: from
    its resolved ``OUT/config.yaml`` (section.key words set values over it) and, without ``--data``, on the data
    its record names; so `dynflowdrive train --resume --out OUT`, as an interrupt prints it, is the whole command.
    A ``config.yaml`` the run did not write (edited since) is refused (``run_folder.check_run_config``)."""
    from dynflowdrive.compose import split_overrides
    from dynflowdrive.train.run_folder import CONFIG_FILE, check_run_config, read_run

    stored = Path(args.out) / CONFIG_FILE
    if args.config is not None or split_overrides(args.overrides)[0] or not stored.is_file():
        return
    check_run_config(Path(args.out))
    args.config = stored
    if args.data is None and (read_run(Path(args.out)) or {}).get("data"):
        args.data = Path(read_run(Path(args.out))["data"])


def _planner_fn(args: argparse.Namespace):
    """(planner function, its name, the config that composes its samples); ``evaluate.planner_function``."""
    from dynflowdrive.evaluation.evaluate import planner_function

    return planner_function(args.planner, args.checkpoint, _config(args))


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Open-loop metrics and the PDM score of a planner (or a reference row) on a dataset split."""
    from dynflowdrive.data.loader import make_loader
    from dynflowdrive.data.sources import check_pretrained, data_location, data_source_of, open_split
    from dynflowdrive.data.synthetic.logs import pdm_logs
    from dynflowdrive.evaluation.distributed import evaluate_distributed, launched_world_size
    from dynflowdrive.evaluation.evaluate import evaluate_open_loop, write_metrics
    from dynflowdrive.io.outputs import check_file_output
    from dynflowdrive.metrics import format_metrics_table
    from dynflowdrive.metrics.closed_loop import format_pdm_table

    for path, kind, flag in ((args.out, "metrics", "--out"), (args.save_predictions, "predictions",
                                                                "--save-predictions")):
        if path is not None:
            check_file_output(path, kind, args.overwrite, flag)
    config = _config(args)
    predict, name, source = _planner_fn(args)
    data_config = source.data
    root = data_location(source, args.data)
    if args.planner == "model" and data_source_of(source, args.data) == "nuscenes":
        check_pretrained(source, f"nuScenes ({root})", world_model=False, allow_untrained=config.allow_untrained)
    dataset = open_split(source, args.split, args.data)
    if not len(dataset):
        raise UserError(f"{root}: the {args.split} split holds no samples")
    unfinished = None
    if args.planner == "model":
        from dynflowdrive.train.checkpoint import checkpoint_record, unfinished_note
        from dynflowdrive.train.run_folder import check_inputs

        record = checkpoint_record(args.checkpoint)
        check_inputs(record.get("inputs"), dataset[0], args.checkpoint, f"{root} ({args.split})")
        unfinished = unfinished_note(args.checkpoint, record)
    regulariser = config.pdm.velocity_regulariser  # how to score is --config's, not the checkpoint's
    logs, pdm_note = (None, "PDM score skipped (--no-pdm)") if args.no_pdm else pdm_logs(dataset, regulariser)
    if args.modes and (args.planner != "model" or logs is None):
        why = f"--planner {args.planner} has none" if args.planner != "model" else pdm_note
        raise UserError(f"--modes scores every mode of a trained planner with the PDM simulator: {why}")
    options = {"progress": not args.quiet, "save_predictions": args.save_predictions, "closed_loop": logs}
    if launched_world_size() > 1:  # torchrun: each process plans its share of the batches, rank 0 scores all
        metrics = evaluate_distributed(dataset, predict, args.batch_size, data_config.workers, **options)
        if metrics is None:  # not rank 0
            return 0
    else:
        loader = make_loader(dataset, args.batch_size, shuffle=False, workers=data_config.workers)
        metrics = evaluate_open_loop(loader, predict, **options)
    metrics.update({"format": "dynflowdrive-metrics-v1", "planner": name,
                    "data": {"path": str(root), "split": args.split}})
    if args.modes:
        import dataclasses

        from dynflowdrive.train.pdm_stage import mode_choice

        with_regulariser = dataclasses.replace(source, pdm=config.pdm)  # how to score is --config's
        metrics["modes"] = mode_choice(predict.__self__, dataset, with_regulariser, progress=not args.quiet)
    if unfinished is not None:
        metrics.update(checkpoint_complete=False, checkpoint_note=unfinished)
    if logs is None:
        metrics["closed_loop_note"] = pdm_note
    if args.out is not None:  # written before anything is printed, so a closed pipe cannot lose it
        write_metrics(args.out, metrics)
    if unfinished is not None:
        print(f"note: {unfinished}")
    print(f"{name} on {root} ({args.split}, {metrics['samples']} valid samples)")
    print(format_metrics_table(metrics["open_loop"]))
    print(format_metrics_table(metrics["per_command"]))
    print(format_pdm_table(metrics["closed_loop"]) if "closed_loop" in metrics else pdm_note)
    if "modes" in metrics:
        modes = metrics["modes"]
        print(f"modes (PDMS): plan {modes['plan']:.1f}, chosen mode {modes['chosen_mode']:.1f}, the score head's "
              f"{modes['highest_mode']:.1f}, best mode {modes['best_mode']:.1f} (gap {modes['gap']:.1f}), "
              f"mean mode {modes['mode_mean']:.1f}")
    if args.out is not None:
        print(f"metrics: {args.out}")
    return 0


def cmd_anchors(args: argparse.Namespace) -> int:
    """k-means anchor trajectories of a dataset's train split."""
    from dynflowdrive.data.loader import make_loader
    from dynflowdrive.data.sources import data_source_of, open_split
    from dynflowdrive.io.outputs import check_file_output
    from dynflowdrive.model.anchors import compute_anchors, save_anchors

    for path in (args.out, *([args.out.with_suffix(".json")] if args.out.suffix == ".npy" else [])):
        check_file_output(path, "anchors", args.overwrite)  # .npy anchors keep their metadata beside them
    config = _config(args)
    dataset = open_split(config, "train", args.data)
    parts = {"gt": [], "command": []}
    for batch in make_loader(dataset, 64, shuffle=False, workers=config.data.workers):
        valid = batch.gt_trajectory_mask.all(dim=1)
        parts["gt"].append(batch.gt_trajectory[valid].numpy())
        parts["command"].append(batch.command[valid].numpy())
    import numpy as np

    trajectories, commands = np.concatenate(parts["gt"]), np.concatenate(parts["command"])
    anchors = compute_anchors(trajectories, commands, args.modes, per_command=not args.global_anchors,
                              seed=args.seed)
    path = save_anchors(args.out, anchors, {"format": "dynflowdrive-anchors-v1", "data": str(args.data),
                                            "source": data_source_of(config, args.data), "modes": args.modes,
                                            "seed": args.seed, "per_command": not args.global_anchors,
                                            "samples": int(len(trajectories))})
    print(f"anchors {tuple(anchors.shape)} from {len(trajectories)} trajectories: {path}")
    return 0


def cmd_pretrain_vae(args: argparse.Namespace) -> int:
    """Pretrain the small world VAE on a dataset's camera images."""
    from dynflowdrive.data.sources import held_by
    from dynflowdrive.io.outputs import claim_folder
    from dynflowdrive.train.pretrain_vae import METRICS_NAME, VAE_FILES, CameraImages, pretrain_vae

    config = _config(args)
    if held_by(args.data) == "nuscenes":
        raise UserError(f"{args.data}: holds a prepared nuScenes cache; pretrain-vae trains the small VAE on the "
                        "synthetic world's images: on nuScenes point world_model.vae_path at a pretrained "
                        "AutoencoderKL (e.g. an SD VAE)")
    CameraImages(args.data, "train")  # the data is checked before --out is made
    claim_folder(args.out, "pretrain-vae", args.overwrite, "a VAE", legacy=(METRICS_NAME,), writes=VAE_FILES)
    metrics = pretrain_vae(args.data, args.out, config.vae, seed=config.seed, progress=True)
    figures = ", ".join(f"{k} {v:.4g}" for k, v in metrics.items() if isinstance(v, float))
    print(f"VAE written to {args.out} ({figures})")
    return 0


def cmd_train_ego_mlp(args: argparse.Namespace) -> int:
    """Fit the ego-status MLP reference row."""
    import dataclasses

    from dynflowdrive.io.outputs import claim_folder
    from dynflowdrive.model.ego_mlp import RECIPES, train_ego_mlp_on

    config = _config(args)
    recipe = RECIPES[args.recipe]
    if args.steps is not None:
        recipe = dataclasses.replace(recipe, steps=args.steps)
    claim_folder(args.out, "train-ego-mlp", args.overwrite, "the ego-status MLP", legacy=("ego_mlp.json",),
                 writes={"ego_mlp.safetensors": "ego_mlp", "ego_mlp.json": "ego_mlp"})
    print(f"ego MLP: {train_ego_mlp_on(config, args.data, args.out, recipe)}")
    return 0


def cmd_prepare_nuscenes(args: argparse.Namespace) -> int:
    """Cache nuScenes into the package's on-disk format (resumable)."""
    from dynflowdrive.data.nuscenes.cache import prepare_nuscenes

    config = _config(args)
    manifest = prepare_nuscenes(args.dataroot, args.version, args.out, options=config.nuscenes, data=config.data,
                                workers=args.workers, splits=tuple(args.splits) if args.splits else None,
                                overwrite=args.overwrite)
    for note in manifest.get("skipped", []):
        print(f"note: {note}")
    counts = ", ".join(f"{split}: {len(v['scene_names'])} scenes" for split, v in manifest["splits"].items())
    print(f"cached {args.dataroot} ({args.version}) into {args.out}: {counts}")
    return 0


def cmd_export_nuscenes(args: argparse.Namespace) -> int:
    """Write a synthetic dataset as nuScenes v1.0 tables + JPEGs that the devkit loads."""
    from dynflowdrive.data.nuscenes.export import export_nuscenes

    export_nuscenes(args.data, args.out, version=args.version, overwrite=args.overwrite)
    print(f"exported {args.data} as nuScenes {args.version} into {args.out}")
    return 0


def cmd_visualize(args: argparse.Namespace) -> int:
    """BEV, front-camera and flow-diagnostic PNGs of a checkpoint on samples of a dataset split."""
    from dynflowdrive.evaluation.world_health import format_world_health
    from dynflowdrive.viz.figures import visualize_checkpoint

    pictures = visualize_checkpoint(args.checkpoint, args.data, args.out, args.samples, args.split,
                                    progress=not args.quiet, overwrite=args.overwrite)
    for note in pictures.notes:
        print(f"note: {note}")
    if pictures.health is not None:
        print(format_world_health(pictures.health))
    print(f"wrote {len(pictures.images)} images to {args.out}; index: {pictures.index}")
    return 0


def cmd_world_health(args: argparse.Namespace) -> int:
    """Whether a run's flow world model can steer the selection, measured on a split."""
    from dynflowdrive.evaluation.world_health import (
        format_selection_sweep,
        format_world_health,
        world_health_of_checkpoint,
        write_world_health,
    )
    from dynflowdrive.io.outputs import check_file_output

    if args.out is not None:
        check_file_output(args.out, "world_health", args.overwrite)  # before any work
    health = world_health_of_checkpoint(args.checkpoint, args.data, args.split, args.batch_size, args.limit,
                                        progress=not args.quiet, rendered=args.rendered,
                                        perturbation_oracle=args.perturbation_oracle,
                                        selection_sweep=args.selection_sweep)
    print(format_world_health(health))
    if health.get("selection_sweep"):
        print(format_selection_sweep(health["selection_sweep"]))
    if args.out is not None:
        print(f"wrote {write_world_health(health, args.out)}")
    return 0


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of seconds, got {text!r}") from None
    if not 0.0 < value <= 3600.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 3600] seconds, got {value:g}")
    return value


def cmd_drive(args: argparse.Namespace) -> int:
    """Drive a planner (or a reference row) in the loop on a split of the synthetic world."""
    import json

    from dynflowdrive.data.sources import data_location, open_split
    from dynflowdrive.evaluation.drive import FORMAT, REPLAN_STEPS, DriveOptions, check_time_limit
    from dynflowdrive.experiments.closed_loop import check_drivable, data_record, weights_record, write_drive
    from dynflowdrive.io.outputs import claim_folder, output_lock

    out = args.out if args.out is not None else Path("runs/drive") / f"{args.planner}-{args.traffic}"
    predict, name, source = _planner_fn(args)
    root = data_location(source, args.data)
    dataset = check_drivable(open_split(source, args.split, args.data), args.planner, args.checkpoint)
    options = DriveOptions(seconds=args.seconds, traffic=args.traffic, start_keyframe=args.start_keyframe,
                           record=args.video)
    check_time_limit(dataset, options, REPLAN_STEPS * source.data.num_future if args.planner == "expert" else 0)
    claim_folder(out, "drive", args.overwrite, "closed-loop episodes", writes={"summary.json": "episodes"})
    weights = args.checkpoint if args.planner in ("model", "ego_mlp") else None  # what the episodes are bound to
    header = {"format": FORMAT, "planner": name, "traffic": args.traffic, "seconds": args.seconds,
              "start_keyframe": args.start_keyframe, "data": data_record(dataset),
              "weights": weights_record(None if weights is None else Path(weights))}
    with output_lock(out):
        summary = write_drive(out, dataset, predict, source, options, header, args.scenes,
                              expert=args.planner == "expert", videos=len(dataset.scene_names) if args.video else 0,
                              label=f"{args.planner}, {args.traffic}", progress=not args.quiet)
    print(f"{name} in the loop on {root} ({args.split}, {summary['episodes']} episodes of {args.seconds:g} s, "
          f"{args.traffic} traffic)")
    keys = ("driving_score", "route_completion", "at_fault_collisions_per_km", "off_road_episodes",
            "red_light_infractions", "ttc_violation_rate", "comfort_violation_rate")
    print(json.dumps({key: summary[key] for key in keys}, indent=1))
    print(f"episodes: {out / 'scenes'}; summary: {out / 'summary.json'}")
    return 0


def cmd_closed_loop(args: argparse.Namespace) -> int:
    """The closed-loop reference rows: every planner driven on the test split, in log and reactive traffic."""
    from dynflowdrive.data.sources import open_split
    from dynflowdrive.experiments.closed_loop import check_ego_mlp, closed_loop_suite
    from dynflowdrive.io.outputs import check_folder_output, claim_folder, is_own_output

    if not args.runs.is_dir():
        raise UserError(f"--runs {args.runs}: no such folder (the seed runs, RUNS/VARIANT/seedN, e.g. "
                        "`dynflowdrive main`'s runs/main/runs)")
    ego_mlp = args.ego_mlp  # a given file must exist; the default is read where it exists
    if ego_mlp is None and EGO_MLP.is_file():
        ego_mlp = EGO_MLP
    check_ego_mlp(ego_mlp)
    config = _config(args)
    dataset = open_split(config, "test", args.data)
    results = args.results if args.results is not None else args.out
    tables = {"closed_loop.md": "table", "closed_loop.json": "table"}
    claims = [(args.out, "closed-loop episodes", "--out", (), tables if results == args.out else None)]
    if results != args.out:
        claims.append((results, "the closed-loop table", "--results", ("summary.json", "closed_loop.json"), tables))
    for folder, what, flag, legacy, writes in claims:  # both are checked before either is made
        check_folder_output(folder, lambda path, names=legacy: is_own_output(path, names), args.overwrite, what,
                            flag, writes)
    for folder, what, flag, legacy, writes in claims:
        claim_folder(folder, "closed-loop", args.overwrite, what, flag, legacy, writes)
    path = closed_loop_suite(dataset, config, args.runs, ego_mlp, args.out, results, seeds=args.seeds,
                             seconds=args.seconds, scenes=args.scenes, videos=args.videos, progress=not args.quiet)
    print(path.read_text())
    print(f"table: {path}")
    return 0


def cmd_ablate(args: argparse.Namespace) -> int:
    """The paper's ablation suite on the synthetic benchmark (resumable)."""
    from dynflowdrive.experiments.reports import suite_files
    from dynflowdrive.experiments.runs import ablate

    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    config = _config(args)
    data = args.data if args.data is not None else Path(config.data.path)
    if not args.tables_only:  # tabulating reads the finished runs only
        _ensure_dataset(args, data)
    from dynflowdrive.io.outputs import claim_folder

    claim_folder(args.out, "ablate", args.overwrite, "the suite's tables and runs", legacy=("summary.json",),
                 writes=suite_files(args.suite))
    tables = ablate(args.suite, args.seeds, args.scale, data, args.out, pdm=not args.no_pdm,
                    progress=not args.quiet, extra=tuple(args.overrides), train=not args.tables_only,
                    only=tuple(args.only), config_dirs=tuple(args.config_dir), command=_command(args),
                    command_config=config)
    print(tables.read_text())
    print(f"tables: {tables}")
    return 0


def cmd_main(args: argparse.Namespace) -> int:
    """The main job: world, VAE, vanilla and DynFlowDrive trained and scored, a report with figures."""
    import time

    from dynflowdrive.experiments.main_job import main_job

    start = time.perf_counter()
    report = main_job(args.config, args.out, pdm=not args.no_pdm, progress=not args.quiet,
                      extra=tuple(args.overrides), runs=args.runs, overwrite=args.overwrite, command=_command(args))
    text = report.read_text()
    table = [line for line in text.splitlines() if line.startswith("|")][:6]
    print("\n".join(table))
    print(f"report: {report} ({(time.perf_counter() - start) / 60:.1f} min)")
    return 0


def _command(args: argparse.Namespace) -> str | None:
    """The command as given, every word shell-quoted (None when not run through :func:`main`)."""
    import shlex

    return shlex.join(["dynflowdrive", *args.argv]) if hasattr(args, "argv") else None


def _ensure_dataset(args: argparse.Namespace, root: Path) -> None:
    """Generate the config's synthetic world into ``root`` unless it is already there."""
    from dynflowdrive.data.synthetic.generate import ensure_dataset, is_generated

    config = _config(args)
    if not is_generated(root, config.world, config.seed):
        print(f"generating the synthetic world into {root} (once; later runs reuse it)")
    ensure_dataset(root, config.world, config.seed, progress=not args.quiet)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    from dynflowdrive.compose import GROUPS, options  # the option lists: the files of the package's groups
    from dynflowdrive.experiments.suites import SUITES

    parser = Parser(prog="dynflowdrive", description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--version", action="version", version=f"dynflowdrive {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    def config_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", type=Path, default=None,
                       help="a YAML file merged over the composed groups (a run's config.yaml reproduces the run)")
        p.add_argument("--config-dir", type=Path, action="append", default=[], metavar="DIR",
                       help="a folder of your own group files (DIR/world_model/NAME.yaml), searched after the "
                       "package's")
        p.add_argument("overrides", nargs="*", default=[], metavar="GROUP=NAME|section.key=value",
                       help=f"pick a group file ({', '.join(GROUPS)}; e.g. experiment=dynflowdrive "
                       "scale=trunk_mlp) or set one value (train.lr=1e-3)")

    def episode_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--data", type=Path, default=None, help="synthetic dataset (default: data.path of the config)")
        p.add_argument("--scenes", type=POSITIVE, default=None, help="only the split's first N scenes (default: all)")
        p.add_argument("--seconds", type=_positive_seconds, default=20.0, help="time limit of an episode (default 20)")

    p = sub.add_parser("generate", help="generate the synthetic driving world")
    p.add_argument("--out", type=Path, default=None, help="dataset folder (default: data.path of the config)")
    config_args(p)
    p.add_argument("--seed", type=NONNEGATIVE, default=None, help="dataset seed (default: the config's seed)")
    p.add_argument("--train-scenes", type=NONNEGATIVE, default=None)
    p.add_argument("--val-scenes", type=NONNEGATIVE, default=None)
    p.add_argument("--test-scenes", type=NONNEGATIVE, default=None)
    p.add_argument("--workers", type=POSITIVE, default=None, help="parallel processes")
    p.add_argument("--force", action="store_true", help="regenerate even if the folder holds this dataset")
    p.add_argument("--overwrite", action="store_true",
                   help="write --out even when it holds another dataset (the files its manifest lists are "
                   "replaced) or files dynflowdrive did not make (kept)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("inspect", help="statistics and a contact sheet of a dataset")
    config_args(p)
    p.add_argument("--data", type=Path, default=None, help="dataset folder (default: data.path of the config)")
    p.add_argument("--png", type=Path, default=None, help="contact sheet path (default: DATA/inspect.png)")
    p.add_argument("--sample", type=NONNEGATIVE, default=None, help="index of the train sample to show")
    p.add_argument("--overwrite", action="store_true", help="replace a --png file dynflowdrive did not write")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("train", help="train a planner (Lightning)")
    config_args(p)
    p.add_argument("--out", type=Path, required=True, help="run folder, e.g. runs/NAME")
    p.add_argument("--prepared", type=Path, default=Path("runs/prepared"), help="where a scale's prerequisites "
                   "(scale trunk's donor, trunk_mlp's ego-status MLP) are trained once or read (default "
                   "runs/prepared; an `ablate --out` folder reuses the suite's)")
    p.add_argument("--data", type=Path, default=None, help="dataset folder (default: data.path of the config)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from checkpoints/resume.safetensors (weights, optimiser, "
                        "schedule, RNG states, data position); without --config and GROUP=NAME words, with the "
                        "run's config.yaml (section.key words over it) and, without --data, its data")
    p.add_argument("--overwrite", action="store_true",
                   help="start anew in an --out that holds a run (the files its run.json lists are removed, "
                        "nothing else) or other files (kept)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="open-loop metrics and PDM score of a checkpoint or a reference planner")
    config_args(p)
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--planner", choices=PLANNERS, default="model")
    p.add_argument("--data", type=Path, default=None, help="dataset folder (default: data.path of the config)")
    p.add_argument("--split", default="val")
    p.add_argument("--out", type=Path, default=None, help="metrics JSON")
    p.add_argument("--save-predictions", type=Path, default=None, help=".npz of predictions and GT")
    p.add_argument("--batch-size", type=POSITIVE, default=32)
    p.add_argument("--no-pdm", action="store_true", help="skip the closed-loop PDM score (about 60 ms a sample)")
    p.add_argument("--modes", action="store_true", help="also score every mode of the planner: the chosen mode's "
                   "PDMS against the best mode's, the gap the choice leaves (about 6x the PDM score's time)")
    p.add_argument("--overwrite", action="store_true", help="replace --out / --save-predictions files that "
                   "dynflowdrive did not write")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("anchors", help="k-means anchor trajectories of a dataset")
    config_args(p)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--modes", type=POSITIVE, required=True, help="anchors per command (or in all, with --global)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--global", dest="global_anchors", action="store_true", help="one set for all commands")
    p.add_argument("--seed", type=NONNEGATIVE, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace an --out file dynflowdrive did not write")
    p.set_defaults(func=cmd_anchors)

    p = sub.add_parser("pretrain-vae", help="pretrain the small world VAE on a dataset's images")
    config_args(p)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--overwrite", action="store_true", help="write into an --out folder dynflowdrive did not make")
    p.set_defaults(func=cmd_pretrain_vae)

    p = sub.add_parser("train-ego-mlp", help="fit the ego-status MLP reference row")
    config_args(p)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--recipe", choices=("tuned", "v1"), default="tuned",
                   help="tuned: 6,000 steps of 256, cosine lr, standardised inputs (chosen on val); "
                        "v1: 2,000 steps of 64, the recipe of results written before it")
    p.add_argument("--steps", type=POSITIVE, default=None, help="the recipe's number of steps, changed")
    p.add_argument("--overwrite", action="store_true", help="write into an --out folder dynflowdrive did not make")
    p.set_defaults(func=cmd_train_ego_mlp)

    p = sub.add_parser("prepare-nuscenes", help="cache nuScenes (needs the [nuscenes] extra)")
    config_args(p)
    p.add_argument("--dataroot", type=Path, required=True)
    p.add_argument("--version", default="v1.0-trainval")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--workers", type=POSITIVE, default=1)
    p.add_argument("--splits", nargs="+", default=None, metavar="SPLIT",
                   help="official splits to cache (default: every split with scenes present)")
    p.add_argument("--overwrite", action="store_true", help="write into an --out folder that is not a cache")
    p.set_defaults(func=cmd_prepare_nuscenes)

    p = sub.add_parser("export-nuscenes", help="write a synthetic dataset in the nuScenes v1.0 format")
    p.add_argument("--data", type=Path, required=True, help="synthetic dataset folder")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--version", default="v1.0-trainval")
    p.add_argument("--overwrite", action="store_true", help="write into an --out folder that is not an export "
                   "(its files are kept)")
    p.set_defaults(func=cmd_export_nuscenes)

    p = sub.add_parser("visualize", help="BEV, camera and flow-diagnostic PNGs of a checkpoint's plans")
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True, help="synthetic dataset folder")
    p.add_argument("--out", type=Path, required=True, help="folder for the PNGs and index.md")
    p.add_argument("--samples", type=POSITIVE, default=8, help="samples spread evenly over the split")
    p.add_argument("--split", default="val")
    p.add_argument("--overwrite", action="store_true", help="write into an --out folder dynflowdrive did not make "
                   "(nothing there is deleted)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_visualize)

    p = sub.add_parser("world-health", help="whether a run's flow world model can steer the selection: latent "
                       "change, rollout skill, counterfactual ranking, mode spreads, safety AUROC, n* changes")
    p.add_argument("--checkpoint", type=Path, required=True,
                   help="a flow run's checkpoint (beside its NAME.world.safetensors)")
    p.add_argument("--data", type=Path, required=True, help="synthetic dataset folder")
    p.add_argument("--split", default="val")
    p.add_argument("--out", type=Path, default=None, help="JSON of the figures")
    p.add_argument("--batch-size", type=POSITIVE, default=16)
    p.add_argument("--limit", type=POSITIVE, default=None, help="only the split's first N samples")
    p.add_argument("--rendered", type=int, default=0, choices=range(10), metavar="A",
                   help="also render the futures of A alternative trajectories per sample (1-9) and report "
                   "rendered_ranking: each trajectory's rollout against its own future (default 0: none)")
    # a probe of the ranking study, experimental (docs/configs.md)
    p.add_argument("--perturbation-oracle", action="store_true",
                   help="also render the future of every perturbation of counterfactual_ranking and report "
                   "perturbation_oracle: per kind, the ranking had the field predicted the rendered effect")
    p.add_argument("--selection-sweep", action="store_true",
                   help="also report selection_sweep: how often n* leaves the L2-closest mode, and how safe it is "
                   "then, for a grid of the criterion's weights (lambda_rec, lambda_theta) on the same modes; "
                   "tune them on val, never on test")
    p.add_argument("--overwrite", action="store_true", help="replace an --out file dynflowdrive did not write")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_world_health)

    p = sub.add_parser("drive", help="drive a planner in the loop in the synthetic world: cameras rendered where the "
                       "car is, traffic that reacts to it; route completion, infractions, a driving score")
    config_args(p)
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--planner", choices=PLANNERS, default="model")
    episode_args(p)
    p.add_argument("--split", default="test")
    p.add_argument("--start-keyframe", type=POSITIVE, default=1, help="the key frame episodes start from (default 1)")
    p.add_argument("--traffic", choices=("reactive", "log"), default="reactive",
                   help="reactive: the world's road users react to the ego; log: the log is replayed")
    p.add_argument("--out", type=Path, default=None, help="episodes and summary (default runs/drive/PLANNER-TRAFFIC)")
    p.add_argument("--video", action="store_true", help="a GIF per episode: bird's-eye view and front camera")
    p.add_argument("--overwrite", action="store_true", help="write into an --out folder dynflowdrive did not make "
                   "(nothing there is deleted)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_drive)

    p = sub.add_parser("closed-loop", help="the closed-loop reference rows (resumable): expert, constant velocity, "
                       "ego MLP and the seed runs of vanilla and DynFlowDrive, in log and reactive traffic")
    config_args(p)
    p.add_argument("--runs", type=Path, default=Path("runs/main/runs"), help="the seed runs, RUNS/VARIANT/seedN "
                   "(default runs/main/runs)")
    p.add_argument("--ego-mlp", type=Path, default=None,
                   help=f"the ego-status MLP's weights (`dynflowdrive train-ego-mlp`; default {EGO_MLP}, its row "
                   "left out where that does not exist)")
    episode_args(p)
    p.add_argument("--seeds", type=POSITIVE, default=3, help="seeds of each trained row (default 3)")
    p.add_argument("--videos", type=NONNEGATIVE, default=3, help="GIFs of the first N episodes of a few rows")
    p.add_argument("--out", type=Path, default=Path("runs/closed_loop"), help="the episodes (default runs/closed_loop)")
    p.add_argument("--results", type=Path, default=None, help="closed_loop.md, .json and the GIFs (default: --out)")
    p.add_argument("--overwrite", action="store_true", help="write into folders dynflowdrive did not make "
                   "(nothing there is deleted)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_closed_loop)

    p = sub.add_parser("main", help="the main job: generate, pretrain the VAE, train and score vanilla and "
                       "DynFlowDrive, write a report (minutes on a CPU; the report states the duration and the "
                       "machine)")
    config_args(p)
    p.add_argument("--out", type=Path, default=Path("runs/main"), help="report, figures and the two runs")
    p.add_argument("--runs", type=Path, default=None, help="where the runs live (default OUT/runs); a suite's "
                   "results/runs reuses its seed runs of the same config")
    p.add_argument("--no-pdm", action="store_true", help="skip the PDM score")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--overwrite", action="store_true", help="write into an --out folder dynflowdrive did not make "
                   "(nothing there is deleted)")
    p.set_defaults(func=cmd_main)

    p = sub.add_parser("ablate", help="the paper's ablation suite on the synthetic benchmark (resumable)")
    config_args(p)
    p.add_argument("--suite", default="paper",
                   choices=tuple(SUITES),
                   help="paper: every table; components: the component ablation and the retuned baseline; "
                   "features: the paper's world-feature extractor against the latent grid; cost: the lean "
                   "world model against the default; health: the world-model switches with their world-health "
                   "figures (world_health.md); recommended: the recommended reading against vanilla, then its "
                   "component rows (run it with --scale long); live: the recommended reading with a velocity field "
                   "that reads the trajectory, one lever at a time (--scale long)")
    p.add_argument("--seeds", type=POSITIVE, default=3,
                   help="seeds 0..N-1 of every run (the paper suite's Tables 4 and 5 read at most 3)")
    p.add_argument("--scale", default="default", choices=tuple(options("scale")),
                   help="main: the default's budget with the main job's lighter world VAE; long: main's, 600 "
                   "steps (1.2 epochs instead of 0.6); converged: main's, 3,000 steps with the ego-status prior "
                   "(model.ego_prior), where five seeds agree to 0.01 m; route: converged with the planner reading "
                   "the route it predicts (model.route_input); trunk: the suite's budget, every run on the frozen "
                   "trunk of one route run (trained first into OUT/trunk), 2,000 steps, the refine stage and the "
                   "lean world model; trunk_mlp: trunk with every run's prior on the plan of a tuned ego-status MLP "
                   "(model.ego_prior_mlp, trained first into OUT/ego_mlp)")
    p.add_argument("--data", type=Path, default=None, help="synthetic dataset (default: the config's data.path; "
                   "generated if missing)")
    p.add_argument("--out", type=Path, default=Path("runs/ablate"), help="tables, figures and the runs (default "
                   "runs/ablate)")
    p.add_argument("--no-pdm", action="store_true", help="skip the PDM score")
    p.add_argument("--tables-only", action="store_true",
                   help="tabulate the finished runs; train nothing (without --no-pdm, a finished run whose PDM "
                        "score is missing or stale is scored first, about 1.5 min a run)")
    p.add_argument("--only", action="append", default=[], metavar="ROW",
                   help="train only this row (a variant key, e.g. dfd_live_cf_spread; repeat for more); the other "
                   "rows' finished runs are read")
    p.add_argument("--overwrite", action="store_true", help="write into an --out folder dynflowdrive did not make "
                   "(nothing there is deleted)")
    p.add_argument("--threads", type=POSITIVE, default=None, help="torch threads (e.g. 1 per process when several "
                   "ablate processes share a suite; they split its runs between them)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_ablate)
    return parser


def parse_words(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parse ``argv``, taking the GROUP=NAME / section.key=value words on either side of the options (argparse
    alone takes one run of positional words); anything else left over is a usage error."""
    args, rest = parser.parse_known_args(argv)
    words = [word for word in rest if "=" in word and not word.startswith("-")]
    unknown = [word for word in rest if word not in words]
    if unknown or (words and not hasattr(args, "overrides")):
        parser.error(f"unrecognized arguments: {' '.join(unknown or words)}")
    if words:
        args.overrides = [*args.overrides, *words]
    return args


class Parser(argparse.ArgumentParser):
    """argparse with its usage errors on one line (status 2), like every other error of the command."""

    def error(self, message: str) -> NoReturn:
        """Print ``error: <message> (see <prog> --help)`` and exit 2."""
        self.exit(2, f"error: {message} (see `{self.prog} --help`)\n")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script.

    A :class:`~dynflowdrive.errors.UserError` (a config field, a data folder, a checkpoint, an output path)
    and an operating-system error about a named path (permission denied, disk full) print one line and
    return 2; Ctrl-C prints one line and returns 130; anything else is a fault of the package and keeps its
    traceback.
    """
    parser = build_parser()
    try:
        args = parse_words(parser, argv)
    except SystemExit as done:  # --help, --version, or a usage error (already printed on one line)
        return int(done.code or 0)
    if args.command is None:
        parser.print_help()
        return 0
    args.argv = list(sys.argv[1:] if argv is None else argv)  # the command as given, for the tables it writes
    try:
        return args.func(args)
    except KeyboardInterrupt as interrupt:  # Interrupted says what to do next
        print(str(interrupt) or "interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0
    except (UserError, OSError) as error:
        if args.debug or not (isinstance(error, UserError) or error.filename is not None):
            raise
        print(f"error: {one_line(error) if isinstance(error, UserError) else os_error_line(error, args)}",
              file=sys.stderr)
        return 2


OUTPUTS = ("out", "results", "png", "save_predictions", "prepared")  # the options that name what is written


def os_error_line(error: OSError, args: argparse.Namespace) -> str:
    """An operating-system error about a path on one line: the option that named the path (or the path), what
    the system said, and what was expected there."""
    path = Path(error.filename)
    option = _option_of(path, args)
    reason = (error.strerror or str(error)).lower()
    if isinstance(error, IsADirectoryError):
        expected = "a file was expected there, not a folder"
    elif isinstance(error, NotADirectoryError):
        expected = "a folder was expected there, and a part of the path is a file"
    elif option is not None and option[0] in OUTPUTS:
        expected = "a path where dynflowdrive can create and write files was expected"
    else:
        expected = "an existing, readable file or folder was expected"
    if option is None:
        return f"{path}: {reason}; {expected}"
    name, given = option
    return f"--{name.replace('_', '-')} {given}: {reason}{'' if path == given else f' ({path})'}; {expected}"


def _option_of(path: Path, args: argparse.Namespace) -> tuple[str, Path] | None:
    """(the argument, its path) whose path ``path`` is, lies in, stands beside (its lock or staging file) or
    holds (a folder the path needs)."""
    given = [(name, Path(v)) for name, value in vars(args).items() if name != "argv"
             for v in (value if isinstance(value, list) else [value]) if isinstance(v, Path)]
    for test in (lambda v: path == v, lambda v: v in path.parents,
                 lambda v: path.parent == v.parent and v.name in path.name, lambda v: path in v.parents):
        found = [(name, v) for name, v in given if test(v)]
        if found:
            return found[0]
    return None


def one_line(error: BaseException) -> str:
    """The error's message on one line; for an error re-raised from a DataLoader worker (whose message is
    the worker's traceback), the original error's own message."""
    text = str(error).strip()
    if "Original Traceback" in text:
        last = text.splitlines()[-1]  # "dynflowdrive.data.store.DatasetError: <message>"
        text = last.split(": ", 1)[1] if ": " in last else last
    return " ".join(line.strip() for line in text.splitlines() if line.strip())


if __name__ == "__main__":
    sys.exit(main())
