"""DynFlowDrive: an end-to-end driving planner guided by a flow-based latent world model."""

from dynflowdrive.numpy_dispatch import cap_before_import

cap_before_import()  # the synthetic world is the same files on every x86-64 machine (numpy_dispatch.py)

__version__ = "0.1.0"
