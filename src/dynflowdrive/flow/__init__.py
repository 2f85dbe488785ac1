"""Rectified-flow math of the latent world model (docs/design.md sections 3.4 and 4), as pure functions.

- :mod:`~dynflowdrive.flow.path`: the anchor, the interpolation x_s, the flow target and the sampler velocity;
- :mod:`~dynflowdrive.flow.euler`: the K-step rollout that keeps every velocity (Euler, or torchdiffeq);
- :mod:`~dynflowdrive.flow.stability`: the mean angle between successive velocities.
"""

from dynflowdrive.flow.euler import euler_rollout, integrate
from dynflowdrive.flow.path import anchor, flow_target, interpolate, sampler_velocity
from dynflowdrive.flow.stability import stability

__all__ = ["anchor", "euler_rollout", "flow_target", "integrate", "interpolate", "sampler_velocity", "stability"]
