# @package _global_
# DynFlowDrive on the frozen VAE latent grid.
defaults:
  - dynflowdrive
  - _self_
world_model: {features: grid}
