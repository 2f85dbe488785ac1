# @package _global_
# Component ablation, Static-WM (paper Table 3 row 2; Table 4 "Static WM"), L_rec only; the score head
# keeps the vanilla rule.
defaults:
  - override /world_model: static
  - override /selection: none
  - _self_
