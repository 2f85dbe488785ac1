# Component ablation, "MS only" (paper Table 3 row 4: Dyn-WM unchecked, MS checked).
# The stability-aware selection needs a flow to roll out (S_n comes from its velocities), so the flow
# world model is still built and trained, but it does not act as a world model on the planner: it reads
# the scene queries and trajectories detached (world_model.planner_gradient: false), so L_rec and L_flow
# train only the world features and the flow. The planner feels the flow only through n*, the mode of
# C_n = L_traj,n + L_rec,n + 0.1 S_n that supervises the score head. Against dynflowdrive.yaml this
# isolates the selection; against dyn_wm.yaml it isolates the world model's gradient on the planner.
# vae_path: the folder `dynflowdrive pretrain-vae --data DIR --out runs/vae` writes (run it first).
world_model:
  kind: flow
  features: vae
  vae_path: runs/vae
  planner_gradient: false
selection:
  criterion: l2_rec_stability
