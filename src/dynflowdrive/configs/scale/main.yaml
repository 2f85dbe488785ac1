# @package _global_
# The main job's budget: scale default with a lighter world VAE (a quarter of the default's convolution width
# squared, so that pretraining and encoding every training frame fit the job), kept in a folder of its own so that
# the suite's VAE (runs/vae) is never replaced by it.
defaults:
  - default
  - _self_
vae:
  block_out_channels: [16, 32]
  norm_num_groups: 16
world_model:
  vae_path: runs/vae_main
