"""Configs are typed data: unknown keys, wrong types, bad ranges and YAML errors name the file and field."""

from __future__ import annotations

import pytest

from dynflowdrive.config import ConfigError, config_to_dict, load_config


def _write(tmp_path, text):
    path = tmp_path / "run.yaml"
    path.write_text(text)
    return path


def test_defaults_and_yaml_values_and_overrides(tmp_path):
    path = _write(tmp_path, "seed: 3\nworld:\n  train_scenes: 7\n  lanes_per_direction: [2]\n")
    config = load_config(path, ["data.delta=1", "world.val_scenes=2"])
    assert (config.seed, config.world.train_scenes, config.world.val_scenes) == (3, 7, 2)
    assert config.world.lanes_per_direction == (2,)
    assert config.data.delta == 1 and config.data.num_future == 6  # untouched default
    assert config.world.keyframe_every == 5 and config.world.num_keyframes == 40  # derived
    assert config_to_dict(config)["world"]["lanes_per_direction"] == [2]


def test_misspelt_key_names_the_field(tmp_path):
    path = _write(tmp_path, "world:\n  train_scene: 7\n")
    with pytest.raises(ConfigError, match=r"run.yaml: unknown key world.train_scene \(valid keys of world:"):
        load_config(path)


def test_out_of_range_and_wrong_type_name_file_and_dotted_field(tmp_path):
    with pytest.raises(ConfigError, match=r"run.yaml: world.image_height must be >= 16, got 8"):
        load_config(_write(tmp_path, "world:\n  image_height: 8\n"))
    with pytest.raises(ConfigError, match=r"run.yaml: data.num_future must be an integer, got 'six'"):
        load_config(_write(tmp_path, "data:\n  num_future: six\n"))
    with pytest.raises(ConfigError, match=r"world.cameras must be one of 'nuscenes', 'front3', 'front', 'ring', got"):
        load_config(_write(tmp_path, "world:\n  cameras: fish\n"))


def test_yaml_syntax_error_names_file_and_line(tmp_path):
    with pytest.raises(ConfigError, match=r"run.yaml: YAML syntax error at line \d+, column \d+"):
        load_config(_write(tmp_path, "world:\n  train_scenes: [1, 2\n"))


def test_yaml_cannot_run_code(tmp_path):
    path = _write(tmp_path, "seed: !!python/object/apply:os.system ['echo pwned']\n")
    with pytest.raises(ConfigError, match=r"YAML syntax error"):
        load_config(path)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match=r"nope.yaml: config file not found"):
        load_config(tmp_path / "nope.yaml")


def test_exponent_without_dot_is_a_number():
    config = load_config(None, ["train.lr=1e-3"])
    assert config.train.lr == 0.001
    with pytest.raises(ConfigError, match=r"train.lr must be a number, got 'fast'"):
        load_config(None, ["train.lr=fast"])


def test_history_planner_needs_history_samples(tmp_path):
    with pytest.raises(ConfigError, match="model.history needs data.history: true"):
        load_config(_write(tmp_path, "model:\n  history: true\n"))
    config = load_config(_write(tmp_path, "model:\n  history: true\ndata:\n  history: true\n"))
    assert config.model.history and config.data.history


def test_ego_prior_needs_ego_status():
    with pytest.raises(ConfigError, match="model.ego_prior needs ego_status: true"):
        load_config(None, ["model.ego_prior=true"])
    assert load_config(None, ["model.ego_prior=true", "model.ego_status=true"]).model.ego_prior
