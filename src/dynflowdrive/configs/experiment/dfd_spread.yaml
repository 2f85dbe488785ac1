# @package _global_
# DynFlowDrive with the criterion's world terms in units of the sample's mode gap.
defaults:
  - dynflowdrive
  - _self_
selection: {normalise: spread}
