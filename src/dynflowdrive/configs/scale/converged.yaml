# @package _global_
# The budget at which five seeds agree (test L2 std 0.009 m against 0.18 at 300 steps): 3,000 steps (6 epochs)
# with every command's modes on the ego-status prior.
defaults:
  - main
  - _self_
model:
  ego_prior: true
train:
  max_steps: 3000
