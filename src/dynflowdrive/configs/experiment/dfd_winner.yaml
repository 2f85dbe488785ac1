# @package _global_
# DynFlowDrive with the world losses on n* only.
defaults:
  - dynflowdrive
  - _self_
world_model: {loss_modes: winner}
