# @package _global_
# DynFlowDrive with the target read with the next frame's queries.
defaults:
  - dynflowdrive
  - _self_
world_model: {target_queries: next}
