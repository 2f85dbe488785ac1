"""Inference samples/s of the DynFlowDrive inference model (the exported planner) vs the vanilla planner.

Both planners are built from their configs (``experiment=dfd_recommended`` through the training module, with its
VAE and flow world model, and ``experiment=vanilla``), written with ``save_checkpoint`` and read back with
``load_planner``, the path ``evaluate`` takes: the world model and the VAE stay behind in training, so the two
exported planners must have the same parameters and the same speed. Each repetition times ``--batches``
calls of ``Planner.plan`` (forward + the best mode) per planner, the planners alternating, under
``inference_mode``; the figures are medians over ``--repeats``. The ratio DynFlowDrive / vanilla (samples/s) is
printed last; 1.00 within noise is the goal.

Usage: PYTHONPATH=. python bench/bench_inference.py [--batch 1] [--batches 10] [--repeats 10] [--data DIR]
       [--set KEY=VALUE ...] [--device cuda --bf16 --channels-last]
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import tempfile
import time
from pathlib import Path

import torch

from common import build_module, machine, make_batch, synchronizer
from dynflowdrive.config import Config
from dynflowdrive.model.planner import Planner
from dynflowdrive.train.checkpoint import load_planner, save_checkpoint

VARIANTS = ("vanilla", "dfd_recommended")


def exported(variant: str, overrides: list[str], folder: Path) -> tuple[Planner, Config, int, int]:
    """The planner of ``variant`` after a checkpoint round trip, its config, its parameter count and the
    training module's."""
    module = build_module(variant, overrides, torch.device("cpu"))
    path = save_checkpoint(folder / variant, module.planner, module.config)
    planner, config = load_planner(path)
    return planner, config, sum(p.numel() for p in planner.parameters()), sum(p.numel() for p in module.parameters())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1, help="samples per call (1: frames per second)")
    parser.add_argument("--batches", type=int, default=10, help="calls per repetition and planner")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--views", type=int, default=6)
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=112)
    parser.add_argument("--data", default="", help="a stored world: its first train samples form the batch")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides, both variants")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast")
    parser.add_argument("--channels-last", action="store_true", help="the backbone in channels_last memory format")
    args = parser.parse_args()
    device = torch.device(args.device)
    sync = synchronizer(device)
    planners, counts, shapes = {}, {}, {}
    with tempfile.TemporaryDirectory() as folder:
        for name in VARIANTS:
            planner, config, count, training = exported(name, args.set, Path(folder))
            if args.channels_last:
                planner.encoder.backbone.to(memory_format=torch.channels_last)
            planners[name], counts[name] = planner.to(device), (count, training)
            shapes[name] = {key: tuple(value.shape) for key, value in planner.state_dict().items()}
    batch = make_batch(args.batch, args.data, args.views, args.height, args.width, config.data).to(device)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16) if args.bf16 else contextlib.nullcontext()
    rates: dict[str, list[float]] = {name: [] for name in VARIANTS}
    with torch.inference_mode(), autocast:
        for name in VARIANTS:  # warm-up: kernels, allocator, cuDNN autotuning
            for _ in range(3):
                planners[name].plan(batch)
        for _ in range(args.repeats):
            for name in VARIANTS:
                sync()
                start = time.perf_counter()
                for _ in range(args.batches):
                    planners[name].plan(batch)
                sync()
                rates[name].append(args.batch * args.batches / (time.perf_counter() - start))
    print(machine(device))
    print(f"batch {args.batch}, {'stored samples of ' + args.data if args.data else 'fake samples'}, "
          f"{'bf16 autocast' if args.bf16 else 'fp32'}{', channels_last' if args.channels_last else ''}, "
          f"overrides {args.set or 'none'}; {args.batches} calls x {args.repeats} repetitions")
    for name in VARIANTS:
        count, training = counts[name]
        print(f"{name}: exported planner {count / 1e6:.3f} M parameters (training module {training / 1e6:.3f} M), "
              f"median {statistics.median(rates[name]):.1f} samples/s "
              f"(min {min(rates[name]):.1f}, max {max(rates[name]):.1f})")
    same = shapes["dfd_recommended"] == shapes["vanilla"]
    print(f"the exported planners hold the same tensors (names and shapes): {'yes' if same else 'NO'}")
    paired = [d / v for d, v in zip(rates["dfd_recommended"], rates["vanilla"], strict=True)]  # drift-free pairs
    print(f"ratio dynflowdrive / vanilla inference samples/s (median of {args.repeats} paired repetitions, "
          f"range {min(paired):.2f}-{max(paired):.2f}): {statistics.median(paired):.2f}")


if __name__ == "__main__":
    main()
