# @package _global_
# Selection criteria (paper Table 5b "+ Recons."): DynFlowDrive with C_n = L_traj,n + L_rec,n.
defaults:
  - dynflowdrive
  - _self_
selection: {criterion: l2_rec}
