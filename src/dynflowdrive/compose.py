"""Composing a run's config from the YAML groups shipped in ``dynflowdrive/configs`` (Hydra's compose API).

A command line holds two kinds of ``key=value`` words:

- ``GROUP=NAME`` picks a file of a group (``world``, ``world_model``, ``selection``, ``setting``, ``scale``,
  ``experiment``): ``experiment=dynflowdrive scale=trunk_mlp``. Hydra composes the groups by the ``defaults:``
  list of ``configs/config.yaml``, later entries over earlier ones, the experiment last.
- ``section.key=value`` (and ``seed=3``) sets one value of the composed result, parsed as YAML.

A user's own file (``--config FILE``) is plain data merged over the composition before the single values; its
optional ``defaults:`` list picks group files the same way (``- scale: trunk``). A run folder's ``config.yaml``,
the fully resolved config, is such a file: training from it alone reproduces the run. Folders named with
``config_dirs`` are searched for group files too (``DIR/world_model/NAME.yaml``), after the package's.

Composition only: the result is mapped onto the dataclasses of :mod:`dynflowdrive.config`, whose unknown-key and
range errors name the field, so a ``_target_`` class path is an unknown key, and an interpolation (``${...}``) is
refused: a config is data and cannot run code. An error names where the wrong value came from: the file, the
group words, or the command-line word (``override train.lr=abc: train.lr must be a number, got 'abc'``). Every
YAML file is read refusing a key written twice (:class:`dynflowdrive.config.UniqueKeyLoader`): a user's file
here, a group file through Hydra (whose loader refuses it too; the file is then read again to name both lines).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from dynflowdrive.config import Config, ConfigError, config_from_dict, read_yaml, with_overrides

CONFIG_DIR = Path(__file__).parent / "configs"
GROUPS = ("world", "world_model", "selection", "setting", "scale", "experiment")
PREPARE = "prepare"  # a scale's prerequisites (a trunk donor, an ego-status MLP); not part of the run's config


@dataclass(frozen=True)
class Composed:
    """A composed config: the validated run config, the group choices it was made of, what its scale needs
    built before the run (``prepare``: {} for most scales; ``{"trunk": {"scale": "route", "seed": 0}}``), and
    where it came from as its errors name it (``source``: the file, the group words, or "command line")."""

    config: Config
    choices: dict[str, str | None]
    prepare: dict[str, dict[str, Any]]
    source: str


def options(group: str, config_dirs: tuple[Path, ...] = ()) -> list[str]:
    """The names a group offers (``experiment`` names may hold a ``/``), from the package and ``config_dirs``."""
    names: set[str] = set()
    for root in (CONFIG_DIR, *map(Path, config_dirs)):
        folder = root / group
        if folder.is_dir():
            names |= {str(p.relative_to(folder).with_suffix("")) for p in folder.rglob("*.yaml")}
    return sorted(names)


def split_overrides(words: list[str] | tuple[str, ...]) -> tuple[list[str], list[str]]:
    """Split command-line words into group choices (``scale=trunk``) and single values (``train.lr=1e-3``)."""
    groups, values = [], []
    for word in words:
        if "=" not in word:
            raise ConfigError(f"override {word!r} must look like GROUP=NAME or section.key=value")
        (groups if word.split("=", 1)[0].strip() in GROUPS else values).append(word.strip())
    return groups, values


def _file_defaults(data: dict, where: str) -> list[str]:
    """A user file's ``defaults:`` list (``- scale: trunk``) as group choices."""
    entries = data.pop("defaults", None) or []
    if not isinstance(entries, list):
        raise ConfigError(f"{where}: defaults must be a list of 'GROUP: NAME' entries, got {type(entries).__name__}")
    choices = []
    for entry in entries:
        if not (isinstance(entry, dict) and len(entry) == 1 and next(iter(entry)) in GROUPS):
            raise ConfigError(f"{where}: defaults entry {entry!r} must be 'GROUP: NAME' with GROUP one of "
                              f"{', '.join(GROUPS)}")
        (group, name), = entry.items()
        choices.append(f"{group}={name}")
    return choices


def _merge(base: dict, top: dict) -> dict:
    """``top`` over ``base``, section by section (a value that is not a mapping replaces)."""
    out = dict(base)
    for key, value in top.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _refuse_interpolation(data: Any, name: str) -> None:
    if isinstance(data, dict):
        for key, value in data.items():
            _refuse_interpolation(value, f"{name}.{key}" if name else str(key))
    elif isinstance(data, list):
        for index, value in enumerate(data):
            _refuse_interpolation(value, f"{name}[{index}]")
    elif isinstance(data, str) and "${" in data:
        raise ConfigError(f"{name} holds an interpolation {data!r}; a config is plain data: write the value")


def _hydra(groups: list[str], config_dirs: tuple[Path, ...]) -> tuple[dict, dict[str, str | None]]:
    """The groups composed by Hydra: plain data and the choice of every group."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException, MissingConfigException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    words = list(groups)
    if config_dirs:
        words.append("hydra.searchpath=[" + ",".join(f"file://{Path(d).resolve()}" for d in config_dirs) + "]")
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3", job_name="dynflowdrive"):
            composed = compose("config", overrides=words, return_hydra_config=True)
    except MissingConfigException as error:
        group = next((g for g in GROUPS if f"'{g}/" in str(error) or f"'{g}'" in str(error)), None)
        if group is None:
            raise ConfigError(str(error).splitlines()[0]) from None
        asked = next((w.split("=", 1)[1] for w in groups if w.split("=", 1)[0] == group), "?")
        raise ConfigError(f"{group}={asked}: no such {group} config; valid: "
                          f"{', '.join(options(group, config_dirs))}") from None
    except (HydraException, OmegaConfBaseException) as error:
        raise ConfigError(str(error).splitlines()[0]) from None
    except yaml.YAMLError as error:  # a group file: a key written twice (Hydra's loader refuses it), bad syntax
        raise _group_file_error(error) from None
    finally:
        GlobalHydra.instance().clear()
    choices = {group: OmegaConf.select(composed, f"hydra.runtime.choices.{group}") for group in GROUPS}
    data = OmegaConf.to_container(composed, resolve=False)
    data.pop("hydra")
    return data, choices


def _group_file_error(error: yaml.YAMLError) -> ConfigError:
    """The one-line error of a group file Hydra could not read: the file read again by the package's loader,
    which names a key written twice by both its lines."""
    mark = getattr(error, "problem_mark", None)
    name = getattr(mark, "name", None)
    if name and Path(name).is_file():
        try:
            read_yaml(name)
        except ConfigError as named:
            return named
    where = f"{name}:{mark.line + 1}" if mark is not None and name else "a group file"
    return ConfigError(f"{where}: {getattr(error, 'problem', None) or str(error).splitlines()[0]}")


def _layers(overrides: list[str] | tuple[str, ...], config_file: str | Path | None,
            config_dirs: tuple[Path, ...]) -> tuple[dict, list[str], dict[str, str | None], str]:
    """(the groups composed with ``config_file`` over them, the section.key=value words, the group choices,
    where the first came from as errors name it: the file, the group words or "command line")."""
    groups, values = split_overrides(overrides)
    top: dict = {}
    where = " ".join(groups) or "command line"
    if config_file is not None:
        where = str(config_file)
        top = read_yaml(config_file)
        groups = [*_file_defaults(top, where), *groups]
    data, choices = _hydra(groups, tuple(config_dirs))
    return _merge(data, top), values, choices, where


def _plain(data: dict) -> dict:
    _refuse_interpolation(data, "")
    return data


def compose_dict(overrides: list[str] | tuple[str, ...] = (), config_file: str | Path | None = None,
                 config_dirs: tuple[Path, ...] = ()) -> tuple[dict, dict[str, str | None]]:
    """The composed config as plain data (with its ``prepare`` section) and the group choices.

    Raises:
        ConfigError: one line naming the group, file, command-line word or field that is wrong.
    """
    base, values, choices, where = _layers(overrides, config_file, config_dirs)
    return with_overrides(base, values, where, _plain), choices


def _validated(data: dict) -> tuple[Config, dict[str, dict[str, Any]]]:
    data = dict(_plain(data))
    prepare = data.pop(PREPARE, None) or {}
    return config_from_dict(data), prepare


def compose(overrides: list[str] | tuple[str, ...] = (), config_file: str | Path | None = None,
            config_dirs: tuple[Path, ...] = ()) -> Composed:
    """Compose, validate and return a run's config (see the module docstring).

    Raises:
        ConfigError: one line naming the group, file, command-line word or field that is wrong.
    """
    base, values, choices, where = _layers(overrides, config_file, config_dirs)
    config, prepare = with_overrides(base, values, where, _validated)
    return Composed(config, choices, prepare, where)


def compose_config(overrides: list[str] | tuple[str, ...] = (), config_file: str | Path | None = None,
                   config_dirs: tuple[Path, ...] = ()) -> Config:
    """Only the validated config of :func:`compose`."""
    return compose(overrides, config_file, config_dirs).config
