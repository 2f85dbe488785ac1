"""The rectified-flow path from the anchor to the next latent (docs/design.md section 3.4, paper eqs. 6-10).

- anchor a = (1 - alpha) z_t + alpha eps, eps ~ N(0, I)                                   (eq. 6)
- interpolation x_s = (1 - s) a + s z1, s in [0, 1]                                       (eq. 7)
- flow target, two parameterisations (``target``):
  ``displacement``: (1 - s)(z1 - a) = z1 - x_s, the remaining displacement, as the paper writes eq. 10;
  ``velocity``: z1 - a, the constant velocity of plain rectified flow.
- the velocity a sampler integrates from a network output F: F / (1 - s) for ``displacement`` (1 - s
  clipped from below, since the output vanishes at s = 1), F itself for ``velocity``.

Tensors are latents of any shape (B, ..., D) with a leading batch dimension B; the flow time ``s`` is a
Python float, a 0-d tensor, or a tensor of the leading batch dimensions (B,) or (B, M), broadcast over
the rest.
"""

from __future__ import annotations

from typing import Literal

from torch import Tensor

FlowTarget = Literal["displacement", "velocity"]
FLOW_TARGETS: tuple[str, ...] = ("displacement", "velocity")


def _check_target(target: str) -> None:
    if target not in FLOW_TARGETS:
        raise ValueError(f"target must be one of {', '.join(FLOW_TARGETS)}, got {target!r}")


def _same_shape(name: str, value: Tensor, like: Tensor, like_name: str) -> None:
    if value.shape != like.shape:
        raise ValueError(f"{name} must have the shape of {like_name} {tuple(like.shape)}, got {tuple(value.shape)}")


def broadcast_time(s: float | Tensor, like: Tensor) -> float | Tensor:
    """The flow time shaped to broadcast against ``like``.

    Args:
        s: a float, a 0-d tensor, or a tensor whose shape is a prefix of ``like.shape`` ((B,), (B, M), ...).
        like: (B, ..., D) latent.
    Returns:
        ``s`` itself (float or 0-d tensor), or ``s`` viewed as (B, ..., 1, 1) with ``like.ndim`` dimensions.
    """
    if not isinstance(s, Tensor) or s.ndim == 0:
        return s
    if s.ndim > like.ndim or like.shape[: s.ndim] != s.shape:
        raise ValueError(f"s must be a scalar or have leading dimensions of {tuple(like.shape)}, got {tuple(s.shape)}")
    return s.reshape(*s.shape, *([1] * (like.ndim - s.ndim)))


def anchor(z_t: Tensor, noise: Tensor, alpha: float) -> Tensor:
    """The noised anchor a = (1 - alpha) z_t + alpha eps (eq. 6).

    Args:
        z_t: (B, ..., D) current latent.
        noise: eps ~ N(0, I) of the same shape.
        alpha: perturbation strength in [0, 1].
    Returns:
        (B, ..., D) anchor.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    _same_shape("noise", noise, z_t, "z_t")
    return (1.0 - alpha) * z_t + alpha * noise


def interpolate(a: Tensor, z1: Tensor, s: float | Tensor) -> Tensor:
    """The point x_s = (1 - s) a + s z1 of the straight path (eq. 7): the anchor at s=0, the target at s=1.

    Args:
        a: (B, ..., D) anchor.
        z1: (B, ..., D) target latent z(t+1).
        s: flow time, scalar or (B,) / (B, M) leading dimensions.
    Returns:
        (B, ..., D).
    """
    _same_shape("z1", z1, a, "a")
    s = broadcast_time(s, a)
    return (1 - s) * a + s * z1


def flow_target(a: Tensor, z1: Tensor, s: float | Tensor, target: FlowTarget) -> Tensor:
    """What the network is trained to output at x_s (eq. 10).

    Args:
        a: (B, ..., D) anchor.
        z1: (B, ..., D) target latent.
        s: flow time, scalar or leading dimensions; only ``displacement`` uses it.
        target: ``displacement`` (1 - s)(z1 - a), or ``velocity`` z1 - a.
    Returns:
        (B, ..., D).
    """
    _check_target(target)
    _same_shape("z1", z1, a, "a")
    if target == "velocity":
        return z1 - a
    return (1 - broadcast_time(s, a)) * (z1 - a)


def sampler_velocity(output: Tensor, s: float | Tensor, target: FlowTarget, min_remaining: float = 0.01) -> Tensor:
    """The velocity dz/ds a sampler integrates, from the network output F at time s.

    With ``displacement`` the network predicts the remaining displacement (1 - s)(z1 - a), so the velocity
    is F / (1 - s); 1 - s is clipped to ``min_remaining`` so that s -> 1 stays finite (an Euler rollout of
    K steps evaluates s <= 1 - 1/K only, so the clip never acts there when 1/K >= min_remaining).

    Args:
        output: (B, ..., D) network output F.
        s: flow time, scalar or leading dimensions of ``output``.
        target: the parameterisation the network was trained with.
        min_remaining: lower clip of 1 - s, in (0, 1).
    Returns:
        (B, ..., D) velocity.
    """
    _check_target(target)
    if target == "velocity":
        return output
    if not 0.0 < min_remaining < 1.0:
        raise ValueError(f"min_remaining must be in (0, 1), got {min_remaining}")
    s = broadcast_time(s, output)
    remaining = (1 - s).clamp(min=min_remaining) if isinstance(s, Tensor) else max(1.0 - s, min_remaining)
    return output / remaining
