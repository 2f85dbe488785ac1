# DynFlowDrive, the live reading: the recommended reading (configs/dynflowdrive.yaml) with a world model that reads
# the trajectory, for studies of the world model and the selection on the synthetic world (docs/world_model.md,
# results/README.md "The pixels' row at the suite's budget"). It is the suite's row dfd_live_warp_pixels:
# - field: conv on the 4 x 7 latent grid, a deterministic flow from z_w(t) (alpha 0, the velocity target), half of
#   L_flow at flow time 0, where the rollout starts;
# - counterfactuals: 4 rendered alternatives per training key frame, each trained toward its own future (the
#   synthetic world only; rendering and encoding them once takes about 15 minutes);
# - ego_warp with warp_source: pixels: every trajectory's rollout starts from the VAE latent of the cameras warped
#   pixel by pixel to the pose that trajectory reaches at t + delta (the GT's and the alternatives' starts are
#   stored once per split, about 24 minutes for the default world; warp_source: latent is the cheaper warp of the
#   VAE latent, which ranks 0.77 instead of 0.86);
# - selection.normalise: spread, the criterion's world terms in units of the sample's mode gap.
# A step costs about 58x vanilla's at scale trunk (bench/RESULTS.md), so the main job keeps configs/dynflowdrive.yaml.
# vae_path: the folder `dynflowdrive pretrain-vae --data DIR --out runs/vae` writes (run it first).
world_model:
  kind: flow
  features: grid
  loss_modes: gt
  vae_path: runs/vae
  field: conv
  grid: [4, 7]
  alpha: 0.0
  target: velocity
  zero_time_share: 0.5
  counterfactuals: 4
  cache_latents: true  # the counterfactual futures are cached latents (runs/latent_cache)
  ego_warp: true
  warp_source: pixels
selection:
  criterion: l2_rec_stability
  normalise: spread
