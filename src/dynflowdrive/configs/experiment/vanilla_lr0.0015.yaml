# @package _global_
# Vanilla with lr 0.0015, the retuned baseline's grid (chosen on val).
defaults:
  - vanilla
  - _self_
train: {lr: 0.0015}
