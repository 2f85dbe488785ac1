# @package _global_
# The synthetic world in the NavSim form (paper section 4, NavSim benchmark): the 3 front cameras, a LiDAR BEV
# raster, 8 waypoints over 4 s. Make the data once: `dynflowdrive generate world=navsim`.
world:
  train_scenes: 100
  val_scenes: 20
  test_scenes: 0
  cameras: front3          # CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT
  lidar: true              # writes lidar_bev: (1, 128, 128) point histogram over +-32 m
  lidar_bev_size: 128
data:
  path: data/navsim
  num_future: 8            # 4 s at 2 Hz, NavSim's trajectory
