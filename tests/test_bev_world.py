"""The BEV world model (model.bev_world): its rollout, its fit after the steps, and the choice at inference."""

from __future__ import annotations

import pytest
import torch

from dynflowdrive.config import ConfigError
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.errors import UserError
from dynflowdrive.train.module import PlannerModule
from tests.test_variants import fake_batch, fake_data, tiny

pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.filterwarnings("ignore:You defined a `validation_step` but have no `val_dataloader`")]

WORLD = ("model.bev_world=true", "model.bev_pool=4", "selection.at_inference=world_model")


def test_an_unfitted_world_model_leaves_the_choice_to_the_score_head_and_is_built_last():
    batch = fake_batch()
    torch.manual_seed(0)
    module = PlannerModule(tiny("vanilla", *WORLD)).eval()
    torch.manual_seed(0)
    plain = PlannerModule(tiny("vanilla")).eval()
    state, reference = module.planner.state_dict(), plain.planner.state_dict()
    assert all(torch.equal(state[name], tensor) for name, tensor in reference.items())
    assert {name.split(".")[0] for name in state if name not in reference} == {"bev_world"}
    with torch.no_grad():
        output, expected = module.planner.forward_batch(batch), plain.planner.forward_batch(batch)
    assert output.world_safety is not None and torch.allclose(output.world_safety, output.world_safety[:, :1])
    assert torch.equal(output.best_mode, output.scores.argmax(dim=1))
    torch.testing.assert_close(output.best_trajectory, expected.best_trajectory)
    module.planner.train()  # during the steps the world model does not run
    assert module.planner.forward_batch(batch).world_safety is None
    assert not any(p.requires_grad for p in module.planner.bev_world.parameters())


def test_the_choice_at_inference_weighs_the_score_heads_belief_against_safe_n(monkeypatch):
    module = PlannerModule(tiny("vanilla", *WORLD, "selection.safe_weight=2.0")).eval()
    planner = module.planner
    safe = torch.tensor([0.0, 0.2, 0.9, 1.5, 0.0, 0.4])

    def rate(scene, trajectories, ego_status):
        assert ego_status is None  # the tiny planner reads no ego status: the modes' own poses are read
        return {"safe": safe.expand(len(scene), -1)}

    monkeypatch.setattr(planner.bev_world, "rate", rate)
    with torch.no_grad():
        output = planner.forward_batch(fake_batch())
    expected = (torch.log_softmax(output.scores, dim=1) - 2.0 * safe).argmax(dim=1)
    assert torch.equal(output.best_mode, expected)
    torch.testing.assert_close(output.world_safety, safe.expand(4, -1))


def test_the_rollout_integrates_the_field_from_the_present_and_reads_safety_on_the_result():
    model = PlannerModule(tiny("vanilla", *WORLD)).planner.bev_world
    with torch.no_grad():
        model.perception[-1].bias.fill_(torch.logit(torch.tensor(0.25)).item())  # the present: 0.25 everywhere
        model.field[-1].bias.fill_(0.5)  # v = 0.5 in every cell: after the flow's unit time 0.75
    scene = torch.zeros(2, 4, 32)
    times = 0.5 * torch.arange(1, 7)
    trajectories = torch.stack([times * 5, torch.zeros(6), torch.zeros(6)], -1).expand(2, 3, 6, 3)
    future, velocities = model.rollout(scene, trajectories)
    assert future.shape == (2, 3, 8, 4, 18, 8) and velocities.shape[0] == 5
    torch.testing.assert_close(future, torch.full_like(future, 0.75))
    reading = model.rate(scene, trajectories)
    torch.testing.assert_close(reading["collision"], torch.full((2, 3), 0.75))  # on a road user everywhere
    torch.testing.assert_close(reading["off_road"], torch.full((2, 3), 0.25))  # 1 - drivable
    torch.testing.assert_close(reading["stability"], torch.zeros(2, 3))  # one direction: no angle


def test_the_stage_fits_the_world_model_alone_deterministically(tiny_dataset):
    from dynflowdrive.train.bev_stage import bev_inputs, fit_bev_world

    root, _ = tiny_dataset
    config = tiny("vanilla", *WORLD, "train.bev_epochs=8", "train.bev_stride=2")
    dataset = SyntheticDataset(root, "train", config.data)
    torch.manual_seed(0)
    module = PlannerModule(config)
    data = bev_inputs(module.planner, dataset, config, config.train.bev_stride)
    count = len(range(0, len(dataset), 2))
    assert data["bev"].shape == (count, 9, 4, 18, 8) and data["scene"].shape[0] == count
    assert 0 < float(data["bev"][:, 0, 0].mean()) < 1  # some of the raster is road
    before = {name: tensor.clone() for name, tensor in module.planner.state_dict().items()}
    history = fit_bev_world(module.planner, dataset, config, data=data)
    assert len(history) == 8 and history[-1] < history[0]
    after = module.planner.state_dict()
    moved = {name for name in after if not torch.equal(after[name], before[name])}
    assert moved and all(name.startswith("bev_world.") for name in moved)
    again = PlannerModule(config)
    again.planner.load_state_dict(before)
    assert fit_bev_world(again.planner, dataset, config, data=data) == history


def test_training_with_the_world_model_at_inference_keeps_it_in_the_checkpoint(tiny_dataset, tmp_path):
    from dynflowdrive.train.checkpoint import load_planner, read_checkpoint
    from dynflowdrive.train.loop import train

    root, _ = tiny_dataset
    config = tiny("vanilla", *WORLD, "train.bev_epochs=2", "train.max_steps=2")
    path = train(config, tmp_path / "run", SyntheticDataset(root, "train", config.data), verbose=False)
    _, record = read_checkpoint(tmp_path / "run" / "checkpoints" / "last")
    assert "train/bev_stage" in record["metrics"]
    planner, loaded = load_planner(path)
    assert loaded.selection.at_inference == "world_model" and planner.world_at_inference
    assert planner.bev_world.field[-1].weight.abs().sum() > 0  # fitted
    with torch.no_grad():
        output = planner.forward_batch(fake_batch_of(SyntheticDataset(root, "val", config.data)))
    expected = (torch.log_softmax(output.scores, 1) - loaded.selection.safe_weight * output.world_safety).argmax(1)
    assert torch.equal(output.best_mode, expected)


def fake_batch_of(dataset):
    from dynflowdrive.data.sample import collate

    return collate([dataset[0], dataset[1]])


def test_a_world_model_at_inference_without_one_and_a_bev_on_data_without_maps_are_one_line_errors():
    with pytest.raises(ConfigError, match="selection.at_inference.*needs model.bev_world") as error:
        tiny("vanilla", "selection.at_inference=world_model")
    assert "\n" not in str(error.value)
    from dynflowdrive.train.bev_stage import fit_bev_world

    config = tiny("vanilla", *WORLD)
    with pytest.raises(UserError, match="model.bev_world .* CueDataset carries no 10 Hz scene logs") as error:
        fit_bev_world(PlannerModule(config).planner, fake_data(4), config)
    assert "\n" not in str(error.value)


def test_the_safety_reading_reads_where_the_ego_would_drive_each_candidate():
    import numpy as np

    from dynflowdrive.geometry.planar import local_to_world
    from dynflowdrive.metrics import pdm_sim as sim
    from dynflowdrive.model.bev_world_model import tracked_poses

    times = 0.5 * torch.arange(1, 7)
    steady = torch.stack([10.0 * times, torch.zeros(6), torch.zeros(6)], -1)
    jump = steady.clone()
    jump[:, 1] = 3.0  # 3 m to the left from the first waypoint on: no car follows that at once
    status = torch.tensor([[10.0, 0.0, 0.0, 0.0, 0.0]])
    tracked = tracked_poses(torch.stack([steady, jump])[None], status, 8)  # (1, 2, 8, 3)
    assert tracked.shape == (1, 2, 8, 3)
    torch.testing.assert_close(tracked[0, 0, :6], steady, atol=0.05, rtol=0)  # a steady plan is driven as planned
    assert tracked[0, 1, 0, 1] < 1.5 and tracked[0, 1, -1, 1] > 2.0  # the jump is driven as a lane change
    # the PDM score's tracker on the same waypoints, extended to 4 s, from the same state at the origin
    from dynflowdrive.metrics.closed_loop import extend_to_pdm_horizon

    waypoints = local_to_world(extend_to_pdm_horizon(jump[None].double().numpy()), np.zeros(3))
    states = sim.simulate(sim.interpolate_waypoints(waypoints, np.zeros(3)),
                          sim.initial_state(np.zeros(3), np.array([10.0, 0.0]), np.zeros(2)))
    np.testing.assert_allclose(tracked[0, 1].numpy(), states[0, 5::5, :3], atol=1e-5)
    without = tracked_poses(jump[None, None], None, 8)  # without ego status: the candidate's own poses
    torch.testing.assert_close(without[0, 0, :6], jump)
