# @package _global_
# DynFlowDrive on the latent grid with teacher-forced world losses.
defaults:
  - dynflowdrive
  - _self_
world_model: {features: grid, loss_modes: gt}
