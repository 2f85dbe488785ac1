# @package _global_
# DynFlowDrive on the latent grid with the world losses on n* only.
defaults:
  - dynflowdrive
  - _self_
world_model: {features: grid, loss_modes: winner}
