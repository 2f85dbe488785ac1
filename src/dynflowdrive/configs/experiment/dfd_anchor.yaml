# @package _global_
# DynFlowDrive with the rollout from the noised anchor, as trained.
defaults:
  - dynflowdrive
  - _self_
world_model: {rollout_start: anchor}
