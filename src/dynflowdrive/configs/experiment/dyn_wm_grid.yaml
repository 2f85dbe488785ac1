# @package _global_
# Dyn-WM on the frozen VAE latent grid instead of the paper's world-feature extractor.
defaults:
  - dyn_wm
  - _self_
world_model: {features: grid}
