"""Loader throughput: samples/s of the DataLoader over a generated dataset with N workers.

Usage: python bench/bench_loader.py DATA [--workers 2] [--batch-size 8] [--batches 150]
The last line is samples/s. bench/bench_data_vs_step.py sets it against what a training step consumes.
"""

from __future__ import annotations

import argparse
import time

import torch

from dynflowdrive.data.dataset import SyntheticDataset, make_loader


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--batches", type=int, default=150)
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset = SyntheticDataset(args.data, "train")
    loader = make_loader(dataset, args.batch_size, shuffle=True, workers=args.workers)
    # the first pass opens and verifies every scene in every worker: time it separately
    start = time.perf_counter()
    seen = 0
    for batch in loader:
        seen += len(batch)
    first = time.perf_counter() - start
    print(
        f"first epoch ({len(dataset)} samples, scenes opened and checksummed): {seen / first:.0f} samples/s"
    )
    start = time.perf_counter()
    seen = 0
    for i, batch in enumerate(loader):
        seen += len(batch)
        if i + 1 >= args.batches:
            break
    seconds = time.perf_counter() - start
    print(f"workers={args.workers}, batch={args.batch_size}: {seen / seconds:.0f} samples/s")


if __name__ == "__main__":
    main()
