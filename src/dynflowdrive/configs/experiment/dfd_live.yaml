# @package _global_
# dfd_conv with half of L_flow at flow time 0.
defaults:
  - dfd_conv
  - _self_
world_model: {zero_time_share: 0.5}
