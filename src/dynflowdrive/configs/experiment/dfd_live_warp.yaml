# @package _global_
# dfd_live_cf_spread with the rollout from the ego-motion warp of the grid.
defaults:
  - dfd_live_cf_spread
  - _self_
world_model: {ego_warp: true}
