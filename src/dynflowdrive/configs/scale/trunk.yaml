# @package _global_
# The suite's budget: every run takes over the perception trunk of one donor run (vanilla at scale route, seed 0,
# trained once per suite folder), frozen, its features computed once per sample; it trains the attention layers
# and the heads for 2,000 steps at lr 1e-3 (chosen on val), then the refine stage, with the lean world model (a
# step of 1.8x vanilla's instead of 4.6x with a frozen trunk).
defaults:
  - route
  - _self_
world_model:              # the lean world model
  width: 64
  feedforward: 128
  layers: 1
  latent_pool: 4
model:
  refine: true
train:
  lr: 1.0e-3
  max_steps: 2000
prepare:                  # built once per suite folder before the run (model.trunk, model.trunk_cache_dir)
  trunk: {scale: route, seed: 0}
