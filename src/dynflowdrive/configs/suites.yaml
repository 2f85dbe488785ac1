# The ablation suites of `dynflowdrive ablate --suite NAME`: each a list of tables, each table rows of
# [label, experiment], the experiment a file of configs/experiment/. `paper` holds the paper's nuScenes
# numbers (L2 avg m, CR avg %) for orientation; `max_seeds` caps the seeds a table reads (none: --seeds).
# The row `vanilla_retuned` is not a run: the vanilla run of the lr grid (vanilla, vanilla_lr*) with the
# best val L2. `health` names the table whose runs also get their world-health figures.
tables:
  components:
    title: Component ablation (paper Table 3)
    rows:
      - [Vanilla, vanilla]
      - [Static-WM, static_wm]
      - [Dyn-WM, dyn_wm]
      - [MS, ms_only]
      - [Dyn-WM + MS (DynFlowDrive), dynflowdrive]
    paper: {vanilla: [0.69, 0.37], static_wm: [0.61, 0.3], dyn_wm: [0.59, 0.26], ms_only: [0.58, 0.25], dynflowdrive: [0.57, 0.22]}
  world_model:
    title: World-model design (paper Table 4)
    rows:
      - [Static WM, static_wm]
      - [Flow WM on planner features, dyn_wm_scene]
      - [Flow WM on frozen-VAE world features, dyn_wm]
    paper: {static_wm: [0.61, 0.3], dyn_wm_scene: [0.59, 0.26], dyn_wm: [0.57, 0.22]}
    max_seeds: 3
  steps:
    title: Flow integration steps K (paper Table 5a), DynFlowDrive
    rows:
      - [K = 1, k1]
      - [K = 3, k3]
      - [K = 5, dynflowdrive]
      - [K = 10, k10]
    paper: {k1: [0.6, 0.28], k3: [0.59, 0.23], dynflowdrive: [0.57, 0.22], k10: [0.59, 0.24]}
    max_seeds: 3
  selection:
    title: Selection criteria (paper Table 5b), flow WM on world features
    rows:
      - ["/ (closest mode by L2; here also 'L2 only')", dyn_wm]
      - [+ Recons., select_rec]
      - [+ Flow Stab. (DynFlowDrive), dynflowdrive]
    paper: {dyn_wm: [0.61, 0.3], select_rec: [0.58, 0.22], dynflowdrive: [0.57, 0.22]}
    max_seeds: 3
  retuned:
    title: Against a retuned baseline
    rows:
      - [Vanilla (suite lr), vanilla]
      - ["Vanilla, lr retuned on val", vanilla_retuned]
      - [DynFlowDrive (suite lr), dynflowdrive]
    paper: {vanilla: [0.69, 0.37], dynflowdrive: [0.57, 0.22]}
  features:
    title: 'World latent: the paper''s extractor vs the frozen latent grid (ours)'
    rows:
      - [Vanilla, vanilla]
      - ["Dyn-WM, paper extractor", dyn_wm]
      - ["Dyn-WM, latent grid", dyn_wm_grid]
      - ["Dyn-WM + MS, paper extractor", dynflowdrive]
      - ["Dyn-WM + MS, latent grid", dfd_grid]
      - ["Dyn-WM + MS, world losses on n* only", dfd_winner]
      - ["Dyn-WM + MS, latent grid, world losses on n* only", dfd_grid_winner]
  cost:
    title: World-model size on the CPU default (ours)
    rows:
      - [Vanilla, vanilla]
      - ["DynFlowDrive, default world model", dynflowdrive]
      - ["DynFlowDrive, lean world model (width 64, 1 layer, latent_pool 4)", dfd_lean]
  health:
    title: 'World-model switches (ours): the paper''s reading, each switch alone, combined'
    rows:
      - [Vanilla, vanilla]
      - ["DynFlowDrive, the paper's reading", dynflowdrive]
      - [+ teacher-forced world losses (loss_modes gt), dfd_gt]
      - ["+ target read with the next frame's queries", dfd_next]
      - [+ z_w without the query residual, dfd_no_residual]
      - [+ latent grid, dfd_grid]
      - [+ criterion in units of the mode gap, dfd_spread]
      - ["+ rollout from the noised anchor, as trained", dfd_anchor]
      - [latent grid + teacher-forced, dfd_grid_gt]
      - [latent grid + teacher-forced + mode-gap units, dfd_grid_gt_spread]
      - [latent grid + teacher-forced + counterfactual futures, dfd_grid_cf]
      - [latent grid + teacher-forced + counterfactual futures + mode-gap units, dfd_grid_cf_spread]
  recommended:
    title: The recommended reading against vanilla (ours)
    rows:
      - [Vanilla, vanilla]
      - ["DynFlowDrive, recommended reading", dfd_recommended]
  recommended_components:
    title: Components under the recommended reading (ours)
    rows:
      - [Vanilla, vanilla]
      - [Dyn-WM, dyn_wm_recommended]
      - [MS, ms_recommended]
      - [Dyn-WM + MS (DynFlowDrive), dfd_recommended]
      - ["DynFlowDrive, the paper's reading", dynflowdrive]
  live:
    title: A velocity field that reads the trajectory (ours)
    rows:
      - [Vanilla, vanilla]
      - ["DynFlowDrive, recommended reading", dfd_recommended]
      - ["+ convolutional field on the 4 x 7 grid (alpha 0, velocity target)", dfd_conv]
      - [+ half of L_flow at flow time 0, dfd_live]
      - [+ counterfactual futures, dfd_live_cf]
      - [+ criterion in units of the mode gap, dfd_live_cf_spread]
      - [+ rollout from the ego-motion warp of the grid, dfd_live_warp]
      - ["+ the warp at the VAE latent's resolution", dfd_live_warp_latent]
      - ["+ a learned inverse depth for the warp's rays", dfd_live_warp_depth]
      - ["the warp of the cameras' pixels instead of the latent", dfd_live_warp_pixels]
suites:
  paper:
    tables: [components, world_model, steps, selection, retuned]
  components:
    tables: [components, retuned]
  features:
    tables: [features]
  cost:
    tables: [cost]
  health:
    tables: [health]
    health: health
  recommended:
    tables: [recommended, recommended_components]
    health: recommended_components
  live:
    tables: [live]
    health: live
