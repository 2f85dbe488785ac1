# The flow world model on the planner's own scene queries instead of frozen-VAE world features (paper Table 4
# "Flow WM"): the target is the planner's scene encoder on next_images, without gradient. No VAE is needed.
kind: flow
features: scene
