# DynFlowDrive in the NavSim setting: configs/navsim.yaml (3 front cameras + LiDAR BEV, 8 waypoints over
# 4 s, 256 global k-means anchors, batch 16, Adam 1e-4) with the flow world model on frozen-VAE world
# features and the stability-aware selection of configs/dynflowdrive.yaml. The world model reads the
# cameras only (world_model.features: vae); the LiDAR reaches it through the planner's scene queries.
# Make the data, the anchors and the VAE once:
#   dynflowdrive generate --config configs/navsim.yaml
#   dynflowdrive anchors --config configs/navsim.yaml --data data/navsim --modes 256 --global \
#     --out runs/navsim_anchors256.safetensors
#   dynflowdrive pretrain-vae --config configs/navsim.yaml --data data/navsim --out runs/navsim_vae
seed: 0
world:
  train_scenes: 100
  val_scenes: 20
  cameras: front3
  lidar: true
  lidar_bev_size: 128
data:
  path: data/navsim
  num_future: 8
model:
  lidar: true
  lidar_channels: 1
  num_modes: 256
  anchors: kmeans
  anchors_path: runs/navsim_anchors256.safetensors
train:
  batch_size: 16
  lr: 1.0e-4
  weight_decay: 0.0
  warmup_steps: 0
  min_lr_ratio: 1.0
world_model:
  kind: flow
  features: vae
  vae_path: runs/navsim_vae
selection:
  criterion: l2_rec_stability
