"""The paper's ablations on the synthetic benchmark (`dynflowdrive ablate`) and the runs they are made of.

A *variant* is an experiment config (``configs/experiment/<key>.yaml``); a *run* is one variant at one seed and
scale (``configs/scale/<scale>.yaml``), composed by :func:`dynflowdrive.compose.compose`, trained with
:func:`dynflowdrive.train.loop.train` and scored on the val and test splits with the open-loop metrics (VAD protocol)
and the PDM score. Runs resume: a run whose ``metrics.json`` exists is read, not redone. A suite's tables
(``configs/suites.yaml``) report mean ± std over seeds of the *test* split (never tuned on); the retuned vanilla
baseline picks its learning rate on *val*.

All variants run in the ◇ setting (ego status on, ``configs/setting/ego.yaml``, the default): a single frame of the
synthetic world does not show the ego speed, and without it no planner beats constant velocity.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from dynflowdrive.compose import CONFIG_DIR, Composed, compose, options
from dynflowdrive.config import Config, PdmConfig, read_yaml
from dynflowdrive.errors import UserError

SUITES_FILE = CONFIG_DIR / "suites.yaml"
DEFAULT_REGULARISER = PdmConfig().velocity_regulariser
RETUNED = "vanilla_retuned"  # not a run: the vanilla run (of the grid) with the best val L2
RETUNE_GRID = ("vanilla", "vanilla_lr0.00015", "vanilla_lr0.0015")  # the retuned baseline's lr grid, chosen on val


@dataclass(frozen=True)
class Variant:
    """One configuration of the suite: the experiment ``configs/experiment/<key>.yaml``."""

    key: str


def variants() -> dict[str, Variant]:
    """Every experiment config by name."""
    return {key: Variant(key) for key in options("experiment")}


VARIANTS = variants()


@dataclass(frozen=True)
class Table:
    """Rows (label, variant key), the paper's nuScenes numbers (L2 avg m, CR avg %) for orientation, and at
    most how many seeds the table reads (``max_seeds``; None: the suite's ``--seeds``)."""

    name: str
    title: str
    rows: tuple[tuple[str, str], ...]
    paper: dict[str, tuple[float, float]] = field(default_factory=dict)
    max_seeds: int | None = None

    def seeds(self, requested: int) -> int:
        """How many seeds (0 .. n-1) this table reads when the suite asks for ``requested``."""
        return requested if self.max_seeds is None else min(requested, self.max_seeds)


def read_suites(path: Path = SUITES_FILE) -> tuple[dict[str, tuple[Table, ...]], dict[str, Table]]:
    """The suites of ``path``: each suite's tables, and per suite the table whose runs get world-health figures.

    Raises:
        UserError: a row names no experiment config, or a suite names no table.
    """
    data = read_yaml(path)  # a key written twice is refused, naming both lines
    tables = {}
    for name, entry in data["tables"].items():
        rows = tuple((str(label), str(key)) for label, key in entry["rows"])
        unknown = [key for _, key in rows if key != RETUNED and key not in VARIANTS]
        if unknown:
            raise UserError(f"{path}: tables.{name} row {unknown[0]!r} is no experiment config; valid: "
                            f"{', '.join(VARIANTS)}")
        tables[name] = Table(name, entry["title"], rows, {k: tuple(v) for k, v in entry.get("paper", {}).items()},
                             entry.get("max_seeds"))
    suites, health = {}, {}
    for name, entry in data["suites"].items():
        missing = [t for t in entry["tables"] if t not in tables]
        if missing:
            raise UserError(f"{path}: suites.{name} names no table {missing[0]!r}; tables: {', '.join(tables)}")
        suites[name] = tuple(tables[t] for t in entry["tables"])
        if entry.get("health"):
            health[name] = tables[entry["health"]]
    return suites, health


SUITES, HEALTH_SUITES = read_suites()


def _table_variants(table: Table) -> list[str]:
    """The variant keys of one table's rows (the retuned row stands for the lr grid)."""
    keys: list[str] = []
    for _, key in table.rows:
        wanted = list(RETUNE_GRID) if key == RETUNED else [key]
        keys += [k for k in wanted if k not in keys]
    return keys


def suite_variants(tables: tuple[Table, ...]) -> list[str]:
    """The variant keys a suite trains, in first-use order (the retuned row adds the lr grid)."""
    keys: list[str] = []
    for table in tables:
        keys += [k for k in _table_variants(table) if k not in keys]
    return keys


def variant_seeds(tables: tuple[Table, ...], seeds: int) -> dict[str, int]:
    """Per variant key, how many seeds the suite trains: the most any of its tables reads."""
    out: dict[str, int] = {}
    for table in tables:
        for key in _table_variants(table):
            out[key] = max(out.get(key, 0), table.seeds(seeds))
    return out


def compose_run(variant: Variant | str, scale: str, seed: int, extra: tuple[str, ...] = (),
                config_dirs: tuple[Path, ...] = ()) -> Composed:
    """The composed config of one run: the experiment, the scale, the seed, then ``extra`` (e.g. where the VAE
    is), with what the scale needs built first (``Composed.prepare``)."""
    key = variant.key if isinstance(variant, Variant) else variant
    return compose([f"experiment={key}", f"scale={scale}", f"seed={seed}", *extra], config_dirs=config_dirs)


def run_config(variant: Variant | str, scale: str, seed: int, extra: tuple[str, ...] = (),
               config_dirs: tuple[Path, ...] = ()) -> Config:
    """The resolved config of one run (:func:`compose_run` without what its scale prepares)."""
    return compose_run(variant, scale, seed, extra, config_dirs).config


# ------------------------------------------------------------------------------------------ tables


HEALTH_SAMPLES = 240  # val samples of every run's world-health figures (the first ones, about 6 scenes)


HEALTH_RENDERED = 4  # alternatives per sample whose futures are rendered for rendered_ranking (where readable)
