# @package _global_
# Scale trunk with every command's prior starting from the plan of a tuned ego-status MLP (model.ego_prior_mlp,
# frozen), trained once per suite folder (`dynflowdrive train-ego-mlp`'s tuned recipe, seed 0).
defaults:
  - trunk
  - _self_
prepare:
  ego_mlp: {scale: trunk_mlp, seed: 0, recipe: tuned}  # vanilla's inputs at this scale
