# @package _global_
# Vanilla with the choice among the modes made by a head distilled from the PDM simulator (results/choice/): it
# predicts each mode's NC, DAC, TTC, EP and C from the mode's query and poses, where the ego would drive the mode
# (the PDM score's tracker from the ego status), the route offsets and a cross-attention to the scene queries;
# fitted after the steps on every second train key frame's modes and their PDM labels. pdm_weight was chosen on val
# (seed 0 at scale trunk_mlp). The world model is dropped: the head is part of the planner.
defaults:
  - vanilla
  - _self_
model:
  pdm_head: true
  pdm_target: subscores
  pdm_reads: scene
  pdm_tracked: true
  pdm_weight: 64.0
