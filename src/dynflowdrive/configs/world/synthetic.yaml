# @package _global_
# The embedded default: the procedural driving world (docs/design.md section 7). The values are the schema's
# defaults, spelled out so that the file documents the main knobs.
world:
  train_scenes: 100      # 40 key frames each: 4,000 train samples
  val_scenes: 20         # 800 val samples, from disjoint maps
  test_scenes: 20        # 800 held-out test samples: the ablation tables' final numbers, never tuned on
  scene_seconds: 20.0
  image_height: 64
  image_width: 112
  cameras: nuscenes      # 6 cameras in the nuScenes layout
  lidar: false
data:
  path: data/synthetic
  num_future: 6          # 3 s at 2 Hz
  delta: 3               # next_images 1.5 s ahead
