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
refused: a config is data and cannot run code.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dynflowdrive.config import Config, ConfigError, apply_overrides, config_from_dict, read_yaml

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
    finally:
        GlobalHydra.instance().clear()
    choices = {group: OmegaConf.select(composed, f"hydra.runtime.choices.{group}") for group in GROUPS}
    data = OmegaConf.to_container(composed, resolve=False)
    data.pop("hydra")
    return data, choices


def compose_dict(overrides: list[str] | tuple[str, ...] = (), config_file: str | Path | None = None,
                 config_dirs: tuple[Path, ...] = ()) -> tuple[dict, dict[str, str | None]]:
    """The composed config as plain data (with its ``prepare`` section) and the group choices.

    Raises:
        ConfigError: one line naming the group, file or field that is wrong.
    """
    groups, values = split_overrides(overrides)
    top: dict = {}
    where = "command line"
    if config_file is not None:
        where = str(config_file)
        top = read_yaml(config_file)
        groups = [*_file_defaults(top, where), *groups]
    data, choices = _hydra(groups, tuple(config_dirs))
    try:
        data = apply_overrides(_merge(data, top), values)
        _refuse_interpolation(data, "")
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from None
    return data, choices


def compose(overrides: list[str] | tuple[str, ...] = (), config_file: str | Path | None = None,
            config_dirs: tuple[Path, ...] = ()) -> Composed:
    """Compose, validate and return a run's config (see the module docstring).

    Raises:
        ConfigError: one line naming the group, file or field that is wrong.
    """
    data, choices = compose_dict(overrides, config_file, config_dirs)
    prepare = data.pop(PREPARE, None) or {}
    where = str(config_file) if config_file is not None else " ".join(split_overrides(overrides)[0]) or "command line"
    try:
        return Composed(config_from_dict(data), choices, prepare, where)
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from None


def compose_config(overrides: list[str] | tuple[str, ...] = (), config_file: str | Path | None = None,
                   config_dirs: tuple[Path, ...] = ()) -> Config:
    """Only the validated config of :func:`compose`."""
    return compose(overrides, config_file, config_dirs).config
