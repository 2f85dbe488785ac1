# @package _global_
# dfd_live with 4 counterfactual futures per key frame.
defaults:
  - dfd_live
  - _self_
world_model: {counterfactuals: 4}
