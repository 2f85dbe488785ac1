# The NavSim setting (paper section 4, NavSim benchmark) on the synthetic world, vanilla planner:
# the 3 front cameras, the LiDAR BEV raster fused with the camera features (model/lidar_encoder.py:
# a small CNN whose 8 x 8 cells are extra tokens the scene queries cross-attend to), 8 waypoints over 4 s
# with headings, 256 global k-means anchors (x, y, yaw), batch 16, Adam 1e-4 (AdamW without weight decay,
# constant rate). configs/navsim_dynflowdrive.yaml adds the flow world model. Closed-loop score: the
# NavSim v1.1 PDMS that `dynflowdrive evaluate` reports. The command comes from the GT at 4 s (the last
# future step); NavSim's own devkit gives a route-based one (src/dynflowdrive/evaluation/navsim_agent.py).
# Make the data and the anchors once (see README "NavSim setting"):
#   dynflowdrive generate --config configs/navsim.yaml
#   dynflowdrive anchors --config configs/navsim.yaml --data data/navsim --modes 256 --global \
#     --out runs/navsim_anchors256.safetensors
seed: 0
world:
  train_scenes: 100
  val_scenes: 20
  cameras: front3          # CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT
  lidar: true              # writes lidar_bev: (1, 128, 128) point histogram over +-32 m
  lidar_bev_size: 128
data:
  path: data/navsim
  num_future: 8            # 4 s at 2 Hz, NavSim's trajectory
model:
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
world_model:
  kind: none
selection:
  criterion: none
