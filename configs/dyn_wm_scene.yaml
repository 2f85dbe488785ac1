# World-model design ablation (paper Table 4 "Flow WM"): the flow world model on the planner's own scene
# queries instead of frozen-VAE world features; the target is the planner's scene encoder on next_images,
# without gradient. No VAE is needed. The score head keeps the vanilla rule, as in dyn_wm.yaml
# (Table 4 compares world models without the selection).
world_model:
  kind: flow
  features: scene
selection:
  criterion: none
