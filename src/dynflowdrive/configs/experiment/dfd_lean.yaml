# @package _global_
# DynFlowDrive with the lean world model (width 64, 1 layer, latent_pool 4).
defaults:
  - dynflowdrive
  - _self_
world_model: {width: 64, feedforward: 128, layers: 1, latent_pool: 4}
