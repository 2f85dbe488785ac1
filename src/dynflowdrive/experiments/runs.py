"""Running a suite: one run's training, scoring and world-health figures, resumable and shared through locks."""

from __future__ import annotations

import json
import logging
import shlex
import time
import warnings
from contextlib import contextmanager, nullcontext
from pathlib import Path

from dynflowdrive.compose import compose
from dynflowdrive.config import Config, config_to_dict
from dynflowdrive.errors import UserError
from dynflowdrive.experiments.reports import config_name, write_command_config, write_health_table, write_results
from dynflowdrive.experiments.suites import (
    DEFAULT_REGULARISER,
    HEALTH_RENDERED,
    HEALTH_SAMPLES,
    HEALTH_SUITES,
    SUITES,
    Variant,
    compose_run,
    run_config,
    suite_variants,
    variant_seeds,
)
from dynflowdrive.io.files import atomic_write_text
from dynflowdrive.io.outputs import record_files
from dynflowdrive.metrics.pdm_sim import VelocityRegulariser


def ensure_vae(config: Config, data_root: Path, progress: bool = True) -> None:
    """Pretrain the world VAE into ``world_model.vae_path`` unless a VAE is already there (or none is used).

    Raises:
        ValueError: the folder holds a VAE this package pretrained with another ``vae`` section.
    """
    path = config.world_model.vae_path
    if config.world_model.kind == "none" or config.world_model.features == "scene" or not path:
        return
    from dynflowdrive.train.pretrain_vae import METRICS_NAME, pretrain_vae

    if (Path(path) / "config.json").is_file():
        record = Path(path) / METRICS_NAME
        wanted = config_to_dict(config.vae)
        if record.is_file():
            found = json.loads(record.read_text()).get("vae", wanted)
            architecture = ("block_out_channels", "layers_per_block", "latent_channels", "norm_num_groups",
                            "mid_block_attention")
            if any(found.get(key) != wanted[key] for key in architecture):
                raise UserError(f"{record}: the VAE there was pretrained with block_out_channels "
                                 f"{found.get('block_out_channels')}, the config asks for "
                                 f"{wanted['block_out_channels']}; point world_model.vae_path at another folder")
        return
    if progress:
        print(f"pretraining the world VAE on {data_root} into {path}")
    pretrain_vae(data_root, path, config.vae, seed=config.seed, progress=progress)


@contextmanager
def quiet_lightning(quiet: bool):
    """Silence Lightning's per-run banners (accelerator, tips) while many runs go by under one progress bar."""
    logger = logging.getLogger("lightning.pytorch")
    level = logger.level
    if quiet:
        logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            if quiet:
                warnings.filterwarnings("ignore", module="lightning")
            yield
    finally:
        logger.setLevel(level)


def check_same_config(out: Path, record: dict, config: Config) -> None:
    """Refuse to reuse a finished run whose resolved config (its checkpoint's sidecar) is another one, whose
    weights are not the ones its metrics were computed from, or whose files (the VAE, the trunk donor, the
    ego-status MLP, ...) are not those ``config`` names now.

    The stored config is read with today's defaults filled in, so a switch added since the run was made
    counts as its default, which is what the run used. The ``pdm`` section (how to score), ``data.path`` and
    ``data.workers`` (where the data lie, how they are read) and ``world.test_scenes`` (how many scenes the
    world holds out for the final tables, which a run never reads) are left out
    (``train/bound_files.py``, ``UNBOUND_FIELDS``).
    """
    from dynflowdrive.config import config_from_dict
    from dynflowdrive.io.files import sha256
    from dynflowdrive.train.bound_files import check_named_files, config_differences

    weights = Path(record["checkpoint"])
    sidecar = weights.with_suffix(".json")
    if not sidecar.is_file():
        raise UserError(f"{out}: finished run without its checkpoint record {sidecar}; remove the folder to redo it")
    stored = json.loads(sidecar.read_text())
    keys = config_differences(config_from_dict(stored["config"]), config)
    if keys:
        raise UserError(f"{out}: holds a run of another config (differs in {', '.join(keys[:4])}); "
                         "remove it or write elsewhere")
    found = sha256(weights) if weights.is_file() else "missing"
    if record.get("checkpoint_sha256", found) != found:
        raise UserError(f"{out / 'metrics.json'}: was computed from other weights than {weights} holds now (SHA-256 "
                        f"{found[:12]}, recorded {record['checkpoint_sha256'][:12]}); remove it to score them again")
    check_named_files(stored, config, sidecar, f"reusing the finished run in {out}")


def evaluate_run(weights: Path, data_root: Path, split: str, pdm: bool,
                 regulariser: VelocityRegulariser = DEFAULT_REGULARISER) -> dict:
    """Open-loop (and, with ``pdm``, closed-loop) metrics of a checkpoint on one split.

    ``regulariser`` is the scoring's velocity fit: the suite's or the main job's config decides how to score,
    not the checkpoint (a run trained before a scoring change is scored as today).
    """
    from dynflowdrive.data.loader import make_loader
    from dynflowdrive.data.sources import open_split
    from dynflowdrive.data.synthetic.logs import pdm_logs
    from dynflowdrive.evaluation.evaluate import evaluate_open_loop
    from dynflowdrive.train.checkpoint import load_planner

    planner, config = load_planner(weights)
    dataset = open_split(config, split, data_root)
    logs = pdm_logs(dataset, regulariser)[0] if pdm else None
    loader = make_loader(dataset, 32, shuffle=False, workers=min(2, config.data.workers))
    return evaluate_open_loop(loader, planner.plan, progress=False, closed_loop=logs)


def run_one(variant: Variant | str, seed: int, scale: str, data_root: Path, out: Path, pdm: bool = True,
            extra: tuple[str, ...] = (), progress: bool = False, config_dirs: tuple[Path, ...] = ()) -> dict:
    """Train and score one run in ``out``. It resumes: an existing ``metrics.json`` is returned as is, and an
    interrupted training continues from its resume state (its train_seconds then count the last part only)."""
    from dynflowdrive.data.sources import open_split
    from dynflowdrive.train.loop import train

    key = variant.key if isinstance(variant, Variant) else variant
    config = run_config(key, scale, seed, extra=(*data_rig(data_root), *extra), config_dirs=config_dirs)
    done = out / "metrics.json"
    if done.is_file():
        record = json.loads(done.read_text())
        check_same_config(out, record, config)
        return rescored(record, data_root, config, done) if pdm else record
    from dynflowdrive.data.store import read_manifest

    if "test" not in read_manifest(data_root)["splits"]:
        raise UserError(f"{data_root}: no test split; generate the world with world.test_scenes > 0 "
                         "(the package's world/synthetic.yaml has 20)")
    ensure_vae(config, data_root, progress)
    from dynflowdrive.train.resume import RESUME_FILE

    # an interrupted run goes on from its resume state; a run killed before its first one starts anew
    resume = (out / "checkpoints" / RESUME_FILE).is_file()
    start = time.perf_counter()
    with quiet_lightning(not progress):
        weights = train(config, out, open_split(config, "train", data_root), verbose=progress,
                        resume=resume, overwrite=not resume)
    trained = time.perf_counter() - start
    from dynflowdrive.io.files import sha256

    record = {"variant": key, "seed": seed, "scale": scale, "train_seconds": round(trained, 1),
              "checkpoint": str(weights), "checkpoint_sha256": sha256(weights)}
    for split in ("val", "test"):
        metrics = evaluate_run(weights, data_root, split, pdm, config.pdm.velocity_regulariser)
        record[split] = {"l2_avg": metrics["open_loop"]["vad"]["l2_avg"],
                         "collision_avg": metrics["open_loop"]["vad"]["collision_avg"],
                         "samples": metrics["samples"], **pdm_fields(metrics)}
    record["seconds"] = round(time.perf_counter() - start, 1)
    atomic_write_text(done, json.dumps(record, indent=1))
    record_files(out, "ablate", {done.name: "run_metrics"})  # its kind, in the run folder's marker (io.kinds)
    return record


def data_rig(data_root: Path) -> tuple[str, ...]:
    """The camera rig of a generated world as overrides, so that a run's ``world`` section describes the
    cameras it is trained on (the grid world latent has a token per camera); () for data without a manifest
    world (nuScenes)."""
    from dynflowdrive.data.store import read_manifest

    world = read_manifest(data_root).get("world") if (Path(data_root) / "manifest.json").is_file() else None
    if not world:
        return ()
    return (f"world.cameras={world['cameras']}", f"world.num_cameras={world['num_cameras']}")


def pdm_fields(metrics: dict) -> dict:
    """The PDMS of a split's metrics, its sub-scores (0-100) and what it was computed with ({} when it was not
    scored)."""
    from dynflowdrive.metrics.closed_loop import SCORE_NAMES

    if "closed_loop" not in metrics:
        return {}
    closed = metrics["closed_loop"]
    return {"pdms": closed["pdms"], "pdm_scorer": closed["scorer"],
            "pdm_subscores": {key: closed[key] for key in SCORE_NAMES if key in closed and key != "pdms"}}


def rescored(record: dict, data_root: Path, config: Config, done: Path) -> dict:
    """A finished run's record whose PDMS was computed by another scorer (or not at all), scored again
    without training and written back; the record as it is when its PDMS is current."""
    from dynflowdrive.metrics.closed_loop import scorer_id

    current = scorer_id(config.pdm.velocity_regulariser)
    if all(record[split].get("pdm_scorer") == current for split in ("val", "test")):
        return record
    record = dict(record)
    for split in ("val", "test"):
        metrics = evaluate_run(Path(record["checkpoint"]), data_root, split, True, config.pdm.velocity_regulariser)
        record[split] = {**record[split], **pdm_fields(metrics)}
    atomic_write_text(done, json.dumps(record, indent=1))
    return record


@contextmanager
def run_lock(folder: Path):
    """Whether this process may work on the run in ``folder``, held for the block: ``io.outputs.try_lock`` on
    ``folder/.lock``, which the kernel frees when its holder dies. Several `ablate` processes (one thread each) can
    share a suite; a run another one holds, training it or computing a finished run's world-health figures, is
    busy."""
    from dynflowdrive.io.outputs import try_lock

    folder.mkdir(parents=True, exist_ok=True)
    with try_lock(folder / ".lock") as holder:
        yield holder is None


def prepared_overrides(prepare: dict, data_root: Path, out: Path, progress: bool,
                       config_dirs: tuple[Path, ...] = ()) -> tuple[str, ...]:
    """What a scale's ``prepare`` section needs, built (or read) once in the suite folder ``out``, as overrides:
    ``trunk`` trains the trunk donor in ``out/trunk`` (every run takes over its frozen trunk and shares the
    feature cache ``out/trunk_cache``); ``ego_mlp`` trains the tuned ego-status MLP in ``out/ego_mlp`` (every
    run's prior starts from its plan). () when the scale prepares nothing."""
    extra: tuple[str, ...] = ()
    if "trunk" in prepare:
        extra += trunk_overrides(prepare["trunk"], data_root, out, progress, config_dirs)
    if "ego_mlp" in prepare:
        extra += mlp_prior_overrides(prepare["ego_mlp"], data_root, out, progress, config_dirs)
    return extra


def trunk_overrides(donor: dict, data_root: Path, out: Path, progress: bool,
                    config_dirs: tuple[Path, ...] = ()) -> tuple[str, ...]:
    """Train (or read) the suite's trunk donor (vanilla at ``donor["scale"]``, seed ``donor["seed"]``) in
    ``out/trunk`` and return the overrides that give every run its frozen trunk and the suite's feature cache."""
    donor_scale, donor_seed = donor["scale"], int(donor["seed"])
    folder = out / "trunk" / f"seed{donor_seed}"
    finished = (folder / "metrics.json").is_file()  # read as is, by any number of processes at once
    with nullcontext(True) if finished else run_lock(folder) as mine:
        if not mine:
            raise UserError(f"{folder}: another `ablate` process trains the suite's trunk; rerun when it is done")
        if progress and not (folder / "metrics.json").is_file():
            print(f"training the suite's trunk (vanilla, scale {donor_scale}, seed {donor_seed}) in {folder}")
        record = run_one("vanilla", donor_seed, donor_scale, data_root, folder, pdm=False, config_dirs=config_dirs)
    return f"model.trunk={record['checkpoint']}", f"model.trunk_cache_dir={out / 'trunk_cache'}"


def mlp_prior_overrides(mlp: dict, data_root: Path, out: Path, progress: bool,
                        config_dirs: tuple[Path, ...] = ()) -> tuple[str, ...]:
    """Train (or read) the suite's ego-status MLP (recipe ``mlp["recipe"]``, seed ``mlp["seed"]``, on the inputs
    of vanilla at ``mlp["scale"]``) in ``out/ego_mlp`` and return the override that puts every run's prior on it."""
    from dynflowdrive.model.ego_mlp import RECIPES, train_ego_mlp_on

    seed, recipe = int(mlp["seed"]), mlp.get("recipe", "tuned")
    folder = out / "ego_mlp" / f"seed{seed}"
    weights = folder / "ego_mlp.safetensors"
    finished = weights.with_suffix(".json").is_file()  # the sidecar is written last
    with nullcontext(True) if finished else run_lock(folder) as mine:
        if not mine:
            raise UserError(f"{folder}: another `ablate` process trains the suite's ego-status MLP; rerun when it "
                            "is done")
        if not finished:
            if progress:
                print(f"training the suite's ego-status MLP (recipe {recipe}, seed {seed}) in {folder}")
            config = run_config("vanilla", mlp["scale"], seed, extra=data_rig(data_root), config_dirs=config_dirs)
            train_ego_mlp_on(config, data_root, folder, RECIPES[recipe])
    return (f"model.ego_prior_mlp={weights}",)


def ablate(suite: str, seeds: int, scale: str, data_root: str | Path, out: str | Path, pdm: bool = True,
           progress: bool = True, extra: tuple[str, ...] = (), train: bool = True,
           only: tuple[str, ...] = (), config_dirs: tuple[Path, ...] = (), command: str | None = None,
           command_config: Config | None = None) -> Path:
    """Run (or resume) every run of a suite and write its tables; returns ``out/tables.md``.

    With ``train`` false only the finished runs are read and tabulated (nothing is trained). With ``only`` (variant
    keys of the suite) only those rows train; the other rows' finished runs are read. The tables name
    ``command`` (every word as given; by default the call's own words) and beside them
    ``tables.config.yaml`` holds ``command_config``, the resolved config of the command's ``--config`` and
    words (by default of ``extra``).
    """
    from tqdm import tqdm

    if suite not in SUITES:
        raise UserError(f"unknown suite {suite!r}; valid: {', '.join(SUITES)}")
    tables, out, data_root = SUITES[suite], Path(out), Path(data_root)
    if command is None:
        command = shlex.join(["dynflowdrive", "ablate", "--suite", suite, "--seeds", str(seeds), "--scale", scale,
                              "--data", str(data_root), "--out", str(out), *([] if pdm else ["--no-pdm"]),
                              *([] if train else ["--tables-only"]),
                              *(word for key in only for word in ("--only", key)),
                              *(word for folder in config_dirs for word in ("--config-dir", str(folder))), *extra])
    if command_config is None:
        command_config = compose(list(extra), config_dirs=config_dirs).config
    prepare = compose_run("vanilla", scale, 0, extra, config_dirs).prepare
    extra = (*extra, *prepared_overrides(prepare, data_root, out, progress, config_dirs))
    # seed 0 of everything first, then the other seeds of the first (headline) table, then the rest: an
    # interrupted suite has every row, and seed noise where it matters most
    keys, headline, counts = suite_variants(tables), suite_variants(tables[:1]), variant_seeds(tables, seeds)
    unknown = [key for key in only if key not in keys]
    if unknown:
        raise UserError(f"--only {', '.join(unknown)}: not a row of suite {suite!r}; its rows: {', '.join(keys)}")
    jobs = [(key, 0) for key in keys]
    jobs += [(key, seed) for seed in range(1, seeds) for key in headline if seed < counts[key]]
    jobs += [(key, seed) for seed in range(1, seeds) for key in keys if key not in headline and seed < counts[key]]
    results: dict[str, list[dict]] = {}
    start = time.perf_counter()
    bar = tqdm(jobs, desc=f"ablate {suite}", unit="run", disable=not progress)
    busy = []
    for key, seed in bar:
        bar.set_postfix_str(f"{key} seed {seed}")
        folder = out / "runs" / key / f"seed{seed}"
        trains = train and (not only or key in only)
        if not trains and not (folder / "metrics.json").is_file():
            continue
        with run_lock(folder) as mine:
            if not mine:  # another `ablate` process is training it: its result is read next time
                busy.append(f"{key}/seed{seed}")
                continue
            record = run_one(key, seed, scale, data_root, folder, pdm, extra, config_dirs=config_dirs)
            if suite in HEALTH_SUITES:
                record = {**record, "world_health": run_health(record, data_root, folder)}
        results.setdefault(key, []).append(record)
    if busy:
        print(f"left to other ablate processes (rerun the command to read them): {', '.join(busy)}")
    wall = time.perf_counter() - start
    trained = sum(r["seconds"] for runs in results.values() for r in runs)
    missing = len(jobs) - sum(len(runs) for runs in results.values())
    config_file = out / config_name(suite)
    note = (f"**{missing} of the {len(jobs)} runs are not finished yet**: rows show the seeds they have.\n\n"
            if missing else "")
    header = (f"# Ablation suite `{suite}` — scale `{scale}`, {seeds} seeds\n\n{note}"
              f"Data: `{data_root}`. Runs: {len(jobs)}; their own time {trained / 60:.1f} min "
              f"(this invocation {wall / 60:.1f} min; finished runs are read, not redone).\n"
              f"Command: `{command}`\n"
              f"Its resolved config: `{config_file.name}` (the data and world the suite reads; each run composes "
              "experiment=ROW scale=SCALE seed=S and the command's words, its own config in "
              "`runs/ROW/seedS/config.yaml`).\n")
    write_command_config(config_file, command, command_config, "the data and world the suite reads; each run "
                         "composes experiment=ROW scale=SCALE seed=S and the command's words")
    if suite in HEALTH_SUITES:
        write_health_table(out, results, HEALTH_SUITES[suite], suite)
    return write_results(out, tables, results, header, suite)


def run_health(record: dict, data_root: Path, folder: Path) -> dict | None:
    """A flow run's world-health figures on the first HEALTH_SAMPLES val samples, kept in its folder."""
    from dynflowdrive.evaluation.world_health import can_render, world_health_of_checkpoint, write_world_health
    from dynflowdrive.train.checkpoint import checkpoint_record, world_weights_path

    path = folder / "world_health.json"
    if path.is_file():
        return json.loads(path.read_text())
    checkpoint = Path(record["checkpoint"])
    if not world_weights_path(checkpoint).is_file():
        return None  # no flow world model (vanilla)
    world = checkpoint_record(checkpoint)["config"]["world_model"]
    readable = can_render(world["features"], world.get("target_queries", "current"))
    health = world_health_of_checkpoint(checkpoint, data_root, "val", limit=HEALTH_SAMPLES, progress=False,
                                        rendered=HEALTH_RENDERED if readable else 0)
    write_world_health(health, path)
    return json.loads(path.read_text())
