"""VAE encoding of camera images (what the latent cache costs once per dataset): row-major against channels_last.

The VAE is the main job's (``vae.block_out_channels=[16,32]``, ``vae.norm_num_groups=16``) or the suite's default
(``--default-vae``), built untrained from the seed: the compute of a pretrained one. Random uint8 images of 6
cameras at 64 x 112, batches of 16 key frames as ``model/latent_store.py`` encodes them; the two layouts
alternate repetition by repetition and the figures are medians. The ratio (row-major / channels_last) is last.

Usage: ``PYTHONPATH=. python bench/bench_encode.py [--repeats 5] [--default-vae]``
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch

from common import machine
from dynflowdrive.config import VaeConfig
from dynflowdrive.model.latent_store import ENCODE_BATCH
from dynflowdrive.model.world_features import build_small_vae, encode_views

MAIN_VAE = VaeConfig(block_out_channels=(16, 32), norm_num_groups=16)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--default-vae", action="store_true", help="the suite's VAE (block_out_channels [32,64])")
    args = parser.parse_args()
    config = VaeConfig() if args.default_vae else MAIN_VAE
    row_major = build_small_vae(config, seed=0).eval()
    channels_last = copy.deepcopy(row_major).to(memory_format=torch.channels_last)
    images = torch.randint(0, 256, (16, 6, 3, 64, 112), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    layouts = {"row-major": row_major, "channels_last": channels_last}
    seconds: dict[str, list[float]] = {name: [] for name in layouts}
    for vae in layouts.values():  # warm-up
        encode_views(vae, images, pool=2)
    for _ in range(args.repeats):
        for name, vae in layouts.items():
            start = time.perf_counter()
            encode_views(vae, images, pool=2)
            seconds[name].append(time.perf_counter() - start)
    difference = (encode_views(row_major, images, 2) - encode_views(channels_last, images, 2)).abs().max()
    print(f"{machine(torch.device('cpu'))}; VAE block_out_channels {list(config.block_out_channels)}")
    frames = images.shape[0] * images.shape[1]
    for name, values in seconds.items():
        print(f"{name}: median {statistics.median(values) * 1e3 / frames:.2f} ms a camera image "
              f"over {args.repeats} batches of {frames}")
    print(f"largest latent difference {float(difference):.1e}")
    ratio = statistics.median(seconds["row-major"]) / statistics.median(seconds["channels_last"])
    print(f"ratio row-major / channels_last: {ratio:.2f}")
    chunks = {16: [], ENCODE_BATCH: []}  # key frames per encoder call, channels_last
    for _ in range(args.repeats):
        for size, values in chunks.items():
            start = time.perf_counter()
            encode_views(channels_last, images, 2, size)
            values.append(time.perf_counter() - start)
    same = torch.equal(encode_views(channels_last, images, 2, 16), encode_views(channels_last, images, 2, ENCODE_BATCH))
    ratio = statistics.median(chunks[16]) / statistics.median(chunks[ENCODE_BATCH])
    print(f"channels_last, 16 key frames a call / {ENCODE_BATCH} (latent_store.ENCODE_BATCH): {ratio:.2f}; "
          f"latents bit-identical: {same}")


if __name__ == "__main__":
    main()
