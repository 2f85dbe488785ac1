"""docs/extending.md step by step: its linear world model, registered by its line in WORLD_MODELS and its YAML
file in a group folder of one's own, trains through `dynflowdrive train world_model=linear`.

The module and the YAML file are read from the document itself, so the test follows what the page says.
"""

from __future__ import annotations

import csv
import importlib.util
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from dynflowdrive.cli import main
from dynflowdrive.compose import compose_config
from dynflowdrive.config import ConfigError
from dynflowdrive.model.world_interface import WorldModel
from dynflowdrive.model.world_models import WORLD_MODELS, check_world_model, world_model_class

pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning")]

DOC = Path(__file__).parents[1] / "docs" / "extending.md"
STEPS = 5
# the tests' budget: a tiny planner (scale small), a few steps, no validation pass
SHRINK = ["scale=small", f"train.max_steps={STEPS}", "train.log_every=1", "train.val_every=1000"]


def blocks(language: str) -> list[str]:
    """The document's fenced code blocks of ``language``."""
    return re.findall(rf"^```{language}\n(.*?)^```", DOC.read_text(), flags=re.MULTILINE | re.DOTALL)


@pytest.fixture
def linear(tmp_path, monkeypatch):
    """The document's class, imported from a file of its own and added to WORLD_MODELS (step 2), and the folder
    that holds its YAML file as world_model/linear.yaml (step 3)."""
    module_path = tmp_path / "linear_world_model.py"
    module_path.write_text(blocks("python")[0])
    spec = importlib.util.spec_from_file_location("linear_world_model", module_path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert "linear" not in WORLD_MODELS
    monkeypatch.setitem(WORLD_MODELS, "linear", module.LinearWorldModel)
    groups = tmp_path / "groups"
    (groups / "world_model").mkdir(parents=True)
    (groups / "world_model" / "linear.yaml").write_text(blocks("yaml")[0])
    return module.LinearWorldModel, groups


def test_the_documented_world_model_trains_its_term_into_the_loss(linear, tiny_dataset, tmp_path, monkeypatch):
    world_class, groups = linear
    assert issubclass(world_class, WorldModel) and not world_class.gives_stability
    prepared = []
    original = world_class.prepare
    monkeypatch.setattr(world_class, "prepare", lambda self, *args, **kwargs: prepared.append(args[1]) or
                        original(self, *args, **kwargs))
    out = tmp_path / "run"
    command = ["train", "--config-dir", str(groups), "world_model=linear", "selection=l2_rec", *SHRINK,
               "--data", str(tiny_dataset[0]), "--out", str(out), "--quiet"]
    assert main(command) == 0
    assert len(prepared) == 1 and len(prepared[0]) > 0  # once, before training, with the training split
    with open(out / "csv" / "metrics.csv") as handle:
        rows = [row for row in csv.DictReader(handle) if row.get("train/loss")]
    assert len(rows) == STEPS
    assert "train/flow" not in rows[0] and "train/stability" not in rows[0]  # it declares neither
    config = compose_config(["world_model=linear", "selection=l2_rec", *SHRINK], config_dirs=(groups,))
    assert (config.world_model.kind, config.world_model.features) == ("linear", "scene")
    for row in rows:  # L = L_traj + lambda_score L_score + lambda_rec L_rec: its L_rec reaches the loss
        parts = (float(row["train/trajectory"]) + config.loss.score_weight * float(row["train/score"])
                 + config.world_model.rec_weight * float(row["train/rec"]))
        assert float(row["train/loss"]) == pytest.approx(parts, rel=1e-5)
    assert float(rows[0]["train/rec"]) > 0
    # its zero-initialised map is trained: the gradient of L_rec reached its parameters
    world = load_file(str(out / "checkpoints" / "last.world.safetensors"))
    moved = {name: tensor for name, tensor in world.items() if name.startswith("world_model.")}
    assert set(moved) == {"world_model.move.weight", "world_model.move.bias"}
    assert all(tensor.abs().sum() > 0 for tensor in moved.values())
    assert not any(name.startswith("world") for name in load_file(str(out / "checkpoints" / "last.safetensors")))
    assert (out / "config.yaml").read_text().count("kind: linear") == 1  # the run trains again from its folder


def test_its_terms_are_the_documented_prediction(linear):
    world_class, groups = linear
    config = compose_config(["world_model=linear", *SHRINK], config_dirs=(groups,))
    model = world_model_class("linear").from_config(config)
    assert isinstance(model, world_class) and model.config is config.world_model
    torch.manual_seed(0)
    with torch.no_grad():
        model.move.weight.normal_()
    z_t, trajectories = torch.randn(2, 4, 32), torch.randn(2, 3, config.data.num_future, 3)
    step = model.move(trajectories.flatten(2) / config.world_model.trajectory_scale)  # (B, M, Ns*D)
    torch.testing.assert_close(model.predict(z_t, trajectories), z_t[:, None] + step.reshape(2, 3, 4, 32))


def test_a_name_that_is_not_mapped_and_a_capability_it_lacks_are_one_line_errors(linear, tiny_dataset, tmp_path,
                                                                                  monkeypatch, capsys):
    _, groups = linear
    with pytest.raises(ConfigError, match=r"^selection.criterion 'l2_rec_stability' needs world_model.kind 'flow' "
                                          r"\(a world model that gives the stability S\), got 'linear'$"):
        check_world_model(compose_config(["world_model=linear", "selection=stability"], config_dirs=(groups,)))
    with pytest.raises(ConfigError, match=r"^world_model.ego_warp needs world_model.kind 'flow' .*got 'static'$"):
        check_world_model(compose_config(["world_model.kind=static", "world_model.features=grid",
                                          "world_model.ego_warp=true"]))
    monkeypatch.delitem(WORLD_MODELS, "linear")  # the line of step 2 left out
    out = tmp_path / "unmapped"
    command = ["train", "--config-dir", str(groups), "world_model=linear", *SHRINK, "--data", str(tiny_dataset[0]),
               "--out", str(out), "--quiet"]
    assert main(command) == 2
    assert capsys.readouterr().err.strip() == (
        "error: world_model=linear scale=small: world_model.kind must be one of 'none', 'static', 'flow', got "
        "'linear'")
    assert not out.exists()  # refused before the run folder is claimed
