# @package _global_
# The paper's SSR-based nuScenes setting (section 4, "Implementation Details"): ResNet-50 image backbone at
# 640 x 360, AdamW with learning rate 1e-4, 12 epochs on 8 GPUs with a batch of 1 per GPU,
# lambda_score / lambda_rec / lambda_flow = 0.5 / 0.2 / 0.1, evaluated with the VAD protocol.
model:
  backbone: resnet50
  backbone_weights: none        # a local ImageNet state dict (.pth / .safetensors); nothing is downloaded
  width: 256                    # D, the embedding width of SSR and LAW
  heads: 8
  ego_status: false
world_model:
  vae_path: ""                  # a local save_pretrained AutoencoderKL (e.g. an SD VAE)
  num_steps: 5                  # K
  rec_weight: 0.2               # lambda_rec
  flow_weight: 0.1              # lambda_flow
loss:
  score_weight: 0.5             # lambda_score
train:
  lr: 1.0e-4                    # AdamW
  max_epochs: 12
  batch_size: 8                 # global: the paper trains on 8 RTX 4090 with 1 sample each
  devices: 8                    # GPUs per node (Lightning DDP); batch per GPU = batch_size / (devices x num_nodes)
  num_nodes: 1
  accelerator: gpu
  precision: auto               # bf16-mixed on a GPU
