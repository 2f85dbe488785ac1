# @package _global_
# Dyn-WM alone under the recommended reading's world model.
defaults:
  - override /world_model: grid
  - override /selection: none
  - _self_
