"""The DataLoader every dataset of the package is read through (seeded order, workers, collation)."""

from __future__ import annotations

import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from dynflowdrive.data.sample import collate


def make_loader(dataset: Dataset, batch_size: int, shuffle: bool, workers: int, seed: int = 0,
                drop_last: bool = False, pin_memory: bool = False, sampler: Sampler | None = None) -> DataLoader:
    """A DataLoader of collated Batches with a seeded shuffle, or the order of ``sampler`` when given
    (training passes a ``data.sampler.EpochSampler``, which also shards and resumes).

    Worker processes hand batches over through files in shared memory ("file_system" sharing): with
    a batch of some twenty tensors this is several times faster than passing a descriptor per tensor.
    """
    if workers > 0:
        torch.multiprocessing.set_sharing_strategy("file_system")
    if sampler is not None:
        shuffle = False
    return DataLoader(dataset, batch_size=batch_size, shuffle=shuffle, sampler=sampler, num_workers=workers,
                      collate_fn=collate, persistent_workers=workers > 0, drop_last=drop_last, pin_memory=pin_memory,
                      generator=torch.Generator().manual_seed(seed))
