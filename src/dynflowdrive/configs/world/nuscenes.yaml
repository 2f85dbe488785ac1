# @package _global_
# nuScenes, read through the prepared cache (docs/nuscenes.md). Prepare it once:
#   dynflowdrive prepare-nuscenes --dataroot data/nuscenes --version v1.0-trainval --out data/nuscenes_cache
data_source: nuscenes
nuscenes:
  dataroot: data/nuscenes
  version: v1.0-trainval        # train / val from nuscenes.utils.splits (700 / 150 scenes)
  cache: data/nuscenes_cache    # what training reads; "" reads the devkit tables directly (slow)
  image_height: 360             # 1600 x 900 scaled by 0.4, as in SSR and LAW
  image_width: 640
  origin: lidar                 # the VAD protocol's frame: current LIDAR_TOP, axes x forward / y left
  categories: by_name           # vad_compat reproduces VAD's category-index sets (docs/nuscenes.md)
  box_filter: vad               # |x| < 30 m, |y| < 15 m, 10 detection classes, >= 1 LiDAR point
  can_bus: false                # no ego status in the planner (the perception-free setting)
data:
  num_future: 6                 # 3 s at 2 Hz
  delta: 3                      # next_images 1.5 s ahead, as LAW and SSR pair frames
  workers: 8                    # DataLoader workers per GPU
