"""The training-only route head (loss.route_weight): its loss, its gradient path, and what the checkpoint keeps."""

from __future__ import annotations

import pytest
import torch

from dynflowdrive.model.route_head import RouteHead, route_l1
from dynflowdrive.train.checkpoint import save_checkpoint
from dynflowdrive.train.module import PlannerModule
from tests.test_variants import fake_batch, tiny

ROUTE = ("data.route_points=4",)  # the fake samples' route length


def test_route_l1_by_hand_and_a_shape_mismatch_names_both_shapes():
    predicted = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])
    route = torch.tensor([[[0.0, 2.0], [3.0, 0.0]]])
    assert route_l1(predicted, route).item() == pytest.approx((1 + 0 + 0 + 4) / 4)
    with pytest.raises(ValueError, match=r"route must be \(1, 2, 2\).*got \(1, 3, 2\)"):
        route_l1(predicted, torch.zeros(1, 3, 2))


def test_the_head_reads_the_command_and_scales_its_output():
    torch.manual_seed(0)
    head = RouteHead(width=8, route_points=5, scale=10.0)
    scene = torch.randn(2, 3, 8)
    out = head(scene, torch.tensor([0, 1]))
    assert out.shape == (2, 5, 2)
    same_scene = head(scene[:1].expand(2, -1, -1), torch.tensor([0, 1]))
    assert not torch.allclose(same_scene[0], same_scene[1])  # the command names the junction's branch
    with torch.no_grad():
        head.scale = 1.0
    torch.testing.assert_close(head(scene, torch.tensor([0, 1])), out / 10)


def test_the_route_term_is_added_with_its_weight_and_trains_the_scene_encoder():
    batch = fake_batch()
    torch.manual_seed(0)
    module = PlannerModule(tiny("vanilla", *ROUTE, "loss.route_weight=2.0")).eval()
    output, losses = module._losses(batch, stream="val")
    expected_route = route_l1(module.route_head(output.scene, batch.command), batch.route)
    torch.testing.assert_close(losses["route"], expected_route)
    torch.manual_seed(0)
    plain = PlannerModule(tiny("vanilla", *ROUTE)).eval()
    _, plain_losses = plain._losses(batch, stream="val")
    assert plain.route_head is None and plain_losses["route"].item() == 0
    torch.testing.assert_close(losses["loss"], plain_losses["loss"] + 2.0 * expected_route)
    # the route's gradient reaches the planner's scene encoder, never its trajectory head
    module.zero_grad()
    losses["route"].backward()
    encoder = [p.grad for p in module.planner.encoder.parameters() if p.grad is not None]
    assert encoder and any(g.abs().sum() > 0 for g in encoder)
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in module.planner.decoder.parameters())


def test_the_planner_starts_as_vanillas_and_the_exported_checkpoint_holds_no_route_head(tmp_path):
    torch.manual_seed(0)
    module = PlannerModule(tiny("vanilla", *ROUTE, "loss.route_weight=1.0"))
    torch.manual_seed(0)
    vanilla = PlannerModule(tiny("vanilla", *ROUTE))
    for (name, a), (_, b) in zip(module.planner.state_dict().items(), vanilla.planner.state_dict().items(),
                                 strict=True):
        assert torch.equal(a, b), name  # the head initialises from the world parts' stream (paired seeds)
    from safetensors.torch import load_file

    weights = load_file(str(save_checkpoint(tmp_path / "export", module.planner, module.config)))
    assert set(weights) == set(vanilla.planner.state_dict())


def test_a_few_steps_on_the_route_term_alone_fit_the_route():
    # as the route, the fake samples' GT path (it follows the cue in their images): the head and the encoder fit it
    torch.manual_seed(0)
    batch = fake_batch(8)
    batch.route = batch.gt_trajectory[:, :4, :2].clone()
    module = PlannerModule(tiny("vanilla", *ROUTE, "loss.route_weight=1.0"))
    parameters = [*module.planner.encoder.parameters(), *module.route_head.parameters()]
    optimiser = torch.optim.Adam(parameters, lr=3e-3)
    first = None
    for _ in range(60):
        output = module.planner.forward_batch(batch)
        loss = route_l1(module.route_head(output.scene, batch.command), batch.route)
        first = loss.item() if first is None else first
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert loss.item() < 0.3 * first


@pytest.mark.parametrize("overrides, field", [
    (("model.ego_status=false", "model.route_input=4", "loss.route_weight=1"), "route_input"),
    (("model.ego_status=true", "model.route_input=4"), "loss.route_weight"),
    (("model.ego_status=true", "model.route_input=5", "loss.route_weight=1"), "model.route_input"),
])
def test_route_input_misconfigured_is_a_one_line_error_naming_the_field(overrides, field):
    from dynflowdrive.config import ConfigError

    with pytest.raises(ConfigError, match=field) as error:
        tiny("vanilla", *ROUTE, *overrides)
    assert "\n" not in str(error.value)


def test_route_input_the_planner_reads_the_route_it_predicts_and_its_checkpoint_keeps_the_head(tmp_path):
    from dynflowdrive.train.checkpoint import load_planner
    from tests.fakes import predict
    from tests.test_variants import fake_data

    torch.manual_seed(0)
    module = PlannerModule(tiny("vanilla", *ROUTE, "model.route_input=3", "loss.route_weight=0.5",
                                "model.ego_status=true", "model.ego_prior=true")).eval()
    assert module.route_head is None  # the planner's own head learns the route
    batch = fake_batch()
    output, losses = module._losses(batch, stream="val")
    assert output.route.shape == (4, 3, 2)
    torch.testing.assert_close(losses["route"], route_l1(output.route, batch.route[:, :3]))
    # the decoder reads the predicted route: moving it moves the plan
    with torch.no_grad():
        module.planner.route_head.net[-1].bias.add_(1.0)
        moved = module.planner.forward_batch(batch)
        module.planner.route_head.net[-1].bias.sub_(1.0)
    assert not torch.allclose(moved.trajectories, output.trajectories)
    path = save_checkpoint(tmp_path / "export", module.planner, module.config)
    planner, _ = load_planner(path)
    assert planner.route_head is not None
    samples = fake_data(4, seed=3)
    exported, original = predict(planner, samples), predict(module.planner, samples)
    for key in original:
        assert (exported[key] == original[key]).all(), key
