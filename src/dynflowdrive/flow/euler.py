"""The K-step rollout of dz/ds = v(z, s) from s=0 to s=1 that keeps every velocity (docs/design.md section 3.4).

Euler is the reference (paper eq. 12): z_{k+1} = z_k + (1/K) v(z_k, s_k), s_k = k/K, and the K velocities
v(z_k, s_k) feed the stability measure. torchdiffeq's solvers are an alternative on the same grid of K
steps; their per-step velocity is the mean velocity over the step, (z_{k+1} - z_k) K, which is exactly
v(z_k, s_k) for Euler.

The velocity function takes the latent z (B, ..., D) and the flow time s as a 0-d tensor and returns a
tensor shaped like z. Gradients flow through every step (no adjoint).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from dynflowdrive.config import SOLVERS, Solver
from dynflowdrive.errors import MissingDependencyError
from dynflowdrive.flow.stability import stability

VelocityFn = Callable[[Tensor, Tensor], Tensor]
ADAPTIVE_RTOL, ADAPTIVE_ATOL = 1e-5, 1e-6  # dopri5 tolerances


@dataclass
class FlowRollout:
    """A K-step rollout per sample and mode.

    Attributes:
        final: (B, M, Ns, D) the predicted z_w(t+1).
        velocities: (K, B, M, Ns, D) the velocity of every step.
    """

    final: Tensor
    velocities: Tensor

    @property
    def stability(self) -> Tensor:
        """(B, M) mean angle between successive velocities, radians (eq. 13)."""
        return stability(self.velocities, batch_dims=2)


def _check_steps(num_steps: int) -> None:
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps must be an integer >= 1, got {num_steps!r}")


def _checked_velocity(velocity: VelocityFn, z: Tensor, s: Tensor) -> Tensor:
    v = velocity(z, s)
    if v.shape != z.shape:
        raise ValueError(f"velocity must return the shape of z {tuple(z.shape)}, got {tuple(v.shape)}")
    return v


def euler_rollout(velocity: VelocityFn, z0: Tensor, num_steps: int) -> tuple[Tensor, Tensor]:
    """Integrate dz/ds = velocity(z, s) from s=0 to s=1 in num_steps equal Euler steps.

    Args:
        velocity: (z (B, ..., D), s 0-d tensor) -> (B, ..., D).
        z0: (B, ..., D) start latent.
        num_steps: K >= 1.
    Returns:
        z1: (B, ..., D) final latent.
        velocities: (K, B, ..., D), v(z_k, s_k) of each step.
    """
    _check_steps(num_steps)
    step = 1.0 / num_steps
    z, velocities = z0, []
    for k in range(num_steps):
        s = torch.full((), k * step, dtype=z0.dtype, device=z0.device)  # made on the device: no host copy
        v = _checked_velocity(velocity, z, s)
        z = z + step * v  # eq. 12
        velocities.append(v)
    return z, torch.stack(velocities)


def odeint_rollout(velocity: VelocityFn, z0: Tensor, num_steps: int, method: str) -> tuple[Tensor, Tensor]:
    """Integrate with a torchdiffeq solver, reporting the state on the grid s_k = k/K.

    Fixed-grid methods (``midpoint``, ``rk4``, ``euler``) take one step per grid interval; ``dopri5`` adapts
    its steps inside each interval (rtol 1e-5, atol 1e-6).

    Args:
        velocity: (z (B, ..., D), s 0-d tensor) -> (B, ..., D).
        z0: (B, ..., D) start latent.
        num_steps: K >= 1 grid intervals.
        method: a torchdiffeq method name.
    Returns:
        z1: (B, ..., D) final latent.
        velocities: (K, B, ..., D), the mean velocity (z_{k+1} - z_k) K of each interval.
    """
    _check_steps(num_steps)
    try:
        from torchdiffeq import odeint
    except ImportError as error:  # an optional dependency (the `ode` extra)
        raise MissingDependencyError(f"world_model.solver {method!r} needs torchdiffeq, which is not installed "
                                     "(pip install 'dynflowdrive[ode]')") from error
    grid = torch.linspace(0.0, 1.0, num_steps + 1, dtype=z0.dtype, device=z0.device)  # (K+1,)
    options = {"rtol": ADAPTIVE_RTOL, "atol": ADAPTIVE_ATOL} if method == "dopri5" else {}
    states = odeint(lambda s, z: _checked_velocity(velocity, z, s), z0, grid, method=method, **options)
    # states: (K+1, B, ..., D) on the grid
    return states[-1], (states[1:] - states[:-1]) * num_steps


def integrate(velocity: VelocityFn, z0: Tensor, num_steps: int, solver: Solver = "euler") -> tuple[Tensor, Tensor]:
    """The rollout by the chosen solver: :func:`euler_rollout` (reference) or :func:`odeint_rollout`.

    Args:
        velocity: (z (B, ..., D), s 0-d tensor) -> (B, ..., D).
        z0: (B, ..., D) start latent.
        num_steps: K >= 1.
        solver: ``euler`` (the package's own loop) or ``midpoint`` / ``rk4`` / ``dopri5`` (torchdiffeq).
    Returns:
        z1: (B, ..., D) final latent.
        velocities: (K, B, ..., D).
    """
    if solver == "euler":
        return euler_rollout(velocity, z0, num_steps)
    if solver in SOLVERS:
        return odeint_rollout(velocity, z0, num_steps, solver)
    raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
