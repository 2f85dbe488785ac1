# @package _global_
# DynFlowDrive, the recommended reading: the paper's model with the frozen VAE latent grid as the world
# latent and teacher-forced world losses (world_model/grid.yaml). On the synthetic world n* stays the L2-closest
# mode and no world gradient changes the planner, so its planner is vanilla's bit for bit.
defaults:
  - override /world_model: grid
  - override /selection: stability
  - _self_
