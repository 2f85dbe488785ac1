"""Training step time (forward + backward + AdamW step) of two variants, measured in one process.

The default sizes of configs/synthetic.yaml and a fake batch of 8 samples with 6 cameras of 64 x 112
(tests/fakes.py), on whatever device torch picks (the CPU here). The VAE-feature variants get the small
default VAE built untrained from the seed (``world_model.vae_path: ""``): the same compute as a pretrained one.
The variants alternate step by step, so drifts of the machine hit both alike.

Usage: PYTHONPATH=. python bench/bench_train_step.py [--steps 10] [--variants vanilla dynflowdrive]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch
from tests.fakes import CueDataset

from dynflowdrive.config import load_config
from dynflowdrive.data.sample import collate
from dynflowdrive.train.module import PlannerModule


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--variants", nargs="+", default=["vanilla", "dynflowdrive"])
    args = parser.parse_args()
    data = CueDataset(8, seed=0, views=6, height=64, width=112)
    batch = collate([data[i] for i in range(8)])
    runs = {}
    for name in args.variants:
        torch.manual_seed(0)
        module = PlannerModule(load_config(f"configs/{name}.yaml", ["world_model.vae_path="])).train()
        optimizer = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-4)
        runs[name] = (module, optimizer, [])
    for step in range(args.warmup + args.steps):
        for module, optimizer, times in runs.values():
            start = time.perf_counter()
            loss = module._losses(batch)[1]["loss"]
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            if step >= args.warmup:
                times.append(time.perf_counter() - start)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")
    medians = {name: statistics.median(times) for name, (_, _, times) in runs.items()}
    for name, median in medians.items():
        print(f"{name}: median {median * 1000:.0f} ms per step over {args.steps} steps")
    first, *others = args.variants
    for name in others:
        print(f"ratio {name} / {first}: {medians[name] / medians[first]:.2f}")


if __name__ == "__main__":
    main()
