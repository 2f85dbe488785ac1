# The paper's flow world model on frozen-VAE world features: L_rec (0.2) + L_flow (0.1) averaged over the modes,
# K = 5 Euler steps from z_w(t).
kind: flow
features: vae
vae_path: runs/vae   # the folder `dynflowdrive pretrain-vae --data DIR --out runs/vae` writes
