"""Evaluation on several processes that gives exactly the single-process metrics.

A DistributedSampler pads every shard to the same length by repeating samples, so metrics averaged over
its shards count some samples twice (and dropping the tail instead loses them); the VAD evaluation code has
this fault. Here nothing is padded or dropped: batch k of the sequential single-process pass (same batch
size) goes to process k mod W (``data.sampler.sharded_batches``), each process plans its batches, and rank 0
gathers the plans with everything the metrics read (the batches without their images), puts them back in
dataset order and scores them with :func:`dynflowdrive.evaluation.evaluate.evaluate_open_loop`. The batches and their
order are those of one process, so on the same hardware the metrics are the same numbers, bit for bit.

Launch: ``torchrun --nproc_per_node W -m dynflowdrive.cli evaluate ...`` (README, "Multi-GPU and
multi-node"); the processes meet through torchrun's environment (RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset

from dynflowdrive.data.sample import Batch, collate
from dynflowdrive.data.sampler import sharded_batches
from dynflowdrive.evaluation.evaluate import PlannerFn, evaluate_open_loop


def launched_world_size() -> int:
    """Processes of this launch (torchrun's WORLD_SIZE), 1 when started on its own."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def without_images(batch: Batch) -> Batch:
    """The batch with empty camera images and no LiDAR: what the metrics read, small enough to send."""

    def empty(images: torch.Tensor | None) -> torch.Tensor | None:  # (B, V, 3, 0, 0); clone: a view would send it all
        return None if images is None else images[..., :0, :0].clone()

    return dataclasses.replace(batch, images=empty(batch.images), next_images=empty(batch.next_images),
                               prev_images=empty(batch.prev_images), lidar_bev=None)


def evaluate_distributed(dataset: Dataset, predict: PlannerFn, batch_size: int, workers: int,
                         **options: Any) -> dict | None:
    """Plan this process's share of ``dataset`` and, on rank 0, score the whole split.

    Args:
        dataset: map-style dataset of Samples, the same on every process.
        predict: the planner function (``evaluate.PlannerFn``).
        batch_size: samples per batch, as in the single-process run the metrics must equal.
        workers: DataLoader worker processes.
        **options: passed to ``evaluate_open_loop`` on rank 0 (progress, save_predictions, closed_loop).
    Returns:
        The metrics on rank 0, None on the other processes.
    """
    created = not dist.is_initialized()
    if created:
        dist.init_process_group("gloo")  # only the results travel, on the CPU
    # object collectives need a CPU-capable group; NCCL (a training run in the same process) has none
    group = None if dist.get_backend() == "gloo" else dist.new_group(backend="gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    batches = sharded_batches(len(dataset), batch_size, rank, world)
    loader = DataLoader(dataset, batch_sampler=batches, num_workers=workers, collate_fn=collate)
    results = []
    for indices, batch in zip(batches, loader, strict=True):
        with torch.no_grad():
            plan = predict(batch).float().cpu()
        results.append((indices[0], without_images(batch), plan))
    gathered: list | None = [None] * world if rank == 0 else None
    dist.gather_object(results, gathered, dst=0, group=group)
    if created:
        dist.destroy_process_group()
    if rank != 0:
        return None
    ordered = sorted((item for part in gathered for item in part), key=lambda item: item[0])
    plans = {id(batch): plan for _, batch, plan in ordered}
    return evaluate_open_loop([batch for _, batch, _ in ordered], lambda batch: plans[id(batch)], **options)
