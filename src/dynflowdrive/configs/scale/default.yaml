# @package _global_
# The CPU budget of the suite's first tables and of the main job: 300 steps of 8 (0.6 of one pass over the 4,000
# train key frames) at lr 5e-4, the VAE latents cached per key frame.
train:
  max_steps: 300
  lr: 5.0e-4
  warmup_steps: 30
  batch_size: 8
  max_epochs: 1000
  val_every: 1000
world_model:
  cache_latents: true
