# @package _global_
# DynFlowDrive, the paper's literal reading = Dyn-WM + MS (paper Table 3 last row, Table 4 "+ World Feat.
# Design", Table 5 "+ Flow Stab."): the flow world model on frozen-VAE world features trains the planner through
# L_rec (0.2) and L_flow (0.1); the stability-aware criterion picks n*, the score head's target.
#
# Each value below is marked "paper" (stated by the paper: equation, section or table) or "ours" (the paper does
# not state it; we chose it). The values equal the schema's defaults (src/dynflowdrive/config.py): they are
# written out so that the reading can be read here whole. The world model's size (width, layers, heads,
# feedforward, latent_pool), the learning rate and the steps belong to the scale (scale/*.yaml), all ours; the
# paper's own (AdamW at 1e-4, 12 epochs of batch 1 on 8 GPUs, sec. 4.2) do not fit a CPU.
defaults:
  - override /world_model: flow        # kind: flow, features: vae (paper, sec. 3.2)
  - override /selection: stability     # criterion: l2_rec_stability (paper, eq. 14)
  - _self_
world_model:
  kind: flow                  # paper: the rectified-flow latent world model, sec. 3.2
  features: vae               # paper: a pretrained VAE encoder then an MLP per view, eq. 4
  feature_layers: 1           # ours: layers of the scene queries' cross-attention to the latents (eq. 5: one)
  feature_training: learned   # paper: the MLP and the cross-attention of eqs. 4-5 are trained
  query_residual: true        # ours: z_w keeps the scene queries' residual stream (our reading of eq. 5)
  alpha: 0.1                  # ours: the anchor noise of eq. 6 (the paper gives alpha in [0, 1] only)
  target: displacement        # paper: the target velocity (1 - s)(z_{t+1} - a) of L_flow, eq. 10
  zero_time_share: 0.0        # paper: s ~ U(0, 1), eq. 7
  rollout_start: current      # paper: the rollout starts from z_w(t), sec. 3.2 ("starting from the current latent")
  solver: euler               # paper: the Euler solver of eq. 12
  num_steps: 5                # paper: K = 5, the best row of Table 5a (flow integration steps)
  min_remaining: 0.01         # ours: the lower clip of 1 - s when the displacement becomes a velocity
  lambda_z: 1.0               # ours: the weight of z_w(t) in the condition of eq. 8 (not stated)
  lambda_T: 1.0               # ours: the weight of TrajEmb in the condition of eq. 8 (not stated)
  trajectory_modulation: false  # paper: the trajectory is a condition token, Concat in eq. 8
  field: transformer          # paper: a transformer-based flow model F_theta, eq. 9
  trajectory_scale: 10.0      # ours: metres per unit of x, y in TrajEmb
  rec_weight: 0.2             # paper: lambda_rec of the loss (eq. 15), sec. 4.2 (nuScenes)
  flow_weight: 0.1            # paper: lambda_flow of the loss (eq. 15), sec. 4.2 (nuScenes)
  loss_modes: mean            # ours: L_rec and L_flow over every mode, averaged (the paper does not say which)
  target_queries: current     # ours: z_w(t + delta) is read with the scene queries of t
  stop_gradient_target: true  # ours: z_w(t + delta) without gradient (else the latent can collapse)
  planner_gradient: true      # paper: Dyn-WM trains with the planner (Table 3); ours: through its queries and modes
  counterfactuals: 0          # paper: logged futures only
  ego_warp: false             # paper: every mode's rollout starts from z_w(t) itself
selection:
  criterion: l2_rec_stability  # paper: C_n = lambda_rec L_rec + lambda_traj L_traj + lambda_theta S_theta, eq. 14
  traj_weight: 1.0            # ours: lambda_traj (not stated)
  rec_weight: 1.0             # ours: lambda_rec of the criterion (not stated; not the loss's 0.2)
  stability_weight: 0.1       # ours: lambda_theta, in radians of S_theta (eq. 13; the weight is not stated)
  trajectory_metric: l2       # ours: L_traj,n as the mean L2 of (x, y), the ADE the paper names in sec. 3.3
  trajectory_winner: closest  # ours: L_traj trains the L2-closest mode (the paper's L1 loss names no mode)
  normalise: none             # paper: the terms as eq. 14 writes them
loss:
  score_weight: 0.5           # paper: lambda_score (eq. 15), sec. 4.2 (nuScenes)
  score_target: winner        # paper: the score head is supervised by n*, sec. 3.3-3.4
  score_temperature: 0.0      # paper: the hard n*
