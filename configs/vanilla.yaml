# Component ablation, row 1 (paper Table 3: no Static-WM, no Dyn-WM, no MS): the planner alone.
# L = L_traj + 0.5 L_score, the score head supervised by the L2-closest mode. These are the code defaults;
# the file spells them out so the ablation has one config per row.
world_model:
  kind: none
selection:
  criterion: none
