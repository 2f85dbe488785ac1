# @package _global_
# DynFlowDrive in the NavSim setting: experiment navsim with the paper's flow world model on frozen-VAE
# world features (the cameras only; the LiDAR reaches it through the scene queries) and the stability-aware selection.
defaults:
  - override /world: navsim
  - override /setting: navsim
  - override /world_model: flow
  - override /selection: stability
  - _self_
world_model:
  vae_path: runs/navsim_vae   # `dynflowdrive pretrain-vae experiment=navsim --data data/navsim --out runs/navsim_vae`
