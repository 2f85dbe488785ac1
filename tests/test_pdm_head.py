"""The PDM head (model.pdm_head): the choice it makes, what its stage scores and fits, and what training keeps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dynflowdrive.config import ConfigError
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.data.synthetic.logs import SyntheticLogs
from dynflowdrive.errors import UserError
from dynflowdrive.metrics import pdm
from dynflowdrive.metrics.closed_loop import extend_to_pdm_horizon
from dynflowdrive.model.trajectory_decoder import PdmHead
from dynflowdrive.train.module import PlannerModule
from tests.test_variants import fake_batch, fake_data, tiny

pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.filterwarnings("ignore:You defined a `validation_step` but have no `val_dataloader`")]


def test_an_unfitted_head_plans_the_highest_scoring_mode_and_every_other_part_starts_as_without_it():
    batch = fake_batch()
    torch.manual_seed(0)
    module = PlannerModule(tiny("vanilla", "model.pdm_head=true", "model.refine=true")).eval()
    torch.manual_seed(0)
    plain = PlannerModule(tiny("vanilla", "model.refine=true")).eval()
    state = module.planner.state_dict()
    for name, tensor in plain.planner.state_dict().items():
        assert torch.equal(state[name], tensor), name  # built last
    assert {name for name in state if name not in plain.planner.state_dict()} == {
        "pdm_head.net.0.weight", "pdm_head.net.0.bias", "pdm_head.net.2.weight", "pdm_head.net.2.bias"}
    with torch.no_grad():
        output, reference = module.planner.forward_batch(batch), plain.planner.forward_batch(batch)
    assert torch.equal(output.best_mode, output.scores.argmax(dim=1)) and reference.chosen is None
    assert output.pdm_inputs.shape == (4, output.trajectories.shape[1], 32 + 6 * 3)
    torch.testing.assert_close(output.best_trajectory, reference.best_trajectory)
    # no loss reaches the head during the steps, and the optimiser leaves it out
    _, losses = module._losses(batch, stream="val")
    _, plain_losses = plain._losses(batch, stream="val")
    torch.testing.assert_close(losses["loss"], plain_losses["loss"])
    from dynflowdrive.train.schedule import adamw

    optimised = {id(p) for group in adamw(module.parameters(), 1e-3, 0.0).param_groups for p in group["params"]}
    assert not any(p.requires_grad or id(p) in optimised for p in module.planner.pdm_head.parameters())


def test_the_choice_tilts_the_score_heads_belief_by_the_predicted_pdm_score():
    head = PdmHead(width=4, num_future=2, scale=10.0, weight=8.0)
    with torch.no_grad():  # the logit of the predicted PDMS is the first feature
        head.net[0].weight.zero_()
        head.net[0].bias.zero_()
        head.net[0].weight[0, 0] = 1.0
        head.net[2].weight.zero_()
        head.net[2].weight[0, 0] = 1.0
        head.net[2].bias.fill_(-3.0)
    scores = torch.tensor([[2.0, 1.0, 0.0]])  # the score head prefers mode 0
    features = torch.zeros(1, 3, 4 + 6)
    features[0, :, 0] = torch.tensor([3.0, 5.0, 3.5])  # predicted PDMS sigmoid(0), sigmoid(2), sigmoid(0.5)
    log_pdms = torch.nn.functional.logsigmoid(torch.tensor([0.0, 2.0, 0.5]))
    expected = (torch.log_softmax(scores[0], 0) + 8.0 * log_pdms).argmax()
    assert int(head.choose(scores, features)) == int(expected) == 1
    head.weight = 0.1  # a small weight leaves the score head's choice
    assert int(head.choose(scores, features)) == 0
    assert math.isclose(float(head.logits(features)[0, 1]), 2.0, abs_tol=1e-6)


def test_the_stage_scores_every_mode_with_the_simulator_and_fits_the_head_alone(tiny_dataset):
    from dynflowdrive.train.pdm_stage import fit_pdm_head, pdm_targets

    root, _ = tiny_dataset
    config = tiny("vanilla", "model.pdm_head=true", "train.pdm_epochs=30", "train.pdm_stride=3")
    dataset = SyntheticDataset(root, "train", config.data)
    torch.manual_seed(0)
    module = PlannerModule(config)
    data = pdm_targets(module.planner, dataset, config)
    count = len(range(0, len(dataset), 3))
    modes = config.model.num_modes
    assert data["features"].shape == (count, modes, 32 + 6 * 3) and data["pdms"].shape == (count, modes)
    # one key frame by hand: each mode scored alone on the logged scene, as evaluate scores a plan
    sample = dataset[3]
    with torch.no_grad():
        output = module.planner.eval().forward_batch(fake_collate(sample))
    logs = SyntheticLogs(root)
    scene, reference = logs.scene_and_reference(sample.meta)
    plans = extend_to_pdm_horizon(output.trajectories[0].double().numpy())
    alone = [pdm.score_trajectories(scene, plan[None], reference).pdms[0] for plan in plans]
    np.testing.assert_allclose(data["pdms"][1].numpy(), alone, atol=1e-6)
    assert len(set(np.round(alone, 4))) > 1  # the modes differ in score, so the head has something to learn
    before = {name: tensor.clone() for name, tensor in module.planner.state_dict().items()}
    history = fit_pdm_head(module.planner, dataset, config)
    assert len(history) == 30 and history[-1] < history[0]
    after = module.planner.state_dict()
    moved = {name for name in after if not torch.equal(after[name], before[name])}
    assert moved and all(name.startswith("pdm_head.") for name in moved)
    again = PlannerModule(config)
    again.planner.load_state_dict(before)
    assert fit_pdm_head(again.planner, dataset, config) == history  # its own seeded generator


def fake_collate(sample):
    from dynflowdrive.data.sample import collate

    return collate([sample])


def test_training_fits_the_pdm_head_then_refines_its_choice_after_the_same_steps(tiny_dataset, tmp_path):
    from safetensors.torch import load_file

    from dynflowdrive.train.checkpoint import load_planner, read_checkpoint
    from dynflowdrive.train.loop import train

    root, _ = tiny_dataset
    common = ("model.refine=true", "train.refine_epochs=2", "train.max_steps=3")
    plain_config = tiny("vanilla", *common)
    config = tiny("vanilla", *common, "model.pdm_head=true", "train.pdm_epochs=20")
    dataset = SyntheticDataset(root, "train", config.data)
    plain = load_file(str(train(plain_config, tmp_path / "plain", dataset, verbose=False)))
    path = train(config, tmp_path / "pdm", dataset, verbose=False)
    fitted = load_file(str(path))
    for name, tensor in plain.items():  # the steps are the same, bit for bit
        if not name.startswith("refine_head."):
            assert torch.equal(tensor, fitted[name]), name
    assert fitted["pdm_head.net.2.weight"].abs().sum() > 0
    _, record = read_checkpoint(tmp_path / "pdm" / "checkpoints" / "last")
    assert {"train/pdm_stage", "train/refine_stage"} <= set(record["metrics"])
    planner, _ = load_planner(path)
    with torch.no_grad():
        output = planner.eval().forward_batch(fake_collate(dataset[0]))
    expected = planner.pdm_head.choose(output.scores, output.pdm_inputs)
    assert torch.equal(output.best_mode, expected)
    base = output.trajectories[0, expected[0]]
    torch.testing.assert_close(output.refine_inputs[1][0], base)  # the refine head refines the PDM head's choice


def test_a_dataset_without_pdm_scenes_and_a_zero_epoch_stage_are_one_line_errors():
    from dynflowdrive.train.pdm_stage import fit_pdm_head

    config = tiny("vanilla", "model.pdm_head=true")
    with pytest.raises(UserError, match="model.pdm_head .* CueDataset carries no 10 Hz scene logs") as error:
        fit_pdm_head(PlannerModule(config).planner, fake_data(4), config)
    assert "\n" not in str(error.value)
    with pytest.raises(ConfigError, match="train.pdm_epochs") as error:
        tiny("vanilla", "model.pdm_head=true", "train.pdm_epochs=0")
    assert "\n" not in str(error.value)
    with pytest.raises(ValueError, match="model.pdm_head is false"):
        fit_pdm_head(PlannerModule(tiny("vanilla")).planner, fake_data(4), config)
