"""DynFlowDrive: an end-to-end driving planner guided by a flow-based latent world model."""

__version__ = "0.1.0"
