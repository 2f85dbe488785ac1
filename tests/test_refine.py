"""The second stage (model.refine): what it reads, what its loss moves, and what the checkpoint keeps."""

from __future__ import annotations

import pytest
import torch

from dynflowdrive.losses import trajectory_distance, winner_l1
from dynflowdrive.model.trajectory_decoder import RefineHead
from dynflowdrive.train.checkpoint import save_checkpoint
from dynflowdrive.train.module import PlannerModule
from tests.test_variants import fake_batch, tiny


def refine_and_plain() -> tuple[PlannerModule, PlannerModule]:
    """Vanilla modules with and without model.refine from the same seed, in eval mode."""
    torch.manual_seed(0)
    module = PlannerModule(tiny("vanilla", "model.refine=true")).eval()
    torch.manual_seed(0)
    return module, PlannerModule(tiny("vanilla")).eval()


def test_the_plan_starts_as_the_highest_scoring_mode_and_every_other_part_as_without_the_stage():
    batch = fake_batch()
    module, plain = refine_and_plain()
    state = module.planner.state_dict()
    for name, tensor in plain.planner.state_dict().items():
        assert torch.equal(state[name], tensor), name  # built last: the planner starts as the one without it
    assert {name for name in state if name not in plain.planner.state_dict()} == {
        "refine_head.net.0.weight", "refine_head.net.0.bias", "refine_head.net.2.weight", "refine_head.net.2.bias"}
    with torch.no_grad():
        output, reference = module.planner.forward_batch(batch), plain.planner.forward_batch(batch)
    assert reference.refined is None and output.refined is not None
    rows = torch.arange(len(batch.command))
    torch.testing.assert_close(output.best_trajectory, output.trajectories[rows, output.best_mode])
    torch.testing.assert_close(output.best_trajectory, reference.best_trajectory)


def test_no_loss_reaches_the_head_during_the_steps_and_the_optimiser_leaves_it_out():
    batch = fake_batch()
    module, plain = refine_and_plain()
    output, losses = module._losses(batch, stream="val")
    _, plain_losses = plain._losses(batch, stream="val")
    torch.testing.assert_close(losses["loss"], plain_losses["loss"])  # no term of its own
    assert output.refined is not None and not output.refined.requires_grad
    assert not any(p.requires_grad for p in module.planner.refine_head.parameters())
    from dynflowdrive.train.schedule import adamw

    optimised = {id(p) for group in adamw(module.parameters(), 1e-3, 0.0).param_groups for p in group["params"]}
    assert not any(id(p) in optimised for p in module.planner.refine_head.parameters())


def test_the_head_refines_the_mode_it_is_given_and_learns_a_known_offset():
    # the GT is the chosen mode moved 1 m forward and 0.5 m left: a few hundred steps learn that offset
    torch.manual_seed(0)
    head = RefineHead(width=8, num_future=6, scale=10.0).requires_grad_(True)  # as the refine stage does
    queries, trajectories = torch.randn(64, 3, 8), torch.randn(64, 3, 6, 3) * 5
    chosen = torch.randint(3, (64,))
    rows = torch.arange(64)
    gt = trajectories[rows, chosen] + torch.tensor([1.0, 0.5, 0.0])
    mask = torch.ones(64, 6, dtype=torch.bool)
    other = (chosen + 1) % 3
    for modes in (chosen, other):  # at zero residual, the plan is exactly the mode it is given
        torch.testing.assert_close(head(queries, trajectories, modes), trajectories[rows, modes])
    optimiser = torch.optim.Adam(head.parameters(), lr=3e-3)
    for _ in range(300):
        loss = winner_l1(head(queries, trajectories, chosen)[:, None], gt, mask, torch.zeros(64, dtype=torch.long))
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    error = trajectory_distance(head(queries, trajectories, chosen)[:, None], gt, mask)[:, 0]
    assert error.mean() < 0.15  # from 1.12 m (the offset's length) before training


def test_the_checkpoint_keeps_the_refine_head_and_the_exported_planner_plans_the_same(tmp_path):
    from dynflowdrive.train.checkpoint import load_planner
    from tests.fakes import predict
    from tests.test_variants import fake_data

    torch.manual_seed(0)
    module = PlannerModule(tiny("vanilla", "model.refine=true")).eval()
    with torch.no_grad():
        module.planner.refine_head.net[-1].bias.add_(0.2)
    planner, _ = load_planner(save_checkpoint(tmp_path / "export", module.planner, module.config))
    assert planner.refine_head is not None
    samples = fake_data(4, seed=3)
    exported, original = predict(planner, samples), predict(module.planner, samples)
    for key in original:
        assert (exported[key] == original[key]).all(), key


def test_the_stage_fits_the_head_alone_deterministically_and_lowers_the_plans_l1():
    from dynflowdrive.train.refine_stage import fit_refine_head, refine_inputs
    from tests.test_variants import fake_data

    data = fake_data(32, seed=5)
    torch.manual_seed(0)
    module = PlannerModule(tiny("vanilla", "model.refine=true", "train.refine_epochs=40"))
    before = {name: tensor.clone() for name, tensor in module.planner.state_dict().items()}
    inputs = refine_inputs(module.planner, data, module.config)
    assert inputs["features"].shape == (32, 32 + 6 * 3) and inputs["base"].shape == (32, 6, 3)
    history = fit_refine_head(module.planner, data, module.config)
    assert len(history) == 40 and history[-1] < 0.5 * history[0]
    after = module.planner.state_dict()
    moved = {name for name in after if not torch.equal(after[name], before[name])}
    assert moved and all(name.startswith("refine_head.") for name in moved)
    again = PlannerModule(tiny("vanilla", "model.refine=true", "train.refine_epochs=40"))
    again.planner.load_state_dict(before)
    assert fit_refine_head(again.planner, data, again.config) == history  # its own seeded generator
    for name, tensor in again.planner.state_dict().items():
        assert torch.equal(tensor, after[name]), name


def test_training_runs_the_stage_after_steps_identical_to_the_planner_without_it(tmp_path):
    from safetensors.torch import load_file

    from dynflowdrive.train.checkpoint import read_checkpoint
    from dynflowdrive.train.loop import train
    from dynflowdrive.train.refine_stage import fit_refine_head
    from tests.test_variants import fake_data

    data = fake_data(16, seed=4)
    plain_config = tiny("vanilla", "train.max_steps=4")
    config = tiny("vanilla", "model.refine=true", "train.refine_epochs=3", "train.max_steps=4")
    plain = load_file(str(train(plain_config, tmp_path / "plain", data, verbose=False)))
    refined = load_file(str(train(config, tmp_path / "refined", data, verbose=False)))
    for name, tensor in plain.items():  # the steps are the same, bit for bit
        assert torch.equal(tensor, refined[name]), name
    assert refined["refine_head.net.2.weight"].abs().sum() > 0  # fitted after them
    _, record = read_checkpoint(tmp_path / "refined" / "checkpoints" / "last")
    assert "train/refine_stage" in record["metrics"]
    # the stage is fit_refine_head on the trained planner, whose head training initialised from config.seed
    torch.manual_seed(config.seed)
    module = PlannerModule(config)
    module.planner.load_state_dict({**module.planner.state_dict(), **plain}, strict=True)
    fit_refine_head(module.planner, data, config)
    for name, tensor in module.planner.state_dict().items():
        assert torch.equal(tensor, refined[name]), name
    with pytest.raises(ValueError, match="model.refine is false"):
        fit_refine_head(PlannerModule(plain_config).planner, data, config)


def test_refine_without_stage_epochs_is_a_one_line_error_naming_the_field():
    from dynflowdrive.config import ConfigError

    with pytest.raises(ConfigError, match="train.refine_epochs") as error:
        tiny("vanilla", "model.refine=true", "train.refine_epochs=0")
    assert "\n" not in str(error.value)
