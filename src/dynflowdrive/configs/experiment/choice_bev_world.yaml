# @package _global_
# Vanilla with the BEV world model choosing among the modes at inference (results/choice/): the flow world model
# over the BEV world state (model/bev_world_model.py), fitted after the steps, rates each mode's predicted future
# where the ego would drive it, and the plan is the mode with the largest log softmax(score) - safe_weight * Safe_n.
defaults:
  - vanilla
  - _self_
model:
  bev_world: true
selection:
  at_inference: world_model
