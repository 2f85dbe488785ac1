# @package _global_
# dfd_live_warp_latent with a learned inverse depth for the warp's rays.
defaults:
  - dfd_live_warp_latent
  - _self_
world_model: {warp_depth: learned}
