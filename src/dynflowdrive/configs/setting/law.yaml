# @package _global_
# The paper's LAW-based nuScenes setting (section 4 and Table 1: LAW adopts Swin-Tiny): Swin-T image backbone at
# 640 x 360, AdamW with learning rate 1e-4, 12 epochs on 8 GPUs with a batch of 1 per GPU,
# lambda_score / lambda_rec / lambda_flow = 0.5 / 0.2 / 0.1, evaluated with the VAD protocol. LAW's own code pads
# the images to 640 x 384 and trains with AdamW 5e-5 and a 0.1 backbone multiplier; the paper states 1e-4.
model:
  backbone: swin_t
  backbone_weights: none        # a local ImageNet Swin-T state dict; nothing is downloaded
  width: 256                    # LAW projects Swin-T's 768 channels to 256
  heads: 8
  ego_status: false
world_model:
  vae_path: ""                  # a local save_pretrained AutoencoderKL (e.g. an SD VAE)
  num_steps: 5
  rec_weight: 0.2
  flow_weight: 0.1
loss:
  score_weight: 0.5
train:
  lr: 1.0e-4
  max_epochs: 12
  batch_size: 8                 # global: 8 GPUs in the paper with 1 sample each
  devices: 8                    # GPUs per node (Lightning DDP)
  num_nodes: 1
  grad_clip: 35.0               # LAW's gradient clipping
  accelerator: gpu
  precision: auto
