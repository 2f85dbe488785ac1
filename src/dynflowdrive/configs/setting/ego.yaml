# @package _global_
# The ◇ setting (ego status on, following BEV-Planner++): a single synthetic camera frame does not show the ego
# speed, and without it no planner beats constant velocity (val L2 3.9 m against constant velocity's 1.0).
model:
  ego_status: true
