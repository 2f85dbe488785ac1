"""The frozen perception trunk (model.trunk): taken over from a checkpoint, fixed, and read from its cache."""

from __future__ import annotations

import pytest
import torch

from dynflowdrive.data.sample import collate
from dynflowdrive.errors import UserError
from dynflowdrive.model.trunk_store import prepare_trunk_features, store_path
from dynflowdrive.train.checkpoint import save_checkpoint
from dynflowdrive.train.module import PlannerModule
from tests.test_variants import tiny


@pytest.fixture(scope="module")
def donor(tmp_path_factory: pytest.TempPathFactory):
    """A planner checkpoint (seed 5) whose trunk the tests take over."""
    torch.manual_seed(5)
    module = PlannerModule(tiny("vanilla"))
    return save_checkpoint(tmp_path_factory.mktemp("donor") / "donor", module.planner, module.config), module


def trunk_state(module: PlannerModule) -> dict[str, torch.Tensor]:
    return {name: tensor for name, tensor in module.planner.state_dict().items()
            if name.startswith(("encoder.backbone.", "encoder.projection."))}


def with_trunk(path, *overrides: str) -> PlannerModule:
    torch.manual_seed(0)
    return PlannerModule(tiny("vanilla", f"model.trunk={path}", *overrides))


def test_the_trunk_is_the_donors_frozen_and_every_other_part_starts_as_without_it(donor):
    path, donor_module = donor
    module = with_trunk(path)
    torch.manual_seed(0)
    plain = PlannerModule(tiny("vanilla"))
    donor_trunk, trunk = trunk_state(donor_module), trunk_state(module)
    assert set(trunk) == set(donor_trunk) and all(torch.equal(trunk[k], donor_trunk[k]) for k in trunk)
    assert not torch.equal(trunk["encoder.projection.weight"], trunk_state(plain)["encoder.projection.weight"])
    for name, tensor in plain.planner.state_dict().items():  # the rest: the same seed's initialisation
        if name not in trunk:
            assert torch.equal(module.planner.state_dict()[name], tensor), name
    encoder = module.planner.encoder
    frozen = [*encoder.backbone.parameters(), *encoder.projection.parameters()]
    assert not any(p.requires_grad for p in frozen)
    from dynflowdrive.train.schedule import adamw

    optimised = {id(p) for group in adamw(module.parameters(), 1e-3, 0.0).param_groups for p in group["params"]}
    assert not any(id(p) in optimised for p in frozen)
    module.train()
    assert not encoder.backbone.training and encoder.layers.training


def test_cached_features_give_the_plan_the_images_give(tiny_dataset, donor):
    from dynflowdrive.data.synthetic.dataset import SyntheticDataset

    root, _ = tiny_dataset
    module = with_trunk(donor[0]).eval()
    dataset = SyntheticDataset(root, "train")
    assert prepare_trunk_features(module.planner.encoder, dataset) is None  # no cache folder: in memory
    assert len(module.planner.encoder.feature_cache) == len(dataset)
    batch = collate([dataset[i] for i in range(4)])
    with torch.no_grad():
        cached = module.planner.forward_batch(batch)
        features = module.planner.encoder.feature_cache
        module.planner.encoder.feature_cache = {}
        computed = module.planner.forward_batch(batch)
        module.planner.encoder.feature_cache = features
        # a batch the cache does not hold whole is computed from its images
        batch.meta[0] = {**batch.meta[0], "token": "elsewhere"}
        partly = module.planner.forward_batch(batch)
    torch.testing.assert_close(cached.trajectories, computed.trajectories, rtol=0, atol=1e-5)
    torch.testing.assert_close(cached.scores, computed.scores, rtol=0, atol=1e-5)
    torch.testing.assert_close(partly.trajectories, computed.trajectories, rtol=0, atol=0)


def test_the_cache_folder_is_written_once_read_by_the_next_run_and_keyed_by_the_trunk(tiny_dataset, donor, tmp_path,
                                                                                      monkeypatch):
    from dynflowdrive.data.synthetic.dataset import SyntheticDataset
    from dynflowdrive.model import trunk_store

    root, _ = tiny_dataset
    dataset = SyntheticDataset(root, "val")
    first = with_trunk(donor[0]).planner.encoder
    path = prepare_trunk_features(first, dataset, tmp_path)
    assert path is not None and path.is_file() and path.parent == tmp_path
    assert not [p for p in tmp_path.iterdir() if p != path]  # no temporary file left

    def refuse(*args, **kwargs):
        raise AssertionError("the features were computed again")

    monkeypatch.setattr(trunk_store, "encode_dataset", refuse)
    second = with_trunk(donor[0]).planner.encoder
    assert prepare_trunk_features(second, dataset, tmp_path) == path
    assert second.feature_cache.keys() == first.feature_cache.keys()
    assert all(torch.equal(second.feature_cache[k], first.feature_cache[k]) for k in first.feature_cache)
    torch.manual_seed(1)
    other = PlannerModule(tiny("vanilla")).planner.encoder  # another trunk: another file
    assert store_path(tmp_path, other, dataset) != path


def test_training_moves_everything_but_the_trunk_and_the_checkpoint_plans_from_images(tiny_dataset, donor, tmp_path):
    from dynflowdrive.data.synthetic.dataset import SyntheticDataset
    from dynflowdrive.train.checkpoint import load_planner
    from dynflowdrive.train.loop import train

    root, _ = tiny_dataset
    config = tiny("vanilla", f"model.trunk={donor[0]}", f"model.trunk_cache_dir={tmp_path / 'cache'}",
                  "train.max_steps=3")
    dataset = SyntheticDataset(root, "train")
    weights = train(config, tmp_path / "run", dataset, SyntheticDataset(root, "val"), verbose=False)
    assert len(list((tmp_path / "cache").iterdir())) == 2  # train and val
    planner, _ = load_planner(weights)
    state, donor_trunk = planner.state_dict(), trunk_state(donor[1])
    assert all(torch.equal(state[name], tensor) for name, tensor in donor_trunk.items())
    start = with_trunk(donor[0]).planner.state_dict()
    moved = {name for name, tensor in start.items() if not torch.equal(state[name], tensor)}
    assert len(moved) > len(start) // 2 and not moved & set(donor_trunk)  # the steps train all the rest
    assert planner.encoder.feature_cache == {}  # the exported planner reads images
    batch = collate([dataset[i] for i in range(2)])
    assert torch.isfinite(planner.plan(batch)).all()


def test_a_trunk_of_another_shape_and_a_cache_folder_without_a_trunk_are_one_line_errors(donor):
    from dynflowdrive.config import ConfigError

    with pytest.raises(UserError, match="model.trunk: .* holds another projection") as error:
        PlannerModule(tiny("vanilla", f"model.trunk={donor[0]}", "model.width=16", "model.heads=2"))
    assert "\n" not in str(error.value)
    with pytest.raises(ConfigError, match="model.trunk_cache_dir") as error:
        tiny("vanilla", "model.trunk_cache_dir=somewhere")
    assert "\n" not in str(error.value)
