# @package _global_
# dfd_live_warp at the VAE latent's resolution.
defaults:
  - dfd_live_warp
  - _self_
world_model: {warp_source: latent}
