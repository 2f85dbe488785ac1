# @package _global_
# Past the planner's first epoch: 600 steps of 8 are 1.2 passes over the 4,000 train key frames.
defaults:
  - main
  - _self_
train:
  max_steps: 600
