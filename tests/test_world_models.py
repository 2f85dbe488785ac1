"""The flow and static latent world models on a toy conditional problem, batching and projection counts.

Toy world: Ns=4 tokens of width D=8, M=3 candidate trajectories of T=3 waypoints per sample, and the next
latent z1 = z0 + f(T) with f = 2 tanh(linear map) of the scaled trajectory, fixed at random. A model that ignores the
trajectory cannot beat the zero-step prediction z0 by much: the modes' f differ.
"""

from __future__ import annotations

import dataclasses
import importlib.util

import pytest
import torch

from dynflowdrive.config import WorldModelConfig
from dynflowdrive.model.flow_world_model import FlowWorldModel
from dynflowdrive.model.static_world_model import StaticWorldModel
from dynflowdrive.selection import reconstruction_error

TOKENS, WIDTH, FUTURE, MODES, BATCH = 4, 8, 3, 3, 16
SMALL = WorldModelConfig(kind="flow", width=32, layers=2, heads=2, feedforward=64, trajectory_scale=10.0)
# the convolutional field on the same toy: its Ns = 4 tokens read as one camera's 2 x 2 latent grid
CONV = dataclasses.replace(SMALL, field="conv", features="grid", grid=(2, 2))
STEPS = 400
# Seeded reference values (torch 2.14.1 CPU, one thread, toy seeds 0 and 1, 400 Adam steps at lr 3e-3,
# alpha 0.1): zero-step MSE 0.94-0.96; L_flow over the last 20 steps about 0.010 (displacement) and 0.020
# (velocity); rollout MSE 2-4 % of the zero-step MSE. The bounds leave two to three times that.
FLOW_LOSS_BOUND = 0.05
RECONSTRUCTION_RATIO = 0.1

pytestmark = pytest.mark.usefixtures("one_thread")  # tiny models: one thread is faster


def toy_problem(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """z0 (B, Ns, D), trajectories (B, M, T, 3) in metres / radians, z1 (B, M, Ns, D)."""
    generator = torch.Generator().manual_seed(seed)
    z0 = torch.randn(BATCH, TOKENS, WIDTH, generator=generator)
    trajectories = torch.randn(BATCH, MODES, FUTURE, 3, generator=generator) * torch.tensor([10.0, 3.0, 0.3])
    mixing = torch.randn(FUTURE * 3, TOKENS * WIDTH, generator=generator) / 3.0
    scaled = trajectories / torch.tensor([10.0, 10.0, 1.0])
    change = 2.0 * torch.tanh(scaled.flatten(2) @ mixing).reshape(BATCH, MODES, TOKENS, WIDTH)
    return z0, trajectories, z0[:, None] + change


def fit(model: torch.nn.Module, loss_fn, steps: int = STEPS) -> list[float]:
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for _ in range(steps):
        loss = loss_fn()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        history.append(loss.item())
    return history


def flow_loss_all_modes(model: FlowWorldModel, z0, trajectories, z1, generator) -> torch.Tensor:
    # z1 differs per mode here, so each mode is its own row: fold M into the batch with one mode each
    rows = trajectories.reshape(BATCH * MODES, 1, FUTURE, 3)
    starts = z0[:, None].expand(-1, MODES, -1, -1).reshape(BATCH * MODES, TOKENS, WIDTH)
    return model.flow_loss(starts, z1.reshape(BATCH * MODES, TOKENS, WIDTH), rows, generator=generator).mean()


@pytest.mark.parametrize(("target", "modulation", "base"), [
    ("displacement", False, SMALL), ("velocity", False, SMALL), ("displacement", True, SMALL),
    ("displacement", False, CONV), ("velocity", False, CONV)])
def test_flow_model_learns_trajectory_conditioned_transition(target, modulation, base):
    torch.manual_seed(0)
    z0, trajectories, z1 = toy_problem()
    config = dataclasses.replace(base, target=target, trajectory_modulation=modulation)
    model = FlowWorldModel(config, WIDTH, TOKENS, FUTURE)
    if config.field == "transformer":  # the paper's reading: no such weights
        assert (model.network.trajectory_modulation is not None) == modulation
    zero_step = reconstruction_error(z0[:, None].expand_as(z1).reshape(-1, 1, TOKENS, WIDTH),
                                     z1.reshape(-1, TOKENS, WIDTH)).mean().item()
    with torch.no_grad():
        before = reconstruction_error(model.rollout(z0, trajectories).final.reshape(-1, 1, TOKENS, WIDTH),
                                      z1.reshape(-1, TOKENS, WIDTH)).mean().item()
    generator = torch.Generator().manual_seed(1)
    history = fit(model, lambda: flow_loss_all_modes(model, z0, trajectories, z1, generator))
    final_loss = sum(history[-20:]) / 20
    assert final_loss < FLOW_LOSS_BOUND, f"L_flow {final_loss:.4f} after {STEPS} steps"
    assert final_loss < history[0] / 10
    with torch.no_grad():
        rollout = model.rollout(z0, trajectories)
        error = ((rollout.final - z1) ** 2).mean().item()
        shuffled = model.rollout(z0, trajectories.roll(1, dims=1)).final  # each mode gets another's trajectory
        wrong = ((shuffled - z1) ** 2).mean().item()
    assert error < RECONSTRUCTION_RATIO * zero_step, f"rollout MSE {error:.4f}, zero-step {zero_step:.4f}"
    assert error < RECONSTRUCTION_RATIO * before
    assert wrong > 5 * error  # the rollout follows the trajectory it is given
    assert rollout.velocities.shape == (SMALL.num_steps, BATCH, MODES, TOKENS, WIDTH)
    assert rollout.stability.shape == (BATCH, MODES)


def test_static_model_regresses_the_next_latent():
    torch.manual_seed(0)
    z0, trajectories, z1 = toy_problem()
    model = StaticWorldModel(SMALL, WIDTH, TOKENS, FUTURE)
    with torch.no_grad():
        assert torch.allclose(model(z0, trajectories), z0[:, None].expand_as(z1))  # untrained: nothing changes
    zero_step = ((z0[:, None] - z1) ** 2).mean().item()
    history = fit(model, lambda: ((model(z0, trajectories) - z1) ** 2).mean())
    assert history[-1] < RECONSTRUCTION_RATIO * zero_step, f"L_rec {history[-1]:.4f}, zero-step {zero_step:.4f}"


def count_calls(module: torch.nn.Module) -> list[int]:
    calls = [0]
    module.register_forward_hook(lambda *_: calls.__setitem__(0, calls[0] + 1))
    return calls


NO_TORCHDIFFEQ = importlib.util.find_spec("torchdiffeq") is None


@pytest.mark.parametrize(("solver", "evaluations_per_step"), [
    ("euler", 1),
    pytest.param("rk4", 4, marks=pytest.mark.skipif(NO_TORCHDIFFEQ, reason="needs torchdiffeq (the ode extra)"))])
def test_condition_projected_once_per_rollout(solver, evaluations_per_step):
    config = dataclasses.replace(SMALL, num_steps=5, solver=solver)
    model = FlowWorldModel(config, WIDTH, TOKENS, FUTURE)
    z0, trajectories, _ = toy_problem()
    projections = count_calls(model.network.condition)
    key_value_layers = [count_calls(layer) for layer in model.network.condition.keys_values]
    first_block = count_calls(model.network.blocks[0])
    model.rollout(z0, trajectories)
    assert projections[0] == 1
    assert [calls[0] for calls in key_value_layers] == [1] * config.layers
    assert first_block[0] == 5 * evaluations_per_step  # the network itself runs every step


@pytest.mark.parametrize("config", [SMALL, CONV], ids=["transformer", "conv"])
def test_batched_over_modes_matches_per_mode_calls(config):
    torch.manual_seed(0)
    model = FlowWorldModel(config, WIDTH, TOKENS, FUTURE).eval()
    for parameter in model.parameters():  # the zero-initialised modulation would hide the time input
        parameter.data.add_(0.05 * torch.randn_like(parameter))
    z0, trajectories, _ = toy_problem()
    with torch.no_grad():
        batched = model.rollout(z0, trajectories)
        for mode in range(MODES):
            alone = model.rollout(z0, trajectories[:, mode : mode + 1])
            assert torch.allclose(batched.final[:, mode], alone.final[:, 0], atol=1e-5)
            assert torch.allclose(batched.velocities[:, :, mode], alone.velocities[:, :, 0], atol=1e-5)
        static = StaticWorldModel(SMALL, WIDTH, TOKENS, FUTURE).eval()
        for parameter in static.parameters():
            parameter.data.add_(0.05 * torch.randn_like(parameter))
        together = static(z0, trajectories)
        for mode in range(MODES):
            assert torch.allclose(together[:, mode], static(z0, trajectories[:, mode : mode + 1])[:, 0], atol=1e-5)


def test_rollout_from_anchor_is_seeded_and_from_current_is_deterministic():
    z0, trajectories, _ = toy_problem()
    anchored = FlowWorldModel(dataclasses.replace(SMALL, rollout_start="anchor"), WIDTH, TOKENS, FUTURE)
    with torch.no_grad():
        first = anchored.rollout(z0, trajectories, generator=torch.Generator().manual_seed(3)).final
        again = anchored.rollout(z0, trajectories, generator=torch.Generator().manual_seed(3)).final
        other = anchored.rollout(z0, trajectories, generator=torch.Generator().manual_seed(4)).final
    assert torch.equal(first, again) and not torch.allclose(first, other)
    current = FlowWorldModel(SMALL, WIDTH, TOKENS, FUTURE)
    with torch.no_grad():
        assert torch.equal(current.rollout(z0, trajectories).final, current.rollout(z0, trajectories).final)


def test_shape_errors_name_the_expected_shapes():
    model = FlowWorldModel(SMALL, WIDTH, TOKENS, FUTURE)
    z0, trajectories, z1 = toy_problem()
    with pytest.raises(ValueError, match=r"z_t must be \(B, Ns, D\) = \(B, 4, 8\), got \(16, 4, 7\)"):
        model.rollout(z0[..., :7], trajectories)
    with pytest.raises(ValueError, match=r"trajectories must be \(B, M, T, 3\) with B=16, T=3, got \(16, 3, 2, 3\)"):
        model.rollout(z0, trajectories[:, :, :2])
    with pytest.raises(ValueError, match=r"z_next must be \(B, Ns, D\)"):
        model.flow_loss(z0, z1[..., :7], trajectories)
    with pytest.raises(ValueError, match=r"per-trajectory z_next must be \(B, M, Ns, D\) = \(16, 3, 4, 8\), got "
                                         r"\(16, 2, 4, 8\)"):
        model.flow_loss(z0, z1[:, :2], trajectories)
    assert model.flow_loss(z0, z1, trajectories).shape == (16, 3)  # one target per trajectory
    with pytest.raises(ValueError, match=r"z_t must be \(B, Ns, D\)"):
        StaticWorldModel(SMALL, WIDTH, TOKENS, FUTURE)(z0[0], trajectories)


def test_zero_time_share_trains_the_first_step_where_the_rollout_starts():
    z0, trajectories, z1 = toy_problem()
    # every sample at s = 0, no anchor noise, the velocity target: L_flow is F(z_t, 0 | T) against z1 - z_t
    config = dataclasses.replace(SMALL, zero_time_share=1.0, alpha=0.0, target="velocity")
    model = FlowWorldModel(config, WIDTH, TOKENS, FUTURE)
    loss = model.flow_loss(z0, z1, trajectories, generator=torch.Generator().manual_seed(0))  # (B, M)
    condition = model.condition(z0, trajectories)
    start = z0[:, None].expand_as(z1)
    output = model.velocity_output(start, torch.zeros(BATCH, MODES), condition)
    assert torch.allclose(loss, (output - (z1 - start)).pow(2).mean(dim=(2, 3)), atol=1e-6)
    # and the paper's setting (share 0) draws eps and s only, as before the switch existed
    paper = FlowWorldModel(SMALL, WIDTH, TOKENS, FUTURE)
    generator, reference = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    paper.flow_loss(z0, z1, trajectories, generator=generator)
    torch.randn((BATCH, MODES, TOKENS, WIDTH), generator=reference)
    torch.rand((BATCH, MODES), generator=reference)
    assert torch.equal(generator.get_state(), reference.get_state())
    with pytest.raises(ValueError, match=r"zero_time_share must be in \[0.0, 1.0\], got 1.5"):
        WorldModelConfig(zero_time_share=1.5)


def test_conv_field_reads_each_cameras_grid_and_needs_the_grid_features():
    # two cameras of 2 x 3 cells: tokens are view-major, row-major, and a cell of one camera never reaches the
    # other camera's output (the convolution runs per camera)
    config = dataclasses.replace(CONV, grid=(2, 3))
    model = FlowWorldModel(config, WIDTH, 12, FUTURE).eval()
    z0 = torch.randn(2, 12, WIDTH)
    trajectories = torch.randn(2, 1, FUTURE, 3)
    x = torch.randn(2, 1, 12, WIDTH, requires_grad=True)
    output = model.velocity_output(x, torch.full((2, 1), 0.3), model.condition(z0, trajectories))
    output[:, :, :6].sum().backward()  # the first camera's six cells
    assert x.grad[:, :, :6].abs().sum() > 0 and torch.equal(x.grad[:, :, 6:], torch.zeros_like(x.grad[:, :, 6:]))
    with pytest.raises(ValueError, match=r"Ns = cameras x grid cells, got Ns=10 for grid \[2, 3\]"):
        FlowWorldModel(config, WIDTH, 10, FUTURE)
    with pytest.raises(ValueError, match=r"field conv needs features: grid .*got features 'vae'"):
        WorldModelConfig(field="conv")


def test_every_shipped_config_names_a_mapped_world_model_that_gives_what_the_config_asks():
    # world_model.kind is checked against WORLD_MODELS and the classes' declarations when a run starts, not when
    # the config is composed (config.py cannot import model code): every shipped group file passes that check
    from dynflowdrive.compose import compose_config, options
    from dynflowdrive.config import ConfigError
    from dynflowdrive.model.world_models import WORLD_MODELS, check_world_model

    assert WORLD_MODELS == {"none": None, "static": StaticWorldModel, "flow": FlowWorldModel}
    asked = set()
    for group in ("world_model", "experiment"):
        for name in options(group):
            for scale in ([], ["scale=small"]):  # a row that needs cached latents composes with its scale
                try:
                    config = compose_config([f"{group}={name}", *scale])
                    break
                except ConfigError:
                    continue
            else:
                pytest.fail(f"{group}={name} composes with no scale")
            world_class = check_world_model(config)
            asked.add((config.world_model.kind, config.selection.criterion, config.world_model.ego_warp))
            assert world_class is WORLD_MODELS[config.world_model.kind]
    assert {("flow", "l2_rec_stability", True), ("static", "none", False), ("none", "none", False)} <= asked
