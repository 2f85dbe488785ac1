# @package _global_
# The planner that reads the route it predicts, at the converged budget.
defaults:
  - converged
  - _self_
model:
  route_input: 10
loss:
  route_weight: 0.3
data:
  route_points: 10
