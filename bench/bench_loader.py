"""Loader throughput: samples/s of the DataLoader over a generated dataset with N workers.

First, what a worker pays once per scene, timed in this process (torch imported, as in a worker): opening it
(its log, its map.json, the drivable raster) and checksumming its files. Then the loader's first epoch, in
which every worker opens and checksums every scene it draws, and a later one.

Usage: python bench/bench_loader.py DATA [--workers 2] [--batch-size 8] [--batches 150] [--scenes 40]
The last line is samples/s. bench/bench_data_vs_step.py sets it against what a training step consumes.
"""

from __future__ import annotations

import argparse
import time

import torch

from dynflowdrive.data.loader import make_loader
from dynflowdrive.data.store import check_files
from dynflowdrive.data.synthetic.dataset import SCENE_FILES, SyntheticDataset


def scene_costs(data: str, scenes: int) -> tuple[float, float]:
    """Mean seconds to open a scene and to checksum its files, over the first ``scenes`` train scenes."""
    dataset = SyntheticDataset(data, "train", verify="none")
    names = dataset.scene_names[:scenes]
    start = time.perf_counter()
    for i in range(len(names)):
        dataset.scene(i)
    opened = time.perf_counter() - start
    start = time.perf_counter()
    for name in names:
        check_files(dataset.root, dataset.manifest, [f"{name}/{f}" for f in SCENE_FILES], checksums=True)
    return opened / len(names), (time.perf_counter() - start) / len(names)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--batches", type=int, default=150)
    parser.add_argument("--scenes", type=int, default=40, help="scenes opened for the per-scene cost")
    args = parser.parse_args()
    torch.set_num_threads(1)
    opened, checksummed = scene_costs(args.data, args.scenes)
    print(f"per scene, once per worker: open {opened * 1000:.1f} ms (log, map, drivable raster), "
          f"checksums {checksummed * 1000:.1f} ms")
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
