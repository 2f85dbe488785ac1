"""The ego-status MLP reference row: its recipes, its standardisation and its checkpoints."""

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dynflowdrive.io.files import write_safetensors
from dynflowdrive.model.ego_mlp import RECIPES, EgoMLP, fit_l1, load_ego_mlp, train_ego_mlp

SHORT = {name: dataclasses.replace(recipe, steps=60) for name, recipe in RECIPES.items()}


def _batches(shift: float = 0.0, count: int = 96, seed: int = 0) -> list[SimpleNamespace]:
    """What ``collect`` reads of a loader: ego status (speed near 8 m/s), command, GT and mask, in 3 batches."""
    generator = torch.Generator().manual_seed(seed)
    status = torch.randn(count, 5, generator=generator) + torch.tensor([8.0, 0, 0, 0, 0])
    command = torch.randint(3, (count,), generator=generator)
    t = 0.5 * torch.arange(1, 7)
    gt = torch.zeros(count, 6, 3)
    gt[..., 0] = status[:, :1] * t  # constant velocity ahead, bent by the command
    gt[..., 1] = (command[:, None] - 1).float() * 0.1 * t ** 2
    mask = torch.ones(count, 6, dtype=torch.bool)
    mask[::7, 4:] = False
    return [SimpleNamespace(ego_status=status[i:i + 32] + shift, command=command[i:i + 32], gt_trajectory=gt[i:i + 32],
                            gt_trajectory_mask=mask[i:i + 32]) for i in range(0, count, 32)]


def _plan(weights, batches) -> torch.Tensor:
    model = load_ego_mlp(weights)
    with torch.no_grad():
        return torch.cat([model.plan(b) for b in batches])


def test_the_tuned_recipe_reads_the_status_relative_to_the_train_split(tmp_path):
    """Standardised inputs: shifting every ego status by 5 changes neither training nor plans (v1 reads raw
    inputs, so the same shift changes its plans by far more than rounding)."""
    plans = {}
    for name in ("tuned", "v1"):
        for shift in (0.0, 5.0):
            weights = train_ego_mlp(_batches(shift), tmp_path / f"{name}_{shift}", SHORT[name], seed=0)
            plans[name, shift] = _plan(weights, _batches(shift))
    assert torch.allclose(plans["tuned", 0.0], plans["tuned", 5.0], atol=1e-4)
    assert (plans["v1", 0.0] - plans["v1", 5.0]).abs().max() > 1e-2
    model = load_ego_mlp(tmp_path / "tuned_5.0" / "ego_mlp.safetensors")
    status = torch.cat([b.ego_status for b in _batches(5.0)])
    assert torch.allclose(model.input_mean[:5], status.mean(0), atol=1e-5)
    assert model.hidden == 256 and model.input_std[5:].min() > 0  # the one-hot columns too


def test_fit_l1_ignores_the_masked_steps():
    """Whatever the target holds where the mask is off, the fitted weights are the same."""
    batches = _batches()
    inputs = torch.cat([b.ego_status for b in batches])
    target = torch.cat([b.gt_trajectory for b in batches])
    mask = torch.cat([b.gt_trajectory_mask for b in batches])
    spoiled = target.clone()
    spoiled[~mask] = 1e6
    weights = []
    for goal in (target, spoiled):
        torch.manual_seed(0)
        net = torch.nn.Linear(5, 18)
        fit_l1(net, inputs, goal, mask, SHORT["tuned"], seed=3)
        weights.append(net.weight.detach().clone())
    assert torch.equal(weights[0], weights[1])
    assert not torch.equal(weights[0], torch.nn.Linear(5, 18).weight)  # it did train


def test_a_checkpoint_from_before_the_recipes_plans_as_it_did(tmp_path):
    """Old weights hold no standardisation and their sidecar no recipe: they load as raw-input MLPs."""
    torch.manual_seed(1)
    old = EgoMLP(5, 6, hidden=128)
    weights = tmp_path / "ego_mlp.safetensors"
    tensors = {k: v for k, v in old.state_dict().items() if k.startswith("net.")}
    digest = write_safetensors(weights, tensors, {"format": "dynflowdrive-ego-mlp-v1"})
    meta = {"kind": "ego_mlp", "status_dim": 5, "num_future": 6, "hidden": 128, "steps": 2000, "seed": 1,
            "final_loss": 0.25, "sha256": digest}
    weights.with_suffix(".json").write_text(json.dumps(meta))
    batch = _batches()[0]
    with torch.no_grad():
        expected = old.net(old.inputs(batch.ego_status, batch.command)).view(-1, 6, 3)
    assert torch.equal(_plan(weights, [batch]), expected)


@pytest.mark.parametrize("recipe, hidden, steps", [("tuned", 256, 50), ("v1", 128, 50)])
def test_the_cli_records_the_recipe_it_trained_with(tiny_dataset, tmp_path, recipe, hidden, steps):
    from dynflowdrive.cli import main

    root, _ = tiny_dataset
    out = tmp_path / recipe
    assert main(["train-ego-mlp", "--data", str(root), "--out", str(out), "--recipe", recipe,
                 "--steps", str(steps)]) == 0
    meta = json.loads((out / "ego_mlp.json").read_text())
    assert meta["recipe"] == {**dataclasses.asdict(RECIPES[recipe]), "steps": steps}
    assert meta["hidden"] == hidden and load_ego_mlp(out / "ego_mlp.safetensors").hidden == hidden


def _prior_configs(weights) -> tuple:
    from tests.test_model import small_config

    plain = small_config(ego_status=True, ego_prior=True)
    return plain, dataclasses.replace(plain, ego_prior_mlp=str(weights))


def test_a_planner_on_the_mlp_prior_starts_as_the_mlp_and_leaves_it_frozen(tmp_path):
    """Every mode of a command moves by the MLP's plan for that command; the rest of the planner initialises as
    without it, and training does not move the MLP."""
    from dynflowdrive.model.planner import build_planner
    from tests.test_model import fake_batch

    weights = train_ego_mlp(_batches(), tmp_path / "mlp", SHORT["tuned"], seed=0)
    plain, on_mlp = _prior_configs(weights)
    torch.manual_seed(0)
    without = build_planner(plain, 6).eval()
    torch.manual_seed(0)
    planner = build_planner(on_mlp, 6).eval()
    batch = fake_batch()
    mlp = load_ego_mlp(weights)
    expected = torch.stack([mlp(batch.ego_status, torch.full((2,), c)) for c in range(3)], dim=1)  # (B, Nm, T, 3)
    moved = planner.forward_batch(batch).all_trajectories - without.forward_batch(batch).all_trajectories
    torch.testing.assert_close(moved, expected[:, :, None].expand_as(moved).detach(), atol=1e-5, rtol=0)
    assert expected.abs().max() > 1.0  # the MLP's plan is not a small correction
    planner.train()
    planner.forward_batch(batch).all_trajectories.square().sum().backward()
    assert all(p.grad is None for p in planner.decoder.prior_mlp.parameters())
    assert planner.decoder.ego_prior[-1].weight.grad.abs().sum() > 0  # the learned prior still learns


def test_a_checkpoint_on_the_mlp_prior_needs_no_mlp_file_and_a_wrong_width_is_refused(tmp_path):
    from dynflowdrive.config import ConfigError, load_config
    from dynflowdrive.errors import UserError
    from dynflowdrive.model.planner import build_planner
    from tests.fakes import plans_before_and_after_reload

    weights = train_ego_mlp(_batches(), tmp_path / "mlp", SHORT["tuned"], seed=0)
    config = load_config(None, ["model.ego_status=true", "model.ego_prior=true", f"model.ego_prior_mlp={weights}"])
    before, after = plans_before_and_after_reload(config, tmp_path, weights)
    assert np.array_equal(before, after)
    narrow = train_ego_mlp(_batches(), tmp_path / "v1", SHORT["v1"], seed=0)
    with pytest.raises(UserError, match=r"model.ego_prior_mlp: .* through 128 units; .* needs 5, 6 and 256"):
        build_planner(dataclasses.replace(config.model, ego_prior_mlp=str(narrow)), 6)
    with pytest.raises(ConfigError, match="model.ego_prior_mlp needs ego_prior: true"):
        load_config(None, ["model.ego_status=true", f"model.ego_prior_mlp={narrow}"])
