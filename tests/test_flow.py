"""The flow path, the K-step rollout and the stability measure, on cases with answers known on paper."""

from __future__ import annotations

import math

import pytest
import torch

from dynflowdrive.flow.euler import euler_rollout, integrate
from dynflowdrive.flow.path import anchor, flow_target, interpolate, sampler_velocity
from dynflowdrive.flow.stability import stability

STEPS = (1, 3, 5, 10)


@pytest.fixture
def path_ends() -> tuple[torch.Tensor, torch.Tensor]:
    """An anchor and a target latent (B=2, N=3, D=4)."""
    generator = torch.Generator().manual_seed(0)
    return torch.randn(2, 3, 4, generator=generator), torch.randn(2, 3, 4, generator=generator)


def test_anchor_mixes_latent_and_noise():
    z, noise = torch.full((1, 2, 2), 2.0), torch.full((1, 2, 2), -1.0)
    assert torch.allclose(anchor(z, noise, 0.25), torch.full((1, 2, 2), 0.75 * 2.0 - 0.25))
    assert torch.equal(anchor(z, noise, 0.0), z)
    assert torch.equal(anchor(z, noise, 1.0), noise)


def test_interpolation_endpoints_and_midpoint(path_ends):
    a, z1 = path_ends
    assert torch.equal(interpolate(a, z1, 0.0), a)
    assert torch.equal(interpolate(a, z1, 1.0), z1)
    s = torch.tensor([0.0, 1.0])  # one time per sample
    both = interpolate(a, z1, s)
    assert torch.equal(both[0], a[0]) and torch.equal(both[1], z1[1])
    assert torch.allclose(interpolate(a, z1, 0.5), (a + z1) / 2)


def test_displacement_target_is_remaining_displacement(path_ends):
    a, z1 = path_ends
    s = torch.tensor([0.3, 0.8])
    x_s = interpolate(a, z1, s)
    assert torch.allclose(flow_target(a, z1, s, "displacement"), z1 - x_s, atol=1e-6)  # (1-s)(z1-a) = z1 - x_s
    assert torch.allclose(flow_target(a, z1, s, "velocity"), z1 - a)


@pytest.mark.parametrize("num_steps", STEPS)
@pytest.mark.parametrize("target", ["displacement", "velocity"])
def test_exact_field_carries_anchor_to_target(path_ends, target, num_steps):
    a, z1 = path_ends

    def exact_output(z: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        # the network a perfect fit would be: the remaining displacement z1 - z, or the constant z1 - a
        output = z1 - z if target == "displacement" else z1 - a
        return sampler_velocity(output, s, target)

    final, velocities = euler_rollout(exact_output, a, num_steps)
    assert torch.allclose(final, z1, atol=1e-5)
    assert velocities.shape == (num_steps, 2, 3, 4)
    assert torch.allclose(velocities, (z1 - a).expand(num_steps, -1, -1, -1), atol=1e-5)  # straight path
    assert stability(velocities).abs().max() < 1e-3


def test_paper_form_of_displacement_target_also_integrates_exactly(path_ends):
    a, z1 = path_ends
    final, _ = euler_rollout(lambda z, s: sampler_velocity((1 - s) * (z1 - a), s, "displacement"), a, 5)
    assert torch.allclose(final, z1, atol=1e-5)


def test_sampler_velocity_clips_remaining_time():
    output = torch.ones(2, 1, 1)
    v = sampler_velocity(output, torch.tensor([0.5, 1.0]), "displacement", min_remaining=0.01)
    assert v.flatten().tolist() == pytest.approx([2.0, 100.0])
    assert torch.equal(sampler_velocity(output, 0.99999, "velocity"), output)


@pytest.mark.parametrize("num_steps", STEPS)
def test_constant_field_integrates_to_z0_plus_c(num_steps):
    z0, c = torch.tensor([[1.0, -2.0]]), torch.tensor([[0.5, 3.0]])
    final, velocities = euler_rollout(lambda z, s: c.expand_as(z), z0, num_steps)
    assert torch.allclose(final, z0 + c, atol=1e-6)
    assert torch.equal(velocities, c.expand(num_steps, 1, 2))


@pytest.mark.parametrize("num_steps", STEPS)
def test_field_3s2_by_euler(num_steps):
    # left Riemann sum of 3 s^2 on k/K: (K-1)(2K-1) / (2 K^2)
    final, velocities = euler_rollout(lambda z, s: 3 * s**2 * torch.ones_like(z), torch.zeros(1, 1), num_steps)
    expected = (num_steps - 1) * (2 * num_steps - 1) / (2 * num_steps**2)
    assert final.item() == pytest.approx(expected, abs=1e-6)
    assert velocities[:, 0, 0].tolist() == pytest.approx([3 * (k / num_steps) ** 2 for k in range(num_steps)])


def test_field_3s2_is_072_for_five_steps():
    final, _ = euler_rollout(lambda z, s: 3 * s**2 * torch.ones_like(z), torch.zeros(1, 1), 5)
    assert final.item() == pytest.approx(0.72, abs=1e-6)


@pytest.mark.parametrize("solver", ["midpoint", "rk4", "dopri5"])
def test_torchdiffeq_solvers_integrate_3s2_to_one(solver):
    pytest.importorskip("torchdiffeq")
    final, velocities = integrate(lambda z, s: 3 * s**2 * torch.ones_like(z), torch.zeros(1, 1), 5, solver)
    # midpoint sums 3 ((k + 1/2)/K)^2 / K = 1 - 1/(4 K^2) = 0.99; rk4 and dopri5 are exact for a quadratic
    assert final.item() == pytest.approx(0.99 if solver == "midpoint" else 1.0, abs=1e-5)
    assert velocities.shape == (5, 1, 1)
    assert velocities.mean().item() == pytest.approx(final.item(), abs=1e-5)  # mean velocities over unit time


def test_euler_through_integrate_matches_euler_rollout():
    field = lambda z, s: torch.sin(z) + s  # noqa: E731
    z0 = torch.linspace(-1, 1, 6).reshape(2, 3)
    for a, b in zip(integrate(field, z0, 4, "euler"), euler_rollout(field, z0, 4), strict=True):
        assert torch.equal(a, b)


def test_stability_zero_for_parallel_velocities():
    v = torch.tensor([1.0, 2.0, -1.0])
    velocities = torch.stack([v, 3 * v, 0.5 * v, 10 * v])[:, None]  # (K=4, B=1, 3): same direction
    assert stability(velocities).item() == pytest.approx(0.0, abs=1e-3)


def test_stability_zero_for_one_step():
    assert torch.equal(stability(torch.randn(1, 3, 5, 2)), torch.zeros(3))


def test_stability_quarter_pi_for_one_right_angle_in_three_steps():
    e1, e2 = torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0])
    velocities = torch.stack([e1, 2 * e1, e2])[:, None]  # angles 0 and pi/2 -> mean pi/4
    assert stability(velocities).item() == pytest.approx(math.pi / 4, abs=1e-6)


def test_stability_flattens_tokens_and_keeps_batch_dims():
    # two tokens turning in opposite ways cancel nothing: the angle is of the flattened (N*D) vector
    first = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # (N=2, D=2)
    second = torch.tensor([[0.0, 1.0], [0.0, 1.0]])
    velocities = torch.stack([first, second])[:, None, None].expand(2, 2, 3, 2, 2)  # (K, B, M, N, D)
    angles = stability(velocities, batch_dims=2)
    assert angles.shape == (2, 3)
    assert torch.allclose(angles, torch.full((2, 3), math.pi / 2))


def test_shape_errors_are_clear(path_ends):
    a, z1 = path_ends
    with pytest.raises(ValueError, match=r"z1 must have the shape of a \(2, 3, 4\), got \(2, 3\)"):
        interpolate(a, z1[..., 0], 0.5)
    with pytest.raises(ValueError, match=r"s must be a scalar or have leading dimensions of \(2, 3, 4\), got \(3,\)"):
        interpolate(a, z1, torch.rand(3))
    with pytest.raises(ValueError, match="target must be one of displacement, velocity, got 'noise'"):
        flow_target(a, z1, 0.5, "noise")
    with pytest.raises(ValueError, match="alpha must be in"):
        anchor(a, z1, 1.5)
    with pytest.raises(ValueError, match="num_steps must be an integer >= 1, got 0"):
        euler_rollout(lambda z, s: z, a, 0)
    with pytest.raises(ValueError, match=r"velocity must return the shape of z \(2, 3, 4\), got \(2, 3\)"):
        euler_rollout(lambda z, s: z[..., 0], a, 2)
    with pytest.raises(ValueError, match="solver must be one of"):
        integrate(lambda z, s: z, a, 2, "leapfrog")
    with pytest.raises(ValueError, match=r"velocities must be \(K, \*batch, ...\)"):
        stability(torch.zeros(3), batch_dims=1)
