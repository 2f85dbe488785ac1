# @package _global_
# Component ablation, Dyn-WM (paper Table 3 row 3): the flow world model on frozen-VAE world features,
# no multi-mode selection (the score head keeps the L2-closest mode).
defaults:
  - override /world_model: flow
  - override /selection: none
  - _self_
