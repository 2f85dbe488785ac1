# @package _global_
# Vanilla with lr 0.00015, the retuned baseline's grid (chosen on val).
defaults:
  - vanilla
  - _self_
train: {lr: 0.00015}
