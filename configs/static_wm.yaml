# Component ablation, Static-WM (paper Table 3 row 2; Table 4 "Static WM"): the LAW-style one-shot
# regression z_hat(t+delta) = Transformer(z_w(t), TrajEmb(T_n)) on frozen-VAE world features, trained with
# L_rec only (lambda_rec 0.2, averaged over modes); the score head keeps the vanilla rule (L2-closest mode).
# vae_path: the folder `dynflowdrive pretrain-vae --data DIR --out runs/vae` writes (run it first).
world_model:
  kind: static
  features: vae
  vae_path: runs/vae
selection:
  criterion: none
