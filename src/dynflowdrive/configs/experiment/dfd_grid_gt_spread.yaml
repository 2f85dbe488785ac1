# @package _global_
# dfd_grid_gt with the criterion in units of the mode gap.
defaults:
  - dfd_grid_gt
  - _self_
selection: {normalise: spread}
