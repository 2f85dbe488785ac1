"""Time driving in the loop: simulated seconds per wall second, log against reactive traffic, in one run.

Usage: ``PYTHONPATH=. python bench/bench_drive.py --data DIR [--split test] [--scenes 20] [--seconds 20]
[--checkpoint CKPT]``. Drives constant velocity (no network: the loop's own cost) and, with ``--checkpoint``, a
trained planner, in log and in reactive traffic, over the same scenes, and prints per row the wall time, the
simulated seconds, their ratio, and the share of the wall time spent rendering, planning and stepping the
traffic. The last line is the ratio reactive / log wall time of each planner.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path
from unittest.mock import patch

import torch

from common import machine
from dynflowdrive.config import Config
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.evaluation import drive as loop
from dynflowdrive.evaluation.drive import DriveOptions, SceneWorld
from dynflowdrive.evaluation.evaluate import planner_function


class Clock:
    """Wall time spent in named calls."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    def wrap(self, name: str, function):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - start

        return timed


def timed_drive(dataset: SyntheticDataset, planner, config: Config, options: DriveOptions, scenes: int) -> dict:
    """Drive ``scenes`` episodes; wall time, simulated time and where the wall time went."""
    clock = Clock()
    original = (SceneWorld.from_dataset, loop.open_traffic)

    def from_dataset(data, index):
        world = original[0](data, index)
        world.render = clock.wrap("render", world.render)
        return world

    def open_traffic(data, index, world, opts):
        traffic = clock.wrap("open traffic", original[1])(data, index, world, opts)
        traffic.advance = clock.wrap("step traffic", traffic.advance)
        return traffic

    with patch.object(SceneWorld, "from_dataset", from_dataset), patch.object(loop, "open_traffic", open_traffic):
        start = time.perf_counter()
        _, _, summary = loop.drive(dataset, clock.wrap("plan", planner), config, options, scenes, progress=False)
        wall = time.perf_counter() - start
    return {"wall": wall, "simulated": summary["simulated_seconds"], "shares": {
        name: seconds / wall for name, seconds in clock.seconds.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--checkpoint", type=Path, default=None)
    args = parser.parse_args()
    print(machine(torch.device("cpu")))
    rows = [("constant_velocity", None)] + ([("model", args.checkpoint)] if args.checkpoint else [])
    ratios = []
    for planner_name, checkpoint in rows:
        planner, name, config = planner_function(planner_name, checkpoint, Config())
        dataset = SyntheticDataset(args.data, args.split, config.data)
        walls = {}
        for traffic in ("log", "reactive"):
            result = timed_drive(dataset, planner, config, DriveOptions(args.seconds, traffic), args.scenes)
            walls[traffic] = result["wall"]
            shares = ", ".join(f"{k} {v:.0%}" for k, v in sorted(result["shares"].items()))
            print(f"{planner_name:17s} {traffic:8s}: {result['wall']:6.1f} s wall, {result['simulated']:6.1f} s "
                  f"simulated, {result['simulated'] / result['wall']:5.1f} simulated s per wall s ({shares})")
        ratios.append(f"{planner_name} {walls['reactive'] / walls['log']:.2f}")
    print("reactive / log wall time: " + ", ".join(ratios))


if __name__ == "__main__":
    main()
