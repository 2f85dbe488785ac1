# DynFlowDrive, the paper's literal reading = Dyn-WM + MS (paper Table 3 last row, Table 4 "+ World Feat.
# Design", Table 5 "+ Flow Stab."): the flow world model on frozen-VAE world features trains the planner through L_rec (0.2) and L_flow (0.1),
# and the stability-aware criterion C_n = L_traj,n + L_rec,n + 0.1 S_n picks n*, the score head's target.
# L_traj stays on the L2-closest mode (selection.trajectory_winner: closest, the default).
# The paper's tables (`ablate --suite paper`) run this file; configs/dynflowdrive.yaml is the recommended
# reading (docs/world_model.md).
# vae_path: the folder `dynflowdrive pretrain-vae --data DIR --out runs/vae` writes (run it first).
world_model:
  kind: flow
  features: vae
  vae_path: runs/vae
selection:
  criterion: l2_rec_stability
