"""What the benchmarks share: the machine line, a batch (fake or stored), the variants' modules, timing.

Run the benchmarks from the repository root with ``PYTHONPATH=.`` (they read ``tests/fakes.py``); a variant is
an experiment config of the package (``vanilla``, ``dfd_recommended``, ``dynflowdrive`` ...); this folder is on
``sys.path`` when a benchmark runs as ``python bench/NAME.py``.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable

import torch
from tests.fakes import CueDataset

from dynflowdrive.compose import compose_config
from dynflowdrive.config import DataConfig
from dynflowdrive.data.sample import Batch, collate
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.train.module import PlannerModule

# latents cached in memory per sample token (the VAE is frozen): the first step encodes, later steps read them,
# as a run with world_model.cache_latents reads the file its world model's prepare filled
CACHED = ["world_model.cache_latents=true", "world_model.latent_cache_dir="]
UNTRAINED_VAE = ["world_model.vae_path="]  # the small VAE built from the seed: the compute of a pretrained one


def machine(device: torch.device) -> str:
    """One line naming the machine, torch, the threads and the device."""
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    return (f"machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
            f"{torch.get_num_threads()} threads, device {name}, {time.strftime('%Y-%m-%d %H:%M')}")


def synchronizer(device: torch.device) -> Callable[[], None]:
    """``torch.cuda.synchronize`` on a GPU (so that a clock reading means the work is done), else a no-op."""
    return torch.cuda.synchronize if device.type == "cuda" else (lambda: None)


def make_batch(size: int, data: str = "", views: int = 6, height: int = 64, width: int = 112,
               data_config: DataConfig | None = None) -> Batch:
    """``size`` samples collated: the first ones of a stored world's train split, or fakes (tests/fakes.py).

    Every sample carries a ``token``, so that cached latents apply to fakes too.
    """
    if data:
        dataset = SyntheticDataset(data, "train", data_config)
        return collate([dataset[i % len(dataset)] for i in range(size)])
    fakes = CueDataset(size, seed=0, views=views, height=height, width=width)
    batch = collate([fakes[i] for i in range(size)])
    for i, meta in enumerate(batch.meta):
        meta["token"] = f"fake-{i}"
    return batch


def build_module(variant: str, overrides: list[str], device: torch.device, seed: int = 0) -> PlannerModule:
    """The training module of ``experiment=VARIANT`` (without the ego status, as the recorded figures were made)
    with the overrides, in train mode on ``device``.

    ``variant`` may carry overrides of its own after ``+`` signs: ``dynflowdrive+world_model.features=grid``.
    """
    torch.manual_seed(seed)
    name, *own = variant.split("+")
    config = compose_config([f"experiment={name}", "setting=plain", *UNTRAINED_VAE, *overrides, *own])
    return PlannerModule(config).train().to(device)


def fill_trunk(module: PlannerModule, batch: Batch) -> None:
    """With ``model.trunk``, put the frozen trunk's features of ``batch`` in the scene encoder's cache, as a training
    run's start does for its whole split (model/trunk_store.py); samples without a token get one."""
    if not module.config.model.trunk:
        return
    from dynflowdrive.model.trunk_store import batch_features

    for i, meta in enumerate(batch.meta):
        meta.setdefault("token", f"bench-{i}")
    module.planner.encoder.feature_cache.update(batch_features(module.planner.encoder, batch))


def fill_counterfactuals(module: PlannerModule, batch: Batch) -> None:
    """With ``world_model.counterfactuals``, give every sample of ``batch`` stand-in counterfactual futures (its
    next frame's latents once per alternative, the family's trajectories from its speed): the compute of the
    rendered ones, which only a stored world's training run prepares (model/latent_store.py)."""
    import numpy as np

    from dynflowdrive.data.synthetic.counterfactual import alternatives
    from dynflowdrive.model.world_features import COUNTERFACTUAL_SUFFIX, encode_views

    count, features = module.config.world_model.counterfactuals, module.world_features
    if not count or features is None:
        return
    latents = encode_views(features.vae, batch.next_images.cpu(), features.config.latent_pool)  # (B, V, C, h, w)
    for i, meta in enumerate(batch.meta):
        speed = float(batch.ego_status[i, 0])
        paths = alternatives(speed, count, module.config.data.num_future, np.random.default_rng(i))
        features.counterfactual_trajectories[meta["token"]] = torch.from_numpy(paths)
        features.cache[meta["token"] + COUNTERFACTUAL_SUFFIX] = latents[i, None].expand(count, -1, -1, -1, -1).half()


def fill_warped_starts(module: PlannerModule, batch: Batch) -> None:
    """With ``warp_source: pixels`` and ``loss_modes: gt``, store every sample's teacher-forced starts (its cameras
    warped to the GT's and the alternatives' poses, encoded), as a stored world's training run does before its
    steps (model/latent_store.py), so that a step encodes only the planner's modes."""
    from dynflowdrive.model.latent_store import teacher_poses, warp_and_encode
    from dynflowdrive.model.world_features import WARPED_SUFFIX

    world, features = module.config.world_model, module.world_features
    if not (world.ego_warp and world.warp_source == "pixels" and world.loss_modes == "gt"):
        return
    delta = module.config.data.delta
    poses = torch.stack([teacher_poses(features, meta["token"], batch.gt_trajectory[i], world.counterfactuals, delta)
                         for i, meta in enumerate(batch.meta)])  # (B, M, 3)
    latents = warp_and_encode(features, module.world_model.warp, batch.images.cpu(), poses)
    for i, meta in enumerate(batch.meta):
        features.cache[meta["token"] + WARPED_SUFFIX] = latents[i]
        features.warped_poses[meta["token"]] = poses[i]
