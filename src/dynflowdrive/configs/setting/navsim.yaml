# @package _global_
# The NavSim planner (paper section 4, NavSim benchmark): the LiDAR BEV raster fused with the camera features
# (model/lidar_encoder.py: a small CNN whose 8 x 8 cells are extra tokens the scene queries cross-attend to), 256
# global k-means anchors (x, y, yaw), batch 16, Adam 1e-4 (AdamW without weight decay, constant rate). Make the
# anchors and the VAE once:
#   dynflowdrive anchors experiment=navsim --data data/navsim --modes 256 --global \
#     --out runs/navsim_anchors256.safetensors
#   dynflowdrive pretrain-vae experiment=navsim --data data/navsim --out runs/navsim_vae
model:
  ego_status: false
  lidar: true
  lidar_channels: 1
  num_modes: 256
  anchors: kmeans          # one global set shared by the three commands (anchors --global)
  anchors_path: runs/navsim_anchors256.safetensors
train:
  batch_size: 16
  lr: 1.0e-4
  weight_decay: 0.0        # AdamW without decay is Adam
  warmup_steps: 0
  min_lr_ratio: 1.0        # constant learning rate
