"""Which samples each process reads, in which order: a pure function of (seed, epoch, rank, world size).

Training and resume need three things that torch's RandomSampler + DistributedSampler do not give together:

- the order of epoch e depends only on (seed, e), not on how many epochs a generator has already drawn, so a
  resumed run sees the same order as an uninterrupted one;
- the position inside an epoch can be restored: :meth:`EpochSampler.resume_at` skips the samples that the
  global batches before the crash consumed;
- with W processes, the W per-process batches of one step together hold exactly the global batch that one
  process would have drawn: process r takes positions r, r + W, r + 2W, ... of the epoch's order, so with
  per-process batch b the k-th batches of all processes cover positions [k b W, (k + 1) b W).

Training pads the order by repeating its first samples up to a multiple of W (every process must take the
same number of steps); evaluation never pads (``pad=False``), so no sample is counted twice.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch.distributed as dist
from torch.utils.data import Sampler


def process_rank_and_count() -> tuple[int, int]:
    """(rank, world size) of this process: (0, 1) unless a torch.distributed process group is running."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


class EpochSampler(Sampler[int]):
    """Dataset indices of one epoch for one process.

    Args:
        size: samples in the dataset.
        shuffle: a seeded permutation per epoch, or the dataset order.
        seed: the run's seed.
        pad: repeat the first samples so that every process gets the same count (training).
        rank: this process; None asks torch.distributed when the epoch starts (Lightning starts the process
            group only inside ``fit``).
        world_size: the number of processes; None as for ``rank``.
    """

    def __init__(self, size: int, shuffle: bool, seed: int = 0, pad: bool = True, rank: int | None = None,
                 world_size: int | None = None) -> None:
        if size < 0:
            raise ValueError(f"size must be >= 0, got {size}")
        self.size, self.shuffle, self.seed, self.pad = size, shuffle, seed, pad
        self.rank, self.world_size = rank, world_size
        self.epoch = 0
        self._resume: tuple[int, int] | None = None  # (epoch, positions of the epoch's order already consumed)

    def _shard(self) -> tuple[int, int]:
        rank, world = process_rank_and_count()
        return (rank if self.rank is None else self.rank), (world if self.world_size is None else self.world_size)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch (Lightning calls this at every epoch start)."""
        self.epoch = epoch

    def resume_at(self, epoch: int, consumed: int) -> None:
        """Start epoch ``epoch`` after its first ``consumed`` positions (a multiple of the world size)."""
        self.epoch = epoch
        self._resume = (epoch, consumed)

    def order(self) -> np.ndarray:
        """(P,) the epoch's global order: P = size, padded up to a multiple of the world size with ``pad``."""
        if self.shuffle:
            order = np.random.default_rng([self.seed % 2**63, self.epoch]).permutation(self.size)
        else:
            order = np.arange(self.size)
        _, world = self._shard()
        if self.pad and self.size and self.size % world:
            order = np.concatenate([order, order[: world - self.size % world]])
        return order

    def _start(self, world: int) -> int:
        if self._resume is None or self._resume[0] != self.epoch:
            return 0
        consumed = self._resume[1]
        if consumed % world:
            raise ValueError(f"cannot resume after {consumed} samples with {world} processes: the global batch "
                             "must be a multiple of the process count")
        return consumed

    def __iter__(self) -> Iterator[int]:
        rank, world = self._shard()
        order = self.order()
        return iter(order[self._start(world) + rank::world].tolist())

    def __len__(self) -> int:
        """Samples of a whole epoch for this process (also while resuming: Lightning counts the epoch's
        batches from it and continues its own counter from the restored batch index)."""
        rank, world = self._shard()
        total = len(self.order())
        return len(range(rank, total, world))


def sharded_batches(size: int, batch_size: int, rank: int, world_size: int) -> list[list[int]]:
    """The batches of a sequential pass that process ``rank`` evaluates: batch k goes to process k mod W.

    Each batch holds exactly the indices it holds in a single-process pass with the same batch size, so the
    predictions are the same tensors and the gathered results reproduce the single-process metrics.

    Args:
        size: samples in the dataset.
        batch_size: samples per batch.
        rank: this process, 0 <= rank < world_size.
        world_size: W processes.
    Returns:
        Lists of dataset indices, in the order the process evaluates them.
    """
    if batch_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"need batch_size >= 1 and 0 <= rank < world_size, got {batch_size}, {rank}, {world_size}")
    starts = range(0, size, batch_size)
    return [list(range(s, min(s + batch_size, size))) for k, s in enumerate(starts) if k % world_size == rank]
