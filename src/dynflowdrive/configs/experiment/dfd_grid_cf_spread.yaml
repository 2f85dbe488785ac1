# @package _global_
# dfd_grid_cf with the criterion in units of the mode gap.
defaults:
  - dfd_grid_cf
  - _self_
selection: {normalise: spread}
