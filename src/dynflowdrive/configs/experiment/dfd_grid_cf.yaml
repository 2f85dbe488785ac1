# @package _global_
# dfd_grid_gt with 4 counterfactual futures per key frame.
defaults:
  - dfd_grid_gt
  - _self_
world_model: {counterfactuals: 4}
