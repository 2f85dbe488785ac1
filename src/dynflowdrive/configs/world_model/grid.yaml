# The recommended reading's world model (docs/world_model.md): the paper's flow with
# - features: grid, the frozen VAE latent grid as the world latent (it cannot learn to drop the frame, so the
#   present and the future differ: latent change 0.28 instead of 0.06 of z_w's spread);
# - loss_modes: gt, L_rec and L_flow conditioned on the logged trajectory whose consequence the logged future is.
# Its transformer field does not rank trajectories above chance, so n* stays the L2-closest mode and no world
# gradient changes the planner: on the synthetic world its planner equals vanilla's bit for bit.
kind: flow
features: grid
loss_modes: gt
vae_path: runs/vae   # the folder `dynflowdrive pretrain-vae --data DIR --out runs/vae` writes
