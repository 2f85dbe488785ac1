# The live reading's world model (docs/world_model.md), a world model that reads the trajectory:
# - field: conv on the 4 x 7 latent grid, a deterministic flow from z_w(t) (alpha 0, the velocity target), half of
#   L_flow at flow time 0, where the rollout starts;
# - counterfactuals: 4 rendered alternatives per training key frame, each trained toward its own future (the
#   synthetic world only; rendering and encoding them once takes about 15 minutes);
# - ego_warp with warp_source: pixels: every trajectory's rollout starts from the VAE latent of the cameras warped
#   pixel by pixel to the pose that trajectory reaches at t + delta (stored once per split, about 24 minutes for
#   the default world).
# A step costs about 58x vanilla's at scale trunk (bench/RESULTS.md).
kind: flow
features: grid
loss_modes: gt
vae_path: runs/vae   # the folder `dynflowdrive pretrain-vae --data DIR --out runs/vae` writes
field: conv
grid: [4, 7]
alpha: 0.0
target: velocity
zero_time_share: 0.5
counterfactuals: 4
cache_latents: true    # the counterfactual futures are cached latents (runs/latent_cache)
ego_warp: true
warp_source: pixels
