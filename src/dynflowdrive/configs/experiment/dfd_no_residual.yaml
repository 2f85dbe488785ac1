# @package _global_
# DynFlowDrive with z_w without the query residual.
defaults:
  - dynflowdrive
  - _self_
world_model: {query_residual: false}
