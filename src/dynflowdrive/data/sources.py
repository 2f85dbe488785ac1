"""Which dataset a config names: the one place that turns (config, split) into a torch Dataset of Samples."""

from __future__ import annotations

from pathlib import Path

from torch.utils.data import Dataset

from dynflowdrive.config import Config


def open_split(config: Config, split: str, root: str | Path | None = None) -> Dataset:
    """The split a run reads.

    Args:
        config: the resolved config; ``data_source`` picks the source.
        split: "train", "val" or "test" (nuScenes: its own split names too).
        root: the synthetic dataset folder (default ``data.path``); nuScenes reads its ``nuscenes`` section
            (the cache or the devkit tables) and ignores it.
    Returns:
        A map-style Dataset of :class:`~dynflowdrive.data.sample.Sample`.
    """
    if config.data_source == "nuscenes":
        from dynflowdrive.data.nuscenes.cache import make_nuscenes_dataset

        return make_nuscenes_dataset(config.nuscenes, config.data, split)
    from dynflowdrive.data.synthetic.dataset import SyntheticDataset

    return SyntheticDataset(config.data.path if root is None else root, split, config.data)
