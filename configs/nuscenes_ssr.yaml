# DynFlowDrive on nuScenes, the SSR-based setting of the paper (section 4, "Implementation Details"):
# ResNet-50 image backbone at 640 x 360, AdamW with learning rate 1e-4, 12 epochs on 8 GPUs with a batch
# of 1 per GPU, lambda_score / lambda_rec / lambda_flow = 0.5 / 0.2 / 0.1, evaluated with the VAD protocol.
# Only values that differ from the defaults in src/dynflowdrive/config.py matter; the rest documents them.
# Prepare the data once (docs/nuscenes.md):
#   dynflowdrive prepare-nuscenes --dataroot data/nuscenes --version v1.0-trainval --out data/nuscenes_cache
seed: 0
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
model:
  backbone: resnet50
  backbone_weights: none        # a local ImageNet state dict (.pth / .safetensors); nothing is downloaded
  width: 256                    # D, the embedding width of SSR and LAW
  heads: 8
  ego_status: false
world_model:
  kind: flow
  features: vae                 # frozen-VAE world features
  vae_path: ""                  # point to a local save_pretrained AutoencoderKL (e.g. an SD VAE) for real data
  num_steps: 5                  # K
  rec_weight: 0.2               # lambda_rec
  flow_weight: 0.1              # lambda_flow
selection:
  criterion: l2_rec_stability   # the paper's full stability-aware selection
loss:
  score_weight: 0.5             # lambda_score
train:
  lr: 1.0e-4                    # AdamW
  max_epochs: 12
  batch_size: 8                 # global: the paper trains on 8 RTX 4090 with 1 sample each
  devices: 8                    # GPUs per node (Lightning DDP); batch per GPU = batch_size / (devices x num_nodes)
  num_nodes: 1
  # A per-parameter backbone lr multiplier does not exist.
  accelerator: gpu
  precision: auto               # bf16-mixed on a GPU
