# @package _global_
# No ego status in the planner (the perception-free setting; on the synthetic world no planner beats constant
# velocity without it).
model:
  ego_status: false
