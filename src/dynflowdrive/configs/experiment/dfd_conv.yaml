# @package _global_
# The recommended reading with the convolutional field on the 4 x 7 grid (alpha 0, velocity target).
defaults:
  - dfd_recommended
  - _self_
world_model:
  field: conv
  grid: [4, 7]
  alpha: 0.0
  target: velocity
