# @package _global_
# World-model design ablation (paper Table 4 "Flow WM"): the flow world model on the planner's own scene
# queries; the score head keeps the vanilla rule.
defaults:
  - override /world_model: flow_scene
  - override /selection: none
  - _self_
