# Static-WM (paper Table 3 row 2; Table 4 "Static WM"): the LAW-style one-shot regression
# z_hat(t+delta) = Transformer(z_w(t), TrajEmb(T_n)) on frozen-VAE world features, trained with L_rec only.
kind: static
features: vae
vae_path: runs/vae   # the folder `dynflowdrive pretrain-vae --data DIR --out runs/vae` writes
