"""The paper's ablations on the synthetic benchmark (`dynflowdrive ablate`) and the runs they are made of.

A *variant* is a variant config plus overrides (configs/*.yaml); a *run* is one variant at one seed and
scale, trained with :func:`dynflowdrive.train.loop.train` and scored on the val and test splits with the
open-loop metrics (VAD protocol) and the PDM score. Runs resume: a run whose ``metrics.json`` exists is
read, not redone. A suite's tables report mean ± std over seeds of the *test* split (never tuned on);
the retuned vanilla baseline picks its learning rate on *val*.

All variants run in the ◇ setting (ego status on, ``SETTING``): a single frame of the synthetic world does
not show the ego speed, and without it no planner beats constant velocity (see results/README.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from dynflowdrive.config import Config, PdmConfig, load_config
from dynflowdrive.errors import UserError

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
# The budget at which five seeds agree (test L2 std 0.009 m against 0.18 at 300 steps; results/README.md "A prior
# from the ego status"): 3,000 steps (6 epochs) with every command's modes on the ego-status prior
SCALES["converged"] = (*SCALES["main"], "model.ego_prior=true", "train.max_steps=3000")
# The planner that reads the route it predicts (results/README.md "Reading the road ahead"), at the converged budget
ROUTE = ("model.route_input=10", "loss.route_weight=0.3", "data.route_points=10")
SCALES["route"] = (*SCALES["converged"], *ROUTE)
# The world-model switches of the recommended reading (configs/dynflowdrive.yaml against dynflowdrive_paper.yaml)
RECOMMENDED = ("world_model.features=grid", "world_model.loss_modes=gt")
DEFAULT_REGULARISER = PdmConfig().velocity_regulariser
RETUNE_LR = (1.5e-4, 1.5e-3)  # with the scale's own lr: the vanilla planner's grid, chosen on val
COUNTERFACTUALS = 4  # counterfactual futures per key frame in the health suite (data/synthetic/counterfactual.py)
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
# The suite's budget (results/README.md "A frozen trunk"): every run takes over the perception trunk of one run
# at scale "route" (trained once per suite folder, TRUNK_SCALES), frozen, its features computed once per sample;
# it trains the attention layers and the heads for 2,000 steps at lr 1e-3 (chosen on val), then the refine
# stage, with the lean world model (a step of 1.8x vanilla's instead of 4.6x with a frozen trunk)
SCALES["trunk"] = (*SCALES["route"], *LEAN_WORLD_MODEL, "model.refine=true", "train.lr=1e-3", "train.max_steps=2000")
# Scale trunk with every command's prior starting from the plan of a tuned ego-status MLP (model.ego_prior_mlp),
# trained once per suite folder with the seed of MLP_PRIOR_SCALES (results/README.md "A planner on the tuned MLP")
SCALES["trunk_mlp"] = SCALES["trunk"]
TRUNK_SCALES = {"trunk": ("route", 0), "trunk_mlp": ("route", 0)}  # scale -> (the donor run's scale, its seed)
MLP_PRIOR_SCALES = {"trunk_mlp": 0}  # scale -> the seed of the ego-status MLP its runs start from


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


# the warp of the VAE latent on the live reading with counterfactual futures (configs/dynflowdrive_live.yaml warps the
# pixels instead: the row dfd_live_warp_pixels below)
WARP_LATENT = (*LIVE, f"world_model.counterfactuals={COUNTERFACTUALS}", "selection.normalise=spread",
               "world_model.ego_warp=true", "world_model.warp_source=latent")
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
    Variant("dfd_live_warp", "dynflowdrive", (*LIVE, f"world_model.counterfactuals={COUNTERFACTUALS}",
                                              "selection.normalise=spread", "world_model.ego_warp=true")),
    Variant("dfd_live_warp_latent", "dynflowdrive", WARP_LATENT),
    Variant("dfd_live_warp_depth", "dynflowdrive", (*WARP_LATENT, "world_model.warp_depth=learned")),
    # the cameras warped pixel by pixel and encoded again instead of the latent warped (results/README.md "What the
    # ranking lacks"); one VAE encoding per trajectory and camera a step
    Variant("dfd_live_warp_pixels", "dynflowdrive", (*WARP_LATENT, "world_model.warp_source=pixels")),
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
# Not in the paper: the world-model switches of evaluation/world_health.py, each alone and combined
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
                    ("+ criterion in units of the mode gap", "dfd_live_cf_spread"),
                    ("+ rollout from the ego-motion warp of the grid", "dfd_live_warp"),
                    ("+ the warp at the VAE latent's resolution", "dfd_live_warp_latent"),
                    ("+ a learned inverse depth for the warp's rays", "dfd_live_warp_depth"),
                    ("the warp of the cameras' pixels instead of the latent", "dfd_live_warp_pixels")))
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


# ------------------------------------------------------------------------------------------ tables


HEALTH_SAMPLES = 240  # val samples of every run's world-health figures (the first ones, about 6 scenes)


HEALTH_RENDERED = 4  # alternatives per sample whose futures are rendered for rendered_ranking (where readable)
