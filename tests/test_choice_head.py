"""The PDM head's targets and inputs (model.pdm_target, model.pdm_reads), its labels' cache, and the refine guard."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dynflowdrive.config import ConfigError
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.errors import UserError
from dynflowdrive.metrics import pdm
from dynflowdrive.model.trajectory_decoder import PDM_SUBSCORES, composed_log_pdms, route_offsets
from dynflowdrive.train.module import PlannerModule
from dynflowdrive.train.pdm_stage import head_loss
from tests.test_variants import fake_batch, tiny

pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.filterwarnings("ignore:You defined a `validation_step` but have no `val_dataloader`")]


def labels_of(pdms: list[list[float]]) -> torch.Tensor:
    """(B, N, K) labels whose PDMS column is ``pdms`` and every other sub-score 1."""
    labels = torch.ones(len(pdms), len(pdms[0]), len(pdm.SCORE_KEYS))
    labels[..., pdm.SCORE_KEYS.index("pdms")] = torch.tensor(pdms)
    return labels


def test_the_best_target_is_a_cross_entropy_toward_the_best_modes_with_ties_shared():
    logits = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, 0.0]])
    labels = labels_of([[0.2, 0.9, 0.5], [0.8, 0.8, 0.1]])  # one best; two tied best
    log_p = torch.log_softmax(logits, dim=1)
    expected = -(log_p[0, 1] + 0.5 * (log_p[1, 0] + log_p[1, 1])) / 2
    assert math.isclose(float(head_loss("best", logits, labels)), float(expected), rel_tol=1e-6)


def test_the_subscores_compose_into_the_pdm_score_and_their_loss_reads_each_column():
    probabilities = torch.tensor([[0.9, 0.6, 0.3, 0.8, 0.5], [1 - 1e-6, 0.99, 0.7, 0.1, 1.0 - 1e-6]])
    logits = torch.logit(probabilities.double()).float()
    nc, dac, ttc, ep, c = probabilities.double().numpy().T
    expected = np.log(pdm.pdm_score(nc, dac, ep, ttc, c))
    np.testing.assert_allclose(composed_log_pdms(logits).double().numpy(), expected, rtol=1e-5)
    labels = torch.rand(1, 2, len(pdm.SCORE_KEYS))
    columns = [pdm.SCORE_KEYS.index(key) for key in PDM_SUBSCORES]
    expected_loss = torch.nn.functional.binary_cross_entropy_with_logits(logits[None], labels[..., columns])
    assert torch.isclose(head_loss("subscores", logits[None], labels), expected_loss)


def test_route_offsets_are_the_distance_to_the_nearest_segment_in_units():
    route = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]])  # along x, then a left turn
    poses = torch.tensor([[[[5.0, 2.0, 0.0], [12.0, 5.0, 0.0], [-3.0, 4.0, 0.0]]]])  # (1, 1, 3, 3)
    offsets = route_offsets(poses, route, scale=10.0)
    torch.testing.assert_close(offsets, torch.tensor([[[0.2, 0.2, 0.5]]]))


@pytest.mark.parametrize("target", ["pdms", "best", "subscores"])
def test_an_unfitted_scene_reading_head_plans_the_highest_scoring_mode_and_is_built_last(target):
    batch = fake_batch()
    extra = ("model.pdm_head=true", f"model.pdm_target={target}", "model.pdm_reads=scene", "model.refine=true")
    torch.manual_seed(0)
    module = PlannerModule(tiny("vanilla", *extra)).eval()
    torch.manual_seed(0)
    plain = PlannerModule(tiny("vanilla", "model.refine=true")).eval()
    state, reference_state = module.planner.state_dict(), plain.planner.state_dict()
    assert all(torch.equal(state[name], tensor) for name, tensor in reference_state.items())
    added = {name.split(".")[1] for name in state if name not in reference_state}
    assert added == {"net", "scene_embed", "scene_attention"}
    with torch.no_grad():
        output, reference = module.planner.forward_batch(batch), plain.planner.forward_batch(batch)
    assert torch.equal(output.best_mode, output.scores.argmax(dim=1))
    torch.testing.assert_close(output.best_trajectory, reference.best_trajectory)
    head = module.planner.pdm_head
    logits = head.logits(output.pdm_inputs, output.scene)
    assert logits.shape == ((4, 6, 5) if target == "subscores" else (4, 6))
    with pytest.raises(ValueError, match="reads the scene queries"):
        head.logits(output.pdm_inputs)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_refine_guard_keeps_the_chosen_mode_where_the_head_rates_the_refined_poses_less_safe(sign):
    config = tiny("vanilla", "model.pdm_head=true", "model.pdm_target=subscores", "model.refine=true",
                  "model.refine_guard=true")
    torch.manual_seed(0)
    planner = PlannerModule(config).planner.eval()
    with torch.no_grad():  # the refine head moves every pose 1 unit (10 m) left; the head's NC logit: sign * sum y
        planner.refine_head.net[2].bias.copy_(torch.tensor([0.0, 1.0, 0.0] * 6))
        head = planner.pdm_head
        assert head.net[0].in_features == 32 + 18  # a mode's query (D = 32), then its 6 poses in units
        head.net[0].weight.zero_()
        head.net[0].bias.fill_(100.0)  # relu stays linear on poses within 100 units
        head.net[2].weight.zero_()
        head.net[2].bias.copy_(torch.tensor([-100.0 * sign * 6, 0, 0, 0, 0]))
        for t in range(6):
            head.net[0].weight[t, 32 + 3 * t + 1] = 1.0
            head.net[2].weight[0, t] = sign
        batch = fake_batch()
        guarded = planner.forward_batch(batch)
        planner.config = config.model.__class__(**{**config.model.__dict__, "refine_guard": False})
        free = planner.forward_batch(batch)
    chosen = guarded.trajectories[torch.arange(4), guarded.best_mode]
    shifted = chosen.clone()
    shifted[..., 1] += 10.0
    torch.testing.assert_close(free.refined, shifted)  # what the refine head does, unguarded
    # rated safer further left (sign 1): every refined plan kept; further right (-1): every chosen mode kept
    torch.testing.assert_close(guarded.best_trajectory, shifted if sign > 0 else chosen)


def test_refine_guard_needs_the_refine_and_pdm_heads():
    with pytest.raises(ConfigError, match="model.refine_guard") as error:
        tiny("vanilla", "model.refine=true", "model.refine_guard=true")
    assert "\n" not in str(error.value)


def test_the_labels_are_cached_bound_to_the_modes_and_a_file_of_another_kind_is_kept(tiny_dataset, tmp_path,
                                                                                      monkeypatch):
    from dynflowdrive.train import pdm_stage

    root, _ = tiny_dataset
    config = tiny("vanilla", "model.pdm_head=true", "train.pdm_stride=4")
    dataset = SyntheticDataset(root, "train", config.data)
    torch.manual_seed(0)
    planner = PlannerModule(config).planner
    cache = tmp_path / "labels" / "train.safetensors"
    first = pdm_stage.pdm_targets(planner, dataset, config, cache=cache)
    assert cache.is_file() and first["labels"].shape == (*first["pdms"].shape, len(pdm.SCORE_KEYS))
    # scored on two processes, one scene a task: the same as one by one
    serial = pdm_stage.score_modes(dataset, first["meta"], first["modes"], config, workers=1)
    torch.testing.assert_close(serial.float(), first["labels"])

    def refuse(*args, **kwargs):
        raise AssertionError("scored again")

    monkeypatch.setattr(pdm_stage, "score_modes", refuse)
    again = pdm_stage.pdm_targets(planner, dataset, config, cache=cache)  # the same modes: read back
    assert torch.equal(again["labels"], first["labels"])
    with torch.no_grad():  # other modes: scored again
        planner.decoder.trajectory_head[2].bias.add_(0.05)
    with pytest.raises(AssertionError, match="scored again"):
        pdm_stage.pdm_targets(planner, dataset, config, cache=cache)
    foreign = tmp_path / "mine.safetensors"
    foreign.write_bytes(b"not labels")
    with pytest.raises(UserError, match="mine.safetensors: a file dynflowdrive did not write") as error:
        pdm_stage.pdm_targets(planner, dataset, config, cache=foreign)
    assert "\n" not in str(error.value) and foreign.read_bytes() == b"not labels"


@pytest.mark.parametrize("target", ["best", "subscores"])
def test_training_with_a_target_keeps_its_labels_in_the_run_and_overwrite_removes_them(tiny_dataset, tmp_path,
                                                                                       target):
    import json

    from dynflowdrive.train.checkpoint import load_planner
    from dynflowdrive.train.loop import train

    root, _ = tiny_dataset
    config = tiny("vanilla", "model.pdm_head=true", f"model.pdm_target={target}", "model.pdm_reads=scene",
                  "train.pdm_epochs=15", "train.pdm_stride=2", "train.max_steps=2")
    dataset = SyntheticDataset(root, "train", config.data)
    path = train(config, tmp_path / "run", dataset, verbose=False)
    labels = tmp_path / "run" / "pdm_labels" / "train.safetensors"
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert labels.is_file() and record["files"]["pdm_labels/train.safetensors"] == "pdm_labels"
    planner, _ = load_planner(path)
    assert planner.pdm_head.target == target and planner.pdm_head.reads_scene
    assert planner.pdm_head.net[2].weight.abs().sum() > 0  # fitted
    train(tiny("vanilla", "train.max_steps=2"), tmp_path / "run", dataset, verbose=False, overwrite=True)
    assert not labels.exists()  # --overwrite removes what the run wrote, its labels among them


def test_evaluate_modes_reports_the_chosen_mode_against_the_best_and_refuses_a_planner_without_modes(
        tiny_dataset, tmp_path, capsys):
    import json

    from dynflowdrive.cli import main
    from dynflowdrive.train.loop import train

    root, _ = tiny_dataset
    config = tiny("vanilla", "train.max_steps=2")
    path = train(config, tmp_path / "run", SyntheticDataset(root, "train", config.data), verbose=False)
    out = tmp_path / "metrics.json"
    assert main(["evaluate", "--checkpoint", str(path), "--data", str(root), "--modes", "--quiet", "--out",
                 str(out)]) == 0
    metrics = json.loads(out.read_text())
    modes = metrics["modes"]
    # the plan is the chosen mode (no refine stage), scored the way the PDM table scores it
    assert modes["plan"] == modes["chosen_mode"] == modes["highest_mode"]
    assert math.isclose(modes["plan"], metrics["closed_loop"]["pdms"], abs_tol=0.01)
    assert modes["mode_mean"] <= modes["best_mode"] and modes["chosen_mode"] <= modes["best_mode"]
    assert math.isclose(modes["gap"], modes["best_mode"] - modes["plan"], abs_tol=0.011)
    assert modes["samples"] == metrics["samples"]
    assert "best mode" in capsys.readouterr().out
    assert main(["evaluate", "--planner", "expert", "--data", str(root), "--modes", "--quiet"]) == 2
    assert "--modes scores every mode of a trained planner" in capsys.readouterr().err


def test_a_tracked_reading_head_reads_where_the_ego_would_drive_each_mode():
    from dynflowdrive.model.bev_world_model import tracked_poses

    config = tiny("vanilla", "model.ego_status=true", "model.pdm_head=true", "model.pdm_tracked=true")
    planner = PlannerModule(config).planner.eval()
    batch = fake_batch()
    with torch.no_grad():
        output = planner.forward_batch(batch)
    tracked = tracked_poses(output.trajectories, batch.ego_status, 6)
    width = 32 + 6 * 3
    assert output.pdm_inputs.shape == (4, 6, width + 6 * 3)
    unit = torch.tensor([10.0, 10.0, 1.0])
    torch.testing.assert_close(output.pdm_inputs[..., width:], (tracked / unit).flatten(-2))
    assert not torch.allclose(tracked, output.trajectories, atol=1e-3)  # the tracker does not drive the poses
    with pytest.raises(ConfigError, match="model.pdm_tracked") as error:
        tiny("vanilla", "model.pdm_head=true", "model.pdm_tracked=true")
    assert "\n" not in str(error.value)
