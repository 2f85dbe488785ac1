# @package _global_
# Flow integration steps (paper Table 5a): DynFlowDrive with K = 3.
defaults:
  - dynflowdrive
  - _self_
world_model: {num_steps: 3}
