# @package _global_
# Component ablation, "MS only" (paper Table 3 row 4): the flow is built and trained, but it reads the
# scene queries and trajectories detached, so the planner feels it only through n*, the score head's target.
defaults:
  - override /world_model: flow
  - override /selection: stability
  - _self_
world_model: {planner_gradient: false}
