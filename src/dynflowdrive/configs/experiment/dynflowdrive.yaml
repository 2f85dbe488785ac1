# @package _global_
# DynFlowDrive, the paper's literal reading = Dyn-WM + MS (paper Table 3 last row, Table 4 "+ World Feat.
# Design", Table 5 "+ Flow Stab."): the flow world model on frozen-VAE world features trains the planner through
# L_rec (0.2) and L_flow (0.1); the stability-aware criterion picks n*, the score head's target.
defaults:
  - override /world_model: flow
  - override /selection: stability
  - _self_
