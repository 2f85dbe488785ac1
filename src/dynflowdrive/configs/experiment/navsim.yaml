# @package _global_
# The NavSim setting on the synthetic world, vanilla planner (3 front cameras + LiDAR BEV, 8 waypoints over
# 4 s, 256 global k-means anchors, batch 16, Adam 1e-4). Closed-loop score: the NavSim v1.1 PDMS.
defaults:
  - override /world: navsim
  - override /setting: navsim
  - override /world_model: none
  - override /selection: none
  - _self_
