# @package _global_
# DynFlowDrive with teacher-forced world losses (loss_modes gt).
defaults:
  - dynflowdrive
  - _self_
world_model: {loss_modes: gt}
