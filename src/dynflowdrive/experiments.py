"""The paper's ablations on the synthetic benchmark (`dynflowdrive ablate`) and the runs they are made of.

A *variant* is a variant config plus overrides (configs/*.yaml); a *run* is one variant at one seed and
scale, trained with :func:`dynflowdrive.train.loop.train` and scored on the val and test splits with the
open-loop metrics (VAD protocol) and the PDM score. Runs resume: a run whose ``metrics.json`` exists is
read, not redone. A suite's tables report mean ± std over seeds of the *test* split (never tuned on);
the retuned vanilla baseline picks its learning rate on *val*.

All variants run in the ◇ setting (ego status on, ``SETTING``): a single frame of the synthetic world does
not show the ego speed, and without it no planner beats constant velocity (see docs/experiments.md).
"""

from __future__ import annotations

import json
import logging
import math
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynflowdrive.config import Config, PdmConfig, config_to_dict, load_config
from dynflowdrive.data.store import atomic_write_text
from dynflowdrive.errors import UserError
from dynflowdrive.metrics.pdm_sim import VelocityRegulariser

SETTING = ("model.ego_status=true",)
# Steps of every run and the learning rate of every variant (the CPU-budget stand-in for the paper's
# 12 epochs at 1e-4; the retuned baseline searches around it).
SCALES: dict[str, tuple[str, ...]] = {
    "default": ("train.max_steps=300", "train.lr=5e-4", "train.warmup_steps=30", "train.batch_size=8",
                "train.max_epochs=1000", "train.val_every=1000", "world_model.cache_latents=true"),
    "small": ("train.max_steps=30", "train.lr=1e-3", "train.warmup_steps=5", "train.batch_size=4",
              "train.max_epochs=1000", "train.val_every=1000", "world_model.cache_latents=true",
              "model.width=32", "model.scene_queries=4", "model.heads=2", "model.feedforward=64",
              "model.encoder_layers=1", "model.decoder_layers=1", "world_model.width=32", "world_model.heads=2",
              "world_model.feedforward=64", "world_model.layers=1", "data.workers=0"),
}
# The main job's two runs: the suite's training budget, with a lighter world VAE (a quarter of the default's
# convolution width squared: pretraining and encoding every training frame fit the job's 15 minutes) kept
# in a folder of its own so the suite's VAE is never replaced by it.
SCALES["main"] = (*SCALES["default"], "vae.block_out_channels=[16,32]", "vae.norm_num_groups=16",
                  "world_model.vae_path=runs/vae_main")
# The budget past the planner's first epoch: 600 steps of 8 are 1.2 passes over the 4,000 train key frames
# (the default's 300 are 0.6 of one), with the main job's VAE and latent cache
SCALES["long"] = (*SCALES["main"], "train.max_steps=600")
# The world-model switches of the recommended reading (configs/dynflowdrive.yaml against dynflowdrive_paper.yaml)
RECOMMENDED = ("world_model.features=grid", "world_model.loss_modes=gt")
DEFAULT_REGULARISER = PdmConfig().velocity_regulariser
RETUNE_LR = (1.5e-4, 1.5e-3)  # with the scale's own lr: the vanilla planner's grid, chosen on val
COUNTERFACTUALS = 4  # counterfactual futures per key frame in the health suite (data/counterfactual.py)
# A velocity field that can read the trajectory (docs/world_model.md, the probes): the convolutional field on the
# finer 4 x 7 latent grid, trained as a deterministic flow from z_w(t) (alpha 0, the velocity target, the rollout's
# own start), then half of L_flow's samples at flow time 0, where the rollout starts
CONV_FIELD = ("world_model.field=conv", "world_model.grid=[4,7]", "world_model.alpha=0",
              "world_model.target=velocity")
LIVE = (*CONV_FIELD, "world_model.zero_time_share=0.5")
# A world model sized for the CPU default's small planner: a training step of 1.4x the vanilla one instead of
# 2.4x (bench/RESULTS.md); the "cost" suite measures what it does to accuracy
LEAN_WORLD_MODEL = ("world_model.width=64", "world_model.feedforward=128", "world_model.layers=1",
                    "world_model.latent_pool=4")


@dataclass(frozen=True)
class Variant:
    """One configuration of the suite: ``configs/<config>.yaml`` plus overrides."""

    key: str
    config: str
    overrides: tuple[str, ...] = ()


@dataclass(frozen=True)
class Table:
    """Rows (label, variant key), the paper's nuScenes numbers (L2 avg m, CR avg %) for orientation, and at
    most how many seeds the table reads (``max_seeds``; None: the suite's ``--seeds``)."""

    name: str
    title: str
    rows: tuple[tuple[str, str], ...]
    paper: dict[str, tuple[float, float]] = field(default_factory=dict)
    max_seeds: int | None = None

    def seeds(self, requested: int) -> int:
        """How many seeds (0 .. n-1) this table reads when the suite asks for ``requested``."""
        return requested if self.max_seeds is None else min(requested, self.max_seeds)


VARIANTS = {v.key: v for v in (
    Variant("vanilla", "vanilla"),
    Variant("static_wm", "static_wm"),
    Variant("dyn_wm", "dyn_wm"),
    Variant("ms_only", "ms_only"),
    Variant("dynflowdrive", "dynflowdrive_paper"),  # the paper's tables: its literal reading
    Variant("dyn_wm_scene", "dyn_wm_scene"),
    Variant("k1", "dynflowdrive_paper", ("world_model.num_steps=1",)),
    Variant("k3", "dynflowdrive_paper", ("world_model.num_steps=3",)),
    Variant("k10", "dynflowdrive_paper", ("world_model.num_steps=10",)),
    Variant("select_rec", "dynflowdrive_paper", ("selection.criterion=l2_rec",)),
    Variant("dyn_wm_grid", "dyn_wm", ("world_model.features=grid",)),
    Variant("dfd_grid", "dynflowdrive_paper", ("world_model.features=grid",)),
    Variant("dfd_winner", "dynflowdrive_paper", ("world_model.loss_modes=winner",)),
    Variant("dfd_grid_winner", "dynflowdrive_paper", ("world_model.features=grid",
                                                      "world_model.loss_modes=winner")),
    Variant("dfd_lean", "dynflowdrive_paper", LEAN_WORLD_MODEL),
    Variant("dfd_gt", "dynflowdrive_paper", ("world_model.loss_modes=gt",)),
    Variant("dfd_next", "dynflowdrive_paper", ("world_model.target_queries=next",)),
    Variant("dfd_no_residual", "dynflowdrive_paper", ("world_model.query_residual=false",)),
    Variant("dfd_spread", "dynflowdrive_paper", ("selection.normalise=spread",)),
    Variant("dfd_anchor", "dynflowdrive_paper", ("world_model.rollout_start=anchor",)),
    Variant("dfd_grid_gt", "dynflowdrive_paper", RECOMMENDED),
    Variant("dfd_grid_gt_spread", "dynflowdrive_paper", (*RECOMMENDED, "selection.normalise=spread")),
    Variant("dfd_grid_cf", "dynflowdrive_paper", (*RECOMMENDED, f"world_model.counterfactuals={COUNTERFACTUALS}")),
    Variant("dfd_grid_cf_spread", "dynflowdrive_paper", (*RECOMMENDED, f"world_model.counterfactuals={COUNTERFACTUALS}",
                                                         "selection.normalise=spread")),
    # the recommended reading (configs/dynflowdrive.yaml) and its component rows: Dyn-WM and MS alone with it
    Variant("dfd_recommended", "dynflowdrive"),
    Variant("dyn_wm_recommended", "dyn_wm", RECOMMENDED),
    Variant("ms_recommended", "ms_only", RECOMMENDED),
    *(Variant(f"vanilla_lr{lr:g}", "vanilla", (f"train.lr={lr:g}",)) for lr in RETUNE_LR),
    # the live suite: the recommended reading with the convolutional field, then flow time 0, then the
    # counterfactual futures
    Variant("dfd_conv", "dynflowdrive", CONV_FIELD),
    Variant("dfd_live", "dynflowdrive", LIVE),
    Variant("dfd_live_cf", "dynflowdrive", (*LIVE, f"world_model.counterfactuals={COUNTERFACTUALS}")),
    Variant("dfd_live_cf_spread", "dynflowdrive", (*LIVE, f"world_model.counterfactuals={COUNTERFACTUALS}",
                                                   "selection.normalise=spread")),
)}
RETUNED = "vanilla_retuned"  # not a run: the vanilla run (of the grid) with the best val L2
SECONDARY_SEEDS = 3  # Tables 4 and 5 read at most 3 seeds; Table 3 and the retuned baseline all of --seeds

PAPER_TABLES = (
    Table("components", "Component ablation (paper Table 3)",
          (("Vanilla", "vanilla"), ("Static-WM", "static_wm"), ("Dyn-WM", "dyn_wm"), ("MS", "ms_only"),
           ("Dyn-WM + MS (DynFlowDrive)", "dynflowdrive")),
          {"vanilla": (0.69, 0.37), "static_wm": (0.61, 0.30), "dyn_wm": (0.59, 0.26), "ms_only": (0.58, 0.25),
           "dynflowdrive": (0.57, 0.22)}),
    Table("world_model", "World-model design (paper Table 4)",
          (("Static WM", "static_wm"), ("Flow WM on planner features", "dyn_wm_scene"),
           ("Flow WM on frozen-VAE world features", "dyn_wm")),
          {"static_wm": (0.61, 0.30), "dyn_wm_scene": (0.59, 0.26), "dyn_wm": (0.57, 0.22)}, SECONDARY_SEEDS),
    Table("steps", "Flow integration steps K (paper Table 5a), DynFlowDrive",
          (("K = 1", "k1"), ("K = 3", "k3"), ("K = 5", "dynflowdrive"), ("K = 10", "k10")),
          {"k1": (0.60, 0.28), "k3": (0.59, 0.23), "dynflowdrive": (0.57, 0.22), "k10": (0.59, 0.24)},
          SECONDARY_SEEDS),
    Table("selection", "Selection criteria (paper Table 5b), flow WM on world features",
          (("/ (closest mode by L2; here also 'L2 only')", "dyn_wm"), ("+ Recons.", "select_rec"),
           ("+ Flow Stab. (DynFlowDrive)", "dynflowdrive")),
          {"dyn_wm": (0.61, 0.30), "select_rec": (0.58, 0.22), "dynflowdrive": (0.57, 0.22)}, SECONDARY_SEEDS),
    Table("retuned", "Against a retuned baseline",
          (("Vanilla (suite lr)", "vanilla"), ("Vanilla, lr retuned on val", RETUNED),
           ("DynFlowDrive (suite lr)", "dynflowdrive")),
          {"vanilla": (0.69, 0.37), "dynflowdrive": (0.57, 0.22)}),
)
# Not in the paper: the world latent that does not collapse (world_model.features grid), against the paper's
# extractor, which the world model's own losses train to ignore the frame (results/README.md)
FEATURE_TABLE = Table("features", "World latent: the paper's extractor vs the frozen latent grid (ours)",
                      (("Vanilla", "vanilla"), ("Dyn-WM, paper extractor", "dyn_wm"),
                       ("Dyn-WM, latent grid", "dyn_wm_grid"), ("Dyn-WM + MS, paper extractor", "dynflowdrive"),
                       ("Dyn-WM + MS, latent grid", "dfd_grid"),
                       ("Dyn-WM + MS, world losses on n* only", "dfd_winner"),
                       ("Dyn-WM + MS, latent grid, world losses on n* only", "dfd_grid_winner")))
# Not in the paper: a lighter world model, for CPU runs
COST_TABLE = Table("cost", "World-model size on the CPU default (ours)",
                   (("Vanilla", "vanilla"), ("DynFlowDrive, default world model", "dynflowdrive"),
                    ("DynFlowDrive, lean world model (width 64, 1 layer, latent_pool 4)", "dfd_lean")))
# Not in the paper: the world-model switches of world_health.py, each alone and combined
HEALTH_TABLE = Table("health", "World-model switches (ours): the paper's reading, each switch alone, combined",
                     (("Vanilla", "vanilla"), ("DynFlowDrive, the paper's reading", "dynflowdrive"),
                      ("+ teacher-forced world losses (loss_modes gt)", "dfd_gt"),
                      ("+ target read with the next frame's queries", "dfd_next"),
                      ("+ z_w without the query residual", "dfd_no_residual"),
                      ("+ latent grid", "dfd_grid"), ("+ criterion in units of the mode gap", "dfd_spread"),
                      ("+ rollout from the noised anchor, as trained", "dfd_anchor"),
                      ("latent grid + teacher-forced", "dfd_grid_gt"),
                      ("latent grid + teacher-forced + mode-gap units", "dfd_grid_gt_spread"),
                      ("latent grid + teacher-forced + counterfactual futures", "dfd_grid_cf"),
                      ("latent grid + teacher-forced + counterfactual futures + mode-gap units", "dfd_grid_cf_spread")))
# Not in the paper: the recommended reading (configs/dynflowdrive.yaml) past the first epoch (scale "long"):
# against vanilla over seeds first, then the component rows under it and the paper's reading beside it
RECOMMENDED_TABLE = Table("recommended", "The recommended reading against vanilla (ours)",
                          (("Vanilla", "vanilla"), ("DynFlowDrive, recommended reading", "dfd_recommended")))
RECOMMENDED_COMPONENTS = Table("recommended_components", "Components under the recommended reading (ours)",
                               (("Vanilla", "vanilla"), ("Dyn-WM", "dyn_wm_recommended"),
                                ("MS", "ms_recommended"), ("Dyn-WM + MS (DynFlowDrive)", "dfd_recommended"),
                                ("DynFlowDrive, the paper's reading", "dynflowdrive")))
# Not in the paper: the recommended reading with a velocity field that reads the trajectory, one lever at a time
LIVE_TABLE = Table("live", "A velocity field that reads the trajectory (ours)",
                   (("Vanilla", "vanilla"), ("DynFlowDrive, recommended reading", "dfd_recommended"),
                    ("+ convolutional field on the 4 x 7 grid (alpha 0, velocity target)", "dfd_conv"),
                    ("+ half of L_flow at flow time 0", "dfd_live"),
                    ("+ counterfactual futures", "dfd_live_cf"),
                    ("+ criterion in units of the mode gap", "dfd_live_cf_spread")))
# "paper": every table; "components": the headline component ablation and the retuned baseline only;
# "features": the world-latent diagnosis; "cost": the lean world model
SUITES = {"paper": PAPER_TABLES, "components": (PAPER_TABLES[0], PAPER_TABLES[4]), "features": (FEATURE_TABLE,),
          "cost": (COST_TABLE,), "health": (HEALTH_TABLE,),
          "recommended": (RECOMMENDED_TABLE, RECOMMENDED_COMPONENTS), "live": (LIVE_TABLE,)}
# the suites whose runs get their world-health figures too
HEALTH_SUITES = {"health": HEALTH_TABLE, "recommended": RECOMMENDED_COMPONENTS, "live": LIVE_TABLE}


def _table_variants(table: Table) -> list[str]:
    """The variant keys of one table's rows (the retuned row stands for the lr grid)."""
    keys: list[str] = []
    for _, key in table.rows:
        wanted = ["vanilla", *(f"vanilla_lr{lr:g}" for lr in RETUNE_LR)] if key == RETUNED else [key]
        keys += [k for k in wanted if k not in keys]
    return keys


def suite_variants(tables: tuple[Table, ...]) -> list[str]:
    """The variant keys a suite trains, in first-use order (the retuned row adds the lr grid)."""
    keys: list[str] = []
    for table in tables:
        keys += [k for k in _table_variants(table) if k not in keys]
    return keys


def variant_seeds(tables: tuple[Table, ...], seeds: int) -> dict[str, int]:
    """Per variant key, how many seeds the suite trains: the most any of its tables reads."""
    out: dict[str, int] = {}
    for table in tables:
        for key in _table_variants(table):
            out[key] = max(out.get(key, 0), table.seeds(seeds))
    return out


def run_config(variant: Variant, scale: str, seed: int, extra: tuple[str, ...] = ()) -> Config:
    """The resolved config of one run: the variant file, the ◇ setting, the scale, the variant's overrides,
    the seed, then ``extra`` (e.g. where the VAE is)."""
    if scale not in SCALES:
        raise UserError(f"unknown scale {scale!r}; valid: {', '.join(SCALES)}")
    path = Path("configs") / f"{variant.config}.yaml"
    return load_config(path, [*SETTING, *SCALES[scale], *variant.overrides, f"seed={seed}", *extra])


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
    """Refuse to reuse a finished run whose resolved config (its checkpoint's sidecar) is another one.

    The stored config is read with today's defaults filled in, so a switch added since the run was made
    counts as its default, which is what the run used. The ``pdm`` section (how to score), ``data.path`` and
    ``data.workers`` (where the data lie, how they are read) are left out.
    """
    from dynflowdrive.config import config_from_dict

    sidecar = Path(record["checkpoint"]).with_suffix(".json")
    if not sidecar.is_file():
        raise UserError(f"{out}: finished run without its checkpoint record {sidecar}; remove the folder to redo it")
    stored = config_to_dict(config_from_dict(json.loads(sidecar.read_text())["config"]))
    wanted = config_to_dict(config)
    for config_dict in (stored, wanted):  # how a run is scored and where its data lie are not part of it
        config_dict.pop("pdm", None)  # a stale score is scored again (rescored)
        for key in ("path", "workers"):
            config_dict.get("data", {}).pop(key, None)
    if stored != wanted:
        keys = sorted(f"{section}.{key}" for section in wanted if isinstance(wanted[section], dict)
                      for key in wanted[section] if stored.get(section, {}).get(key) != wanted[section][key])
        raise UserError(f"{out}: holds a run of another config (differs in {', '.join(keys[:4]) or 'seed'}); "
                         "remove it or write elsewhere")


def evaluate_run(weights: Path, data_root: Path, split: str, pdm: bool,
                 regulariser: VelocityRegulariser = DEFAULT_REGULARISER) -> dict:
    """Open-loop (and, with ``pdm``, closed-loop) metrics of a checkpoint on one split.

    ``regulariser`` is the scoring's velocity fit: the suite's or the main job's config decides how to score,
    not the checkpoint (a run trained before a scoring change is scored as today).
    """
    from dynflowdrive.data.dataset import SyntheticDataset, make_loader
    from dynflowdrive.evaluate import evaluate_open_loop, pdm_logs
    from dynflowdrive.train.checkpoint import load_planner

    planner, config = load_planner(weights)
    dataset = SyntheticDataset(data_root, split, config.data)
    logs = pdm_logs(dataset, regulariser)[0] if pdm else None
    loader = make_loader(dataset, 32, shuffle=False, workers=min(2, config.data.workers))
    return evaluate_open_loop(loader, planner.plan, progress=False, closed_loop=logs)


def run_one(variant: Variant, seed: int, scale: str, data_root: Path, out: Path, pdm: bool = True,
            extra: tuple[str, ...] = (), progress: bool = False) -> dict:
    """Train and score one run in ``out``. It resumes: an existing ``metrics.json`` is returned as is, and an
    interrupted training continues from its resume state (its train_seconds then count the last part only)."""
    from dynflowdrive.data.dataset import SyntheticDataset
    from dynflowdrive.train.loop import train

    config = run_config(variant, scale, seed, extra=(*data_rig(data_root), *extra))
    done = out / "metrics.json"
    if done.is_file():
        record = json.loads(done.read_text())
        check_same_config(out, record, config)
        return rescored(record, data_root, config, done) if pdm else record
    from dynflowdrive.data.store import read_manifest

    if "test" not in read_manifest(data_root)["splits"]:
        raise UserError(f"{data_root}: no test split; generate the world with world.test_scenes > 0 "
                         "(configs/synthetic.yaml has 20)")
    ensure_vae(config, data_root, progress)
    from dynflowdrive.train.resume import RESUME_FILE

    # an interrupted run goes on from its resume state; a run killed before its first one starts anew
    resume = (out / "checkpoints" / RESUME_FILE).is_file()
    start = time.perf_counter()
    with quiet_lightning(not progress):
        weights = train(config, out, SyntheticDataset(data_root, "train", config.data), verbose=progress,
                        resume=resume, overwrite=not resume)
    trained = time.perf_counter() - start
    record = {"variant": variant.key, "seed": seed, "scale": scale, "train_seconds": round(trained, 1),
              "checkpoint": str(weights)}
    for split in ("val", "test"):
        metrics = evaluate_run(weights, data_root, split, pdm, config.pdm.velocity_regulariser)
        record[split] = {"l2_avg": metrics["open_loop"]["vad"]["l2_avg"],
                         "collision_avg": metrics["open_loop"]["vad"]["collision_avg"],
                         "samples": metrics["samples"], **pdm_fields(metrics)}
    record["seconds"] = round(time.perf_counter() - start, 1)
    atomic_write_text(done, json.dumps(record, indent=1))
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


# ------------------------------------------------------------------------------------------ tables


def _stats(values: list[float]) -> tuple[float, float]:
    array = np.asarray(values, dtype=np.float64)
    return float(array.mean()), float(array.std(ddof=1)) if len(array) > 1 else 0.0


def retuned_runs(results: dict[str, list[dict]]) -> tuple[str, list[dict]]:
    """The vanilla learning rate with the lowest mean val L2 over the seeds every candidate has, and its runs."""
    grid = [k for k in ("vanilla", *(f"vanilla_lr{lr:g}" for lr in RETUNE_LR)) if results.get(k)]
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


def paired_difference(runs: list[dict], base: list[dict]) -> dict[str, dict]:
    """Per test metric, the variant minus the base (vanilla) seed by seed, over the seeds both have: the mean
    difference, its 95 % t interval (None with one seed) and the seeds (paired seeds, train/module.py)."""
    ours, theirs = {r["seed"]: r["test"] for r in runs}, {r["seed"]: r["test"] for r in base}
    out = {}
    for metric in TEST_METRICS:
        seeds = sorted(s for s in ours.keys() & theirs.keys() if metric in ours[s] and metric in theirs[s])
        if seeds:
            differences = [ours[s][metric] - theirs[s][metric] for s in seeds]
            out[f"test_{metric}"] = {"mean": float(np.mean(differences)), "ci95": t_interval(differences),
                                     "seeds": seeds}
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
                  "test L2 − vanilla, paired (m) | test CR − vanilla, paired (%) | paper, nuScenes: L2 / CR |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for row in summary.get(table.name, []):
            paper = "—" if row["paper"] is None else f"{row['paper'][0]:.2f} / {row['paper'][1]:.2f}"
            label = row["label"] + (f" ({row['source']})" if row["key"] == RETUNED else "")
            lines.append(f"| {label} | {_cell(row.get('test_l2_avg'), 3)} | {_cell(row.get('test_collision_avg'), 2)}"
                         f" | {_cell(row.get('test_pdms'), 1)} | {_cell(row.get('val_l2_avg'), 3)} | {row['seeds']} "
                         f"| {_paired_cell(row, 'test_l2_avg', 3)} | {_paired_cell(row, 'test_collision_avg', 2)} "
                         f"| {paper} |")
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
    """Test L2 and CR (mean ± std over seeds) per row of one table, as a PNG."""
    from matplotlib.figure import Figure

    from dynflowdrive.plotting import save_png

    fig = Figure(figsize=(3.0 + 1.1 * len(rows), 3.6), layout="constrained")
    labels = [row["label"].split(" (")[0] for row in rows]
    for i, (metric, unit) in enumerate((("test_l2_avg", "L2 avg (m)"), ("test_collision_avg", "CR avg (%)"))):
        ax = fig.add_subplot(1, 2, i + 1)
        means = [row[metric][0] for row in rows]
        stds = [row[metric][1] for row in rows]
        ax.bar(range(len(rows)), means, yerr=stds, capsize=3, color=["#8c8c8c"] + ["#3b75af"] * (len(rows) - 1))
        ax.set_xticks(range(len(rows)), labels, rotation=30, ha="right", fontsize=7)
        ax.set_ylabel(f"test {unit}")
    fig.suptitle(table.title, fontsize=9)
    return save_png(fig, path)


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
    return out / f"tables{suffix}.md"


@contextmanager
def run_lock(folder: Path):
    """Whether this process may work on the run in ``folder``: a lock file holding the owner's pid, taken
    over when that process is gone. Several `ablate` processes (one thread each) can share a suite."""
    import os

    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / ".lock"
    if (folder / "metrics.json").is_file():
        yield True
        return
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                owner = int(lock.read_text() or 0)
                os.kill(owner, 0)
            except (ValueError, ProcessLookupError, FileNotFoundError):
                lock.unlink(missing_ok=True)  # its owner died: take it over
                continue
            yield False
            return
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        try:
            yield True
        finally:
            lock.unlink(missing_ok=True)
        return
    yield False


def ablate(suite: str, seeds: int, scale: str, data_root: str | Path, out: str | Path, pdm: bool = True,
           progress: bool = True, extra: tuple[str, ...] = (), train: bool = True) -> Path:
    """Run (or resume) every run of a suite and write its tables; returns ``out/tables.md``.

    With ``train`` false only the finished runs are read and tabulated (nothing is trained).
    """
    from tqdm import tqdm

    if suite not in SUITES:
        raise UserError(f"unknown suite {suite!r}; valid: {', '.join(SUITES)}")
    tables, out, data_root = SUITES[suite], Path(out), Path(data_root)
    # seed 0 of everything first, then the other seeds of the first (headline) table, then the rest: an
    # interrupted suite has every row, and seed noise where it matters most
    keys, headline, counts = suite_variants(tables), suite_variants(tables[:1]), variant_seeds(tables, seeds)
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
        if not train and not (folder / "metrics.json").is_file():
            continue
        with run_lock(folder) as mine:
            if not mine:  # another `ablate` process is training it: its result is read next time
                busy.append(f"{key}/seed{seed}")
                continue
            record = run_one(VARIANTS[key], seed, scale, data_root, folder, pdm, extra)
            if suite in HEALTH_SUITES:
                record = {**record, "world_health": run_health(record, data_root, folder)}
        results.setdefault(key, []).append(record)
    if busy:
        print(f"left to other ablate processes (rerun the command to read them): {', '.join(busy)}")
    wall = time.perf_counter() - start
    trained = sum(r["seconds"] for runs in results.values() for r in runs)
    missing = len(jobs) - sum(len(runs) for runs in results.values())
    note = (f"**{missing} of the {len(jobs)} runs are not finished yet**: rows show the seeds they have.\n\n"
            if missing else "")
    header = (f"# Ablation suite `{suite}` — scale `{scale}`, {seeds} seeds\n\n{note}"
              f"Data: `{data_root}`. Runs: {len(jobs)}; their own time {trained / 60:.1f} min "
              f"(this invocation {wall / 60:.1f} min; finished runs are read, not redone).\n"
              f"Command: `dynflowdrive ablate --suite {suite} --seeds {seeds} --scale {scale} --data {data_root} "
              f"--out {out}{'' if pdm else ' --no-pdm'}`\n")
    if suite in HEALTH_SUITES:
        write_health_table(out, results, HEALTH_SUITES[suite], suite)
    return write_results(out, tables, results, header, suite)


def _seed_cell(values: list[float], spec: str) -> str:
    """A table cell: the mean over seeds, with ± their std when there are several; — when none."""
    if not values:
        return "—"
    mean, std = _stats(values)
    return format(mean, spec) if len(values) == 1 else f"{format(mean, spec)} ± {format(std, spec)}"


def _suffix(suite: str, home: str) -> str:
    """The file-name suffix of a suite's tables: none for the suite whose files they are, else ``_SUITE``."""
    return "" if suite == home else f"_{suite}"


HEALTH_SAMPLES = 240  # val samples of every run's world-health figures (the first ones, about 6 scenes)
HEALTH_RENDERED = 4  # alternatives per sample whose futures are rendered for rendered_ranking (where readable)
HEALTH_KEYS = ("latent_change", "rollout_skill", "counterfactual_ranking", "rendered_ranking", "mode_spread_s",
               "mode_spread_rec", "safety_auroc_s", "safety_auroc_rec", "nstar_changed", "nstar_unsafe",
               "closest_unsafe")


def run_health(record: dict, data_root: Path, folder: Path) -> dict | None:
    """A flow run's world-health figures on the first HEALTH_SAMPLES val samples, kept in its folder."""
    from dynflowdrive.train.checkpoint import checkpoint_record, world_weights_path
    from dynflowdrive.world_health import can_render, world_health_of_checkpoint, write_world_health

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


def write_health_table(out: Path, results: dict[str, list[dict]], table: Table, suite: str = "health") -> Path:
    """``out/world_health.md``: every row's world-health figures (seed mean, ± std over several) beside its
    test L2; every run's figures in ``out/world_health.json`` (``world_health_SUITE.*`` for another suite)."""
    from dynflowdrive.data.store import atomic_write_text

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
