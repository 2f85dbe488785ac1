"""Which dataset a run reads: the one place that turns (config, split, data folder) into a torch Dataset of Samples,
and what a run on real data must be given.

A data folder is recognised by the ``format`` of its ``manifest.json``, whatever the config's ``data_source``:

- ``dynflowdrive-synthetic``: a world written by ``dynflowdrive generate`` (:class:`SyntheticDataset`);
- ``dynflowdrive-nuscenes-cache``: a cache written by ``dynflowdrive prepare-nuscenes`` (:class:`NuScenesCacheDataset`).

Without a folder, the config names it: ``data.path`` for ``data_source: synthetic``, ``nuscenes.cache`` (or, when
that is ``""``, the devkit tables under ``nuscenes.dataroot``) for ``data_source: nuscenes``.

On real data (nuScenes, and NavSim through its agent) a planner whose backbone starts from random weights, or
world features read through a VAE of random weights, give numbers of another method than the paper's, so a run
there names its weights: ``model.backbone_weights`` a local ImageNet state dict and ``world_model.vae_path`` a
local ``save_pretrained`` AutoencoderKL, or ``allow_untrained=true`` to start from random weights on purpose
(:func:`check_pretrained`). The synthetic world trains its small backbone from scratch and pretrains its own VAE.
"""

from __future__ import annotations

from pathlib import Path

from torch.utils.data import Dataset

from dynflowdrive.config import Config, ConfigError
from dynflowdrive.data.store import FORMAT as SYNTHETIC_FORMAT
from dynflowdrive.data.store import MANIFEST
from dynflowdrive.errors import DatasetError
from dynflowdrive.io.outputs import json_format


def sources() -> dict[str, str]:
    """A manifest's format -> the data_source that reads it."""
    from dynflowdrive.data.nuscenes.cache import FORMAT as NUSCENES_CACHE_FORMAT

    return {SYNTHETIC_FORMAT: "synthetic", NUSCENES_CACHE_FORMAT: "nuscenes"}


def held_by(root: str | Path) -> str | None:
    """The data_source whose data ``root`` holds by its manifest's format: "synthetic", "nuscenes" or None (no
    readable manifest).

    Raises:
        DatasetError: the manifest's format is neither a synthetic dataset's nor a nuScenes cache's.
    """
    manifest = Path(root) / MANIFEST
    found = json_format(manifest)
    known = sources()
    if found is not None and found not in known:
        synthetic, cache = known
        raise DatasetError(f"{manifest}: format {found!r} is neither a synthetic dataset ({synthetic!r}, "
                           f"`dynflowdrive generate`) nor a prepared nuScenes cache ({cache!r}, "
                           "`dynflowdrive prepare-nuscenes`)")
    return known.get(found) if found is not None else None


def data_source_of(config: Config, root: str | Path | None = None) -> str:
    """What a run reads: "synthetic" or "nuscenes", by the manifest of ``root`` (:func:`held_by`); without
    ``root``, or for a folder without a readable manifest (whose reader then says what is missing),
    ``config.data_source``."""
    return (held_by(root) if root is not None else None) or config.data_source


def data_location(config: Config, root: str | Path | None = None) -> Path:
    """The folder a run reads: ``root``, else the one the config names (``data.path``, ``nuscenes.cache`` or,
    without a cache, ``nuscenes.dataroot``)."""
    if root is not None:
        return Path(root)
    if config.data_source == "nuscenes":
        return Path(config.nuscenes.cache or config.nuscenes.dataroot)
    return Path(config.data.path)


def open_split(config: Config, split: str, root: str | Path | None = None) -> Dataset:
    """The split a run reads.

    Args:
        config: the resolved config; its ``data`` section composes the samples, and without ``root`` its
            ``data_source`` picks the source.
        split: "train", "val" or "test" (nuScenes: its own split names too).
        root: a data folder, read by what its manifest says it holds (:func:`data_source_of`); None reads the
            folder the config names (:func:`data_location`).
    Returns:
        A map-style Dataset of :class:`~dynflowdrive.data.sample.Sample`.
    """
    if data_source_of(config, root) == "nuscenes":
        from dynflowdrive.data.nuscenes.cache import NuScenesCacheDataset, make_nuscenes_dataset

        if root is None:
            return make_nuscenes_dataset(config.nuscenes, config.data, split)
        return NuScenesCacheDataset(root, split, config.data)
    from dynflowdrive.data.synthetic.dataset import SyntheticDataset

    return SyntheticDataset(data_location(config, root), split, config.data)


def uses_vae(config: Config) -> bool:
    """Whether the run's world model reads its world features through the frozen VAE (features vae or grid)."""
    return config.world_model.kind != "none" and config.world_model.features != "scene"


def check_pretrained(config: Config, where: str, world_model: bool = True, allow_untrained: bool = False) -> None:
    """Refuse, on real data, a backbone or a frozen VAE of random weights unless ``allow_untrained`` is set.

    Args:
        config: the run's config.
        where: what reads the data (named in the message), e.g. "nuScenes (data/nuscenes_cache)".
        world_model: also check the VAE (where the world model is built: training).
        allow_untrained: allowed besides the config's own ``allow_untrained`` (e.g. by the evaluate command).
    Raises:
        ConfigError: one line naming the field, what to give instead and the switch.
    """
    if config.allow_untrained or allow_untrained:
        return
    switch = "or allow_untrained=true to start from random weights on purpose"
    if config.model.backbone_weights == "none":
        raise ConfigError(f"model.backbone_weights is 'none': on {where} the {config.model.backbone} backbone would "
                          "train from random weights; name a local ImageNet state dict (.pth / .safetensors), "
                          f"{switch}")
    if world_model and uses_vae(config) and not config.world_model.vae_path:
        raise ConfigError(f"world_model.vae_path is '': on {where} the world features would read a VAE of random "
                          f"weights; name a local save_pretrained AutoencoderKL (e.g. an SD VAE), {switch}")
