# @package _global_
# A few seconds a run: the tests' and the smoke runs' budget, with a tiny planner and world model.
train:
  max_steps: 30
  lr: 1.0e-3
  warmup_steps: 5
  batch_size: 4
  max_epochs: 1000
  val_every: 1000
data:
  workers: 0
model:
  width: 32
  scene_queries: 4
  heads: 2
  feedforward: 64
  encoder_layers: 1
  decoder_layers: 1
world_model:
  cache_latents: true
  width: 32
  heads: 2
  feedforward: 64
  layers: 1
