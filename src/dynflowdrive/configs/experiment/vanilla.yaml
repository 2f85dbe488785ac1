# @package _global_
# Component ablation row 1 (paper Table 3: no Static-WM, no Dyn-WM, no MS): the planner alone,
# L = L_traj + 0.5 L_score, the score head supervised by the L2-closest mode.
defaults:
  - override /world_model: none
  - override /selection: none
  - _self_
