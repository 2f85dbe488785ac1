# @package _global_
# MS alone under the recommended reading's world model.
defaults:
  - override /world_model: grid
  - override /selection: stability
  - _self_
world_model: {planner_gradient: false}
