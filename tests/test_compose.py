"""Composing configs from the package's YAML groups: every suite row as recorded, one-line errors, one's own
files and folders, and a run folder's config.yaml that trains the run again bit for bit."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import pytest
from safetensors.torch import load_file

from dynflowdrive.cli import main
from dynflowdrive.compose import CONFIG_DIR, GROUPS, compose, compose_config, options
from dynflowdrive.config import Config, ConfigError, config_to_dict
from dynflowdrive.experiments import suites

REFERENCE = json.loads((Path(__file__).parent / "data" / "resolved_configs.json").read_text())["digests"]


# fields the schema gained after the digests were recorded, at the defaults that leave a run as it was
ADDED = {"model": {"pdm_target": "pdms", "pdm_reads": "mode", "pdm_tracked": False, "refine_guard": False,
                   "bev_world": False, "bev_pool": 2, "bev_flow_steps": 5},
         "train": {"bev_epochs": 30, "bev_stride": 2},
         "selection": {"at_inference": "score_head", "safe_weight": 4.0}}


def digest(config) -> str:
    data = config_to_dict(config)
    data["world"].pop("test_scenes")
    assert data.pop("allow_untrained") is False  # read on real data only (data/sources.py check_pretrained)
    for section, fields in ADDED.items():
        for name, default in fields.items():
            assert data[section].pop(name) == default, f"{section}.{name}"  # a recorded row leaves it at its default
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def test_every_suite_row_resolves_to_its_recorded_config():
    """Every row at the committed suite's scale, and every scale for the first and the last row (a Hydra
    composition takes about 0.3 s, so not all 296 pairs of the reference)."""
    variants, scales = {key.split("@")[0] for key in REFERENCE}, {key.split("@")[1] for key in REFERENCE}
    assert len(variants) == 37 and scales == {"default", "small", "main", "long", "converged", "route", "trunk",
                                              "trunk_mlp"}
    assert variants == set(suites.suite_variants(tuple(t for ts in suites.SUITES.values() for t in ts)))
    pairs = [(key, "trunk_mlp") for key in sorted(variants)]
    pairs += [(key, scale) for key in ("vanilla", "dfd_live_warp_pixels") for scale in sorted(scales)]
    wrong = [f"{key}@{scale}" for key, scale in pairs
             if digest(suites.run_config(key, scale, seed=0)) != REFERENCE[f"{key}@{scale}"]]
    assert wrong == []


def test_a_scale_states_what_it_prepares():
    assert suites.compose_run("vanilla", "route", 0).prepare == {}
    assert suites.compose_run("dynflowdrive", "trunk", 0).prepare == {"trunk": {"scale": "route", "seed": 0}}
    assert suites.compose_run("dynflowdrive", "trunk_mlp", 3).prepare == {
        "trunk": {"scale": "route", "seed": 0}, "ego_mlp": {"scale": "trunk_mlp", "seed": 0, "recipe": "tuned"}}


def test_the_default_composition_is_the_synthetic_world_in_the_ego_setting(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # from any working directory: the groups are package data
    composed = compose()
    assert composed.choices == {"world": "synthetic", "world_model": "none", "selection": "none", "setting": "ego",
                                "scale": None, "experiment": None}
    config = composed.config
    assert (config.world.test_scenes, config.data.path, config.model.ego_status) == (20, "data/synthetic", True)
    assert compose_config(["setting=plain"]).model.ego_status is False
    paper = compose_config(["experiment=dynflowdrive", "scale=trunk_mlp", "seed=3", "train.lr=2e-3"])
    assert (paper.world_model.kind, paper.world_model.features, paper.selection.criterion) == (
        "flow", "vae", "l2_rec_stability")
    assert (paper.seed, paper.train.lr, paper.train.max_steps, paper.model.refine) == (3, 2e-3, 2000, True)


def test_every_group_lists_its_files():
    assert set(GROUPS) == {p.name for p in CONFIG_DIR.iterdir() if p.is_dir()}
    assert options("scale") == ["converged", "default", "long", "main", "route", "small", "trunk", "trunk_mlp"]
    assert {"vanilla", "dynflowdrive", "dfd_recommended", "dfd_live_warp_pixels", "navsim_dynflowdrive",
            "nuscenes_ssr", "nuscenes_law"} <= set(options("experiment"))
    for group in GROUPS:  # every file of every group composes on its own
        for name in options(group):
            companion = "world_model=flow" if group == "selection" else "world_model.cache_latents=true"
            navsim = ["world=navsim"] if (group, name) == ("setting", "navsim") else []
            words = [f"{group}={name}", companion, *navsim]
            assert compose(words).choices[group] == name


@pytest.mark.parametrize("words, message", [
    (["scale=huge"], r"^scale=huge: no such scale config; valid: converged, default, long, main, route, small, "
                     r"trunk, trunk_mlp$"),
    (["experiment=dynflowdrve"], r"^experiment=dynflowdrve: no such experiment config; valid: .*dynflowdrive, "),
    (["train.lrr=1"], r"^override train.lrr=1: unknown key train.lrr \(valid keys of train: .*\blr\b"),
    (["colour=red"], r"^override colour=red: unknown key colour \(valid keys of the top level: "),
    (["train.lr=${model.width}"], r"^override train.lr=\$\{model.width\}: train.lr holds an interpolation "
                                  r"'\$\{model.width\}'; a config is plain data"),
    (["experiment=dynflowdrive", "world_model.num_steps=0"], r"^override world_model.num_steps=0: "
                                                             r"world_model.num_steps must be >= 1, got 0$"),
    (["experiment=dynflowdrive", "world_model.num_steps=1", "world_model.num_steps=0"],
     r"^override world_model.num_steps=0: world_model.num_steps must be >= 1, got 0$"),
    (["train.lr"], r"override 'train.lr' must look like GROUP=NAME or section.key=value"),
])
def test_a_wrong_word_is_one_line_naming_the_choices(words, message):
    with pytest.raises(ConfigError, match=message) as error:
        compose(words)
    assert "\n" not in str(error.value)


def test_a_class_path_is_an_unknown_key(tmp_path):
    own = tmp_path / "mine.yaml"
    own.write_text("model:\n  _target_: os.system\n")
    with pytest.raises(ConfigError, match=r"^.*mine.yaml: unknown key model._target_ \(valid keys of model: "):
        compose(config_file=own)


def test_ones_own_file_and_group_folder(tmp_path):
    own = tmp_path / "mine.yaml"
    own.write_text("defaults:\n  - experiment: dynflowdrive\n  - scale: small\ntrain:\n  max_steps: 7\n")
    config = compose_config(["seed=2"], config_file=own)
    assert (config.world_model.kind, config.train.max_steps, config.train.batch_size, config.seed) == (
        "flow", 7, 4, 2)
    assert compose_config(["train.max_steps=9"], config_file=own).train.max_steps == 9  # the command line last
    own.write_text("defaults:\n  - colour: red\n")
    with pytest.raises(ConfigError, match=r"mine.yaml: defaults entry \{'colour': 'red'\} must be 'GROUP: NAME'"):
        compose(config_file=own)
    folder = tmp_path / "groups"
    (folder / "world_model").mkdir(parents=True)
    (folder / "world_model" / "wide.yaml").write_text("kind: flow\nfeatures: grid\nwidth: 96\nheads: 4\n")
    assert "wide" in options("world_model", (folder,))
    wide = compose_config(["world_model=wide"], config_dirs=(folder,)).world_model
    assert (wide.kind, wide.features, wide.width) == ("flow", "grid", 96)
    with pytest.raises(ConfigError, match=r"^world_model=wide: no such world_model config; valid: .*none, static"):
        compose(["world_model=wide"])  # not searched without the folder


def test_a_run_folders_config_yaml_trains_the_run_again_bit_for_bit(tiny_dataset, tmp_path, monkeypatch):
    root, _ = tiny_dataset
    monkeypatch.chdir(tmp_path)
    words = ["experiment=vanilla", "scale=small", "train.max_steps=3", "world.cameras=nuscenes"]
    assert main(["train", *words, "--data", str(root), "--out", "a", "--quiet"]) == 0
    saved = tmp_path / "a" / "config.yaml"
    assert saved.read_text().startswith("# The resolved config of this run.")
    assert compose_config(config_file=saved) == compose_config(words)
    assert main(["train", "--config", str(saved), "--data", str(root), "--out", "b", "--quiet"]) == 0
    first = load_file(str(tmp_path / "a" / "checkpoints" / "last.safetensors"))
    again = load_file(str(tmp_path / "b" / "checkpoints" / "last.safetensors"))
    assert first.keys() == again.keys() and all(first[k].equal(again[k]) for k in first)
    assert (tmp_path / "b" / "config.yaml").read_text() == saved.read_text()


def test_an_experimental_switch_is_noted_in_one_line_and_listed_in_the_docs(tmp_path, capsys):
    from dynflowdrive.config import EXPERIMENTAL, experimental_notes

    assert experimental_notes(compose_config(["experiment=dynflowdrive"])) == []
    notes = experimental_notes(compose_config(["loss.score_target=criterion", "world_model.warp_depth=learned",
                                               "world_model.ego_warp=true", "world_model.features=grid",
                                               "world_model.kind=flow"]))
    assert [note.split(" is experimental: ")[0] for note in notes] == [
        "loss.score_target=criterion", "world_model.warp_depth=learned"]
    assert main(["train", "loss.score_temperature=0.3", "--data", str(tmp_path / "none"), "--out",
                 str(tmp_path / "run")]) == 2  # no data: refused, after the note
    assert "note: loss.score_temperature=0.3 is experimental: soft score targets" in capsys.readouterr().err
    table = (Path(__file__).parents[1] / "docs" / "configs.md").read_text().split("## Experimental switches")[1]
    assert [line.split("`")[1] for line in table.splitlines() if line.startswith("| `")] == list(EXPERIMENTAL)


def test_a_command_checks_its_config_against_what_the_world_model_declares(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "world_model=static", "selection=stability", "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip() == (
        "error: world_model=static selection=stability: selection.criterion 'l2_rec_stability' needs "
        "world_model.kind 'flow' (a world model that gives the stability S), got 'static'")
    assert main(["evaluate", "--planner", "expert", "world_model.kind=bogus"]) == 2
    assert "error: command line: world_model.kind must be one of 'none', 'static', 'flow', got 'bogus'" in (
        capsys.readouterr().err)
    assert not out.exists()


def test_the_words_may_stand_on_either_side_of_the_options(capsys):
    from dynflowdrive.cli import build_parser, parse_words

    args = parse_words(build_parser(), ["train", "scale=small", "--out", "x", "train.lr=1e-3", "seed=2"])
    assert (args.overrides, str(args.out)) == (["scale=small", "train.lr=1e-3", "seed=2"], "x")
    assert main(["train", "scale=small", "--out", "x", "--bogus"]) == 2
    assert "error: unrecognized arguments: --bogus" in capsys.readouterr().err


def test_every_value_of_the_literal_reading_is_marked_paper_or_ours():
    """experiment/dynflowdrive.yaml marks each value as stated by the paper or chosen by us (docs/world_model.md)."""
    import yaml

    path = CONFIG_DIR / "experiment" / "dynflowdrive.yaml"
    lines = path.read_text().splitlines()
    sections = yaml.safe_load(path.read_text())
    values = [(section, key) for section in ("world_model", "selection", "loss") for key in sections[section]]
    assert len(values) >= 30
    for section, key in values:
        line = next(line for line in lines if line.startswith(f"  {key}:")
                    and lines.index(line) > lines.index(f"{section}:"))
        assert re.search(r"#\s*(paper|ours):", line), f"{section}.{key} is not marked: {line!r}"
    # spelled out, they are the schema's defaults but for the two that make it DynFlowDrive: the file restates the
    # reading and changes none of it
    config, defaults = compose_config(["experiment=dynflowdrive"]), Config()
    for section, key in values:
        assert getattr(getattr(config, section), key) == sections[section][key], f"{section}.{key}"
        if (section, key) not in (("world_model", "kind"), ("selection", "criterion")):
            assert getattr(getattr(defaults, section), key) == sections[section][key], f"{section}.{key}"
