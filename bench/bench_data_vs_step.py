"""Loader samples/s vs what a training step consumes (batch / step time), and their ratio.

The loader is the training loop's own (``make_loader`` over a stored world's train split, shuffled, the
config's worker count unless ``--workers``, pinned memory on a GPU); it is timed alone over ``--batches``
batches after ``--skip`` warm-up batches. Each worker opens a scene (its log, map and drivable raster, and with
``--verify size``, as training does, its checksums) the first time it draws one of its samples, so the first
epoch is slower than the later ones, which only compose samples: ``--later-epoch`` lets a whole epoch pass
before the timing. Then the training step of each variant (vanilla and DynFlowDrive with cached latents, as
bench/bench_train_step.py) is timed on the loader's first batch, the variants alternating. Training consumes
batch / step samples/s; the loader should deliver at least 10x that. The smallest ratio (the fastest step)
is printed last.

On a machine whose cores also run the training, the loader's workers and the step share them: the two
figures are measured apart, so the ratio is what the loader could deliver, not what a run gets.

Usage: PYTHONPATH=. python bench/bench_data_vs_step.py DATA [--workers N] [--batch 8] [--batches 60] [--steps 5]
       [--verify none|size|full] [--later-epoch]
       [--variants vanilla dynflowdrive] [--set KEY=VALUE ...] [--device cuda --bf16]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from bench_train_step import interleaved_steps
from common import CACHED, build_module, machine, synchronizer
from dynflowdrive.compose import compose_config
from dynflowdrive.data.loader import make_loader
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.train.schedule import adamw


def loader_rate(dataset: SyntheticDataset, batch: int, workers: int, batches: int, skip: int,
                pin_memory: bool) -> tuple[float, object]:
    """Samples/s of ``batches`` batches after ``skip`` warm-up ones, and the first batch."""
    loader = make_loader(dataset, batch, shuffle=True, workers=workers, pin_memory=pin_memory)

    def forever():  # a small world: epoch after epoch (the workers persist)
        while True:
            yield from loader

    iterator = forever()
    first = next(iterator)
    for _ in range(skip):
        next(iterator)
    start, seen = time.perf_counter(), 0
    for _ in range(batches):
        seen += len(next(iterator))
    return seen / (time.perf_counter() - start), first


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", help="a stored world (dynflowdrive generate)")
    parser.add_argument("--workers", type=int, default=None, help="DataLoader workers (default: data.workers)")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--batches", type=int, default=60)
    parser.add_argument("--skip", type=int, default=10)
    parser.add_argument("--verify", choices=["none", "size", "full"], default="size",
                        help="SyntheticDataset verify: size (training's) checksums each scene once per worker")
    parser.add_argument("--later-epoch", action="store_true",
                        help="time after one whole epoch, once the workers have opened every scene")
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--variants", nargs="+", default=["vanilla", "dfd_recommended"])
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides, every variant")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast (as the Trainer on a GPU)")
    args = parser.parse_args()
    device = torch.device(args.device)
    sync = synchronizer(device)
    config = compose_config([f"experiment={args.variants[0]}", "setting=plain", *args.set])
    workers = config.data.workers if args.workers is None else args.workers
    dataset = SyntheticDataset(args.data, "train", config.data, verify=args.verify)
    skip = args.skip + (-(-len(dataset) // args.batch) if args.later_epoch else 0)
    rate, batch = loader_rate(dataset, args.batch, workers, args.batches, skip, device.type == "cuda")
    batch = batch.to(device)
    runs = {}
    for name in args.variants:
        module = build_module(name, [*CACHED, *args.set], device)
        optimizer = adamw(module.parameters(), module.config.train.lr, module.config.train.weight_decay,
                          fused=not args.bf16)  # as training: fused at full precision only
        runs[name] = (module, optimizer, [])
    interleaved_steps([(module, optimizer, batch, times) for module, optimizer, times in runs.values()], args.warmup,
                      args.steps, args.bf16, sync)
    print(machine(device))
    print(f"{args.data}: {len(dataset)} train samples; loader: {workers} workers, batch {args.batch}, verify "
          f"{args.verify}, {args.batches} batches after {skip}{' (a later epoch)' if args.later_epoch else ''}: "
          f"{rate:.0f} samples/s")
    ratios = {}
    for name, (_, _, times) in runs.items():
        consumed = args.batch / statistics.median(times)
        ratios[name] = rate / consumed
        print(f"{name}: step {statistics.median(times) * 1000:.0f} ms (median of {args.steps}), consumes "
              f"{consumed:.1f} samples/s; loader / consumption {ratios[name]:.1f}x")
    fastest = min(ratios, key=ratios.get)
    print(f"ratio loader / training consumption ({fastest}, the hungriest): {ratios[fastest]:.1f}x")


if __name__ == "__main__":
    main()
