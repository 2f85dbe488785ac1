# DynFlowDrive◇ (paper Table 1): dynflowdrive.yaml with the ego status (speed, acceleration, yaw rate, ...)
# entering the trajectory queries, following BEV-Planner++.
# vae_path: the folder `dynflowdrive pretrain-vae --data DIR --out runs/vae` writes (run it first).
model:
  ego_status: true
world_model:
  kind: flow
  features: vae
  vae_path: runs/vae
selection:
  criterion: l2_rec_stability
