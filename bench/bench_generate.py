"""Wall time of generating the default synthetic world (train + val), and its disk size.

Usage: python bench/bench_generate.py [--out DIR] [--config FILE]
Prints the figures; the last line is the wall time in seconds.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

from dynflowdrive.compose import compose_config
from dynflowdrive.data.synthetic.generate import generate_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=None, help="a YAML file over the package's world=synthetic")
    parser.add_argument("--out", default=None, help="keep the dataset here (default: a temporary folder)")
    args = parser.parse_args()
    world = compose_config(config_file=args.config).world
    tmp = None
    if args.out is None:
        tmp = tempfile.mkdtemp(prefix="dynflowdrive-bench-")
        out = Path(tmp) / "synthetic"
    else:
        out = Path(args.out)
    start = time.perf_counter()
    manifest = generate_dataset(out, world, seed=0)
    seconds = time.perf_counter() - start
    size = sum(r["bytes"] for r in manifest["files"].values())
    samples = sum(s["keyframes"] for s in manifest["splits"].values())
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, workers={world.workers}")
    for split, counts in manifest["splits"].items():
        print(f"{split}: {counts['scenes']} scenes, {counts['keyframes']} key frames")
    print(f"redrawn scenes: {manifest['redrawn_scenes']}")
    print(f"disk: {size / 2**20:.1f} MiB = {size / 2**20 / samples * 1000:.1f} MiB per 1,000 samples")
    print(f"throughput: {samples / seconds:.1f} key frames/s")
    if tmp is not None:
        shutil.rmtree(tmp)
    print(f"wall time: {seconds:.1f} s")


if __name__ == "__main__":
    main()
