# Component ablation, Dyn-WM (paper Table 3 row 3): the flow world model on frozen-VAE world features,
# L_rec (0.2) + L_flow (0.1) averaged over modes, K = 5 Euler steps from z_w(t); no multi-mode selection:
# the score head keeps the vanilla rule (L2-closest mode).
# vae_path: the folder `dynflowdrive pretrain-vae --data DIR --out runs/vae` writes (run it first).
world_model:
  kind: flow
  features: vae
  vae_path: runs/vae
selection:
  criterion: none
