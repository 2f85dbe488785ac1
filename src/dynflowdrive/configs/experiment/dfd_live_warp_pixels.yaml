# @package _global_
# DynFlowDrive, the live reading: a world model that reads the trajectory (world_model/live.yaml:
# conv field, counterfactual futures, the cameras' pixels warped to each trajectory's pose), the criterion's
# world terms in units of the mode gap. Counterfactual ranking 0.86 on val; a step about 58x vanilla's.
defaults:
  - override /world_model: live
  - override /selection: stability
  - _self_
selection: {normalise: spread}
