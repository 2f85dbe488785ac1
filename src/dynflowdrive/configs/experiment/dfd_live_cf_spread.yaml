# @package _global_
# dfd_live_cf with the criterion in units of the mode gap.
defaults:
  - dfd_live_cf
  - _self_
selection: {normalise: spread}
