# DynFlowDrive, the recommended reading: the paper's model (Dyn-WM + MS: L_rec 0.2, L_flow 0.1, criterion
# C_n = L_traj,n + L_rec,n + 0.1 S_n) with two of the world-model switches of docs/world_model.md:
# - features: grid, the frozen VAE latent grid as the world latent (it cannot learn to drop the frame, so the
#   present and the future differ: latent change 0.28 instead of 0.06 of z_w's spread);
# - loss_modes: gt, L_rec and L_flow conditioned on the logged trajectory whose consequence the logged future
#   is (teacher-forced), not the mean over the planner's modes.
# Together they are the only reading that meets the latent-change and rollout-skill targets (rollout skill
# 0.24 against -205 for the paper's) and costs the planner the least (results/world_health.md). Its
# transformer field does not rank trajectories above chance, so n* stays the L2-closest mode. The reading
# that does (0.86 on val, configs/dynflowdrive_live.yaml) needs rendered counterfactual futures and a step
# about 58x vanilla's, more than the main job's 10 minutes, and where its n* leaves the L2-closest mode it is the
# less safe mode on every seed, under every weighting tuned on val (README "Which reading is the default").
# configs/dynflowdrive_paper.yaml is the literal reading the paper's tables run.
# vae_path: the folder `dynflowdrive pretrain-vae --data DIR --out runs/vae` writes (run it first).
world_model:
  kind: flow
  features: grid
  loss_modes: gt
  vae_path: runs/vae
selection:
  criterion: l2_rec_stability
