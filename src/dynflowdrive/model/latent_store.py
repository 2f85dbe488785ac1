"""VAE latents computed once per dataset and VAE, kept on disk and shared by every run that uses them.

The VAE is frozen, so the latents of a key frame never change: a run with ``world_model.cache_latents``
encodes each stored key frame once (not once per sample and again as some other sample's next frame), writes
them to ``world_model.latent_cache_dir`` under a name made of the VAE weights' and the dataset's digests, and
fills the world features' in-memory cache with the current frame (``token``) and the frame ``delta`` key
frames later (``token@next``) of every sample. The ablation suite's runs share one file.

With ``world_model.counterfactuals`` the futures of each key frame's alternatives are rendered and encoded once
(``token@counterfactual``); with ``warp_source: pixels`` and ``loss_modes: gt`` so are the cameras at t warped
to the pose each teacher-forced trajectory (the GT, then the alternatives) reaches at t + delta
(``token@warped``): those starts are the same at every visit of a sample, and encoding them was about half of
such a step.

Dimensions: K key frames of a scene, V views, C latent channels, h x w latent cells.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save
from tqdm import tqdm

from dynflowdrive.data.store import split_files
from dynflowdrive.io.files import atomic_write_bytes, module_digest
from dynflowdrive.model.world_features import (
    COUNTERFACTUAL_SUFFIX,
    NEXT_SUFFIX,
    WARPED_SUFFIX,
    FrozenVaeLatents,
    encode_views,
)

FORMAT = 1
# key frames (of V cameras each) per VAE call: on a 2-core CPU 2 encode about 1.7x faster than 16, to the same bits
# (bench/bench_encode.py)
ENCODE_BATCH = 2
WARP_VERSION = 1  # of what EgoMotionWarp.warp_images gives a stored frame; a change names new files


def vae_digest(features: FrozenVaeLatents) -> str:
    """sha256 over the VAE's weights (names, shapes and values): one file per distinct VAE."""
    return module_digest(features.vae)


def store_path(cache_dir: str | Path, features: FrozenVaeLatents, dataset) -> Path:
    """Where the latents of ``dataset`` (a SyntheticDataset) under this VAE and pooling live.

    The name hashes the split's image files only (their checksums in the manifest): latents depend on
    nothing else, so a dataset whose logs change (a new format version) keeps its latents.
    """
    key = hashlib.sha256(f"{vae_digest(features)}|{features.config.latent_pool}|{dataset.split}|".encode()
                         + split_files(dataset, ("/images.npy",))).hexdigest()[:20]
    return Path(cache_dir) / f"latents-{dataset.split}-{key}.safetensors"


def encode_frames(features: FrozenVaeLatents, images: torch.Tensor, batch_size: int = ENCODE_BATCH) -> torch.Tensor:
    """Latents (N, V, C, h, w) float16 of frames (N, V, 3, H, W) uint8, ``batch_size`` frames at a time."""
    return encode_views(features.vae, images, features.config.latent_pool, batch_size).to(torch.float16)


def encode_dataset(features: FrozenVaeLatents, dataset, batch_size: int = ENCODE_BATCH,
                   progress: bool = True) -> dict[str, torch.Tensor]:
    """Latents (K, V, C, h, w) of every key frame of every scene of ``dataset``, by scene name."""
    out = {}
    scenes = range(len(dataset.scene_names))
    for i in tqdm(scenes, desc=f"VAE latents ({dataset.split})", unit="scene", disable=not progress):
        images = torch.from_numpy(np.array(dataset.scene(i).images))  # (K, V, 3, H, W) uint8, off the memory map
        out[dataset.scene_names[i]] = encode_frames(features, images, batch_size)
    return out


def load_or_encode(features: FrozenVaeLatents, dataset, cache_dir: str | Path,
                   progress: bool = True) -> tuple[Path, bool]:
    """The latent file of ``dataset``: read when present, else encoded and written atomically.

    Returns:
        (path, whether it was encoded now).
    """
    path = store_path(cache_dir, features, dataset)
    if path.is_file():
        return path, False
    latents = encode_dataset(features, dataset, progress=progress)
    tensors = {name.replace("/", "|"): value for name, value in latents.items()}
    metadata = {"format": str(FORMAT), "kind": "feature_cache", "split": dataset.split}
    atomic_write_bytes(path, save(tensors, metadata=metadata))
    return path, True


def fill_cache(features: FrozenVaeLatents, dataset, path: str | Path) -> int:
    """Fill ``features.cache`` with the current and next latents of every sample of ``dataset``.

    Returns:
        The number of samples filled.
    """
    delta = dataset.data.delta
    with safe_open(str(path), framework="pt") as handle:
        scenes = {name.replace("|", "/"): handle.get_tensor(name).float() for name in handle.keys()}
    filled = 0
    for scene_index, k in dataset.index:
        frames = scenes[dataset.scene_names[scene_index]]
        token = dataset.token(scene_index, k)
        features.cache[token] = frames[k]
        if k + delta < len(frames):
            features.cache[token + NEXT_SUFFIX] = frames[k + delta]
        filled += 1
    return filled


def prepare_latents(features: FrozenVaeLatents, dataset, cache_dir: str | Path, progress: bool = True) -> Path:
    """:func:`load_or_encode` then :func:`fill_cache`: what a run with ``cache_latents`` does before training."""
    path, _ = load_or_encode(features, dataset, cache_dir, progress)
    fill_cache(features, dataset, path)
    return path


COUNTERFACTUAL_SEED = 0  # the alternatives are the same for every run (and seed) on a dataset: one cache


def counterfactual_key(features: FrozenVaeLatents, dataset, count: int) -> str:
    """A digest of what the counterfactual latents of ``dataset`` (a SyntheticDataset) depend on: the VAE and its
    pooling, the split's image and log files, delta, T, the number of alternatives and the family's version."""
    from dynflowdrive.data.synthetic.counterfactual import FAMILY_VERSION

    data = dataset.data
    text = (f"{vae_digest(features)}|{features.config.latent_pool}|{dataset.split}|{data.delta}|{data.num_future}|"
            f"{count}|{FAMILY_VERSION}|{COUNTERFACTUAL_SEED}|")
    return hashlib.sha256(text.encode() + split_files(dataset, ("/images.npy", "/log.npz"))).hexdigest()[:20]


def counterfactual_folder(cache_dir: str | Path, features: FrozenVaeLatents, dataset, count: int) -> Path:
    """Where the counterfactual latents of ``dataset`` live, one file per scene, named by
    :func:`counterfactual_key`."""
    return Path(cache_dir) / f"counterfactuals-{dataset.split}-{counterfactual_key(features, dataset, count)}"


def encode_counterfactual_scene(features: FrozenVaeLatents, dataset, scene_index: int, count: int,
                                batch_size: int = ENCODE_BATCH) -> dict[str, torch.Tensor]:
    """Render and encode one scene's counterfactual futures (``data/synthetic/counterfactual.py``).

    Returns:
        ``latents`` (K, A, V, C, h, w) float16, ``trajectories`` (K, A, T, 3) and ``valid`` (K,) uint8.
    """
    from dynflowdrive.data.synthetic.counterfactual import render_counterfactuals
    from dynflowdrive.data.synthetic.generate import SPLITS

    name = dataset.scene_names[scene_index]
    dataset.scene(scene_index)  # checks the scene's files against the manifest before they are read
    scene = render_counterfactuals(dataset.root / name, dataset.manifest["world"], dataset.data.delta,
                                   dataset.data.num_future, count, COUNTERFACTUAL_SEED,
                                   SPLITS.index(dataset.split), scene_index)
    images = torch.from_numpy(scene.images)  # (K, A, V, 3, H, W)
    latents = encode_frames(features, images.flatten(0, 1), batch_size).unflatten(0, images.shape[:2])
    return {"latents": latents, "trajectories": torch.from_numpy(scene.trajectories),
            "valid": torch.from_numpy(scene.valid.astype(np.uint8))}


def prepare_counterfactuals(features: FrozenVaeLatents, dataset, cache_dir: str | Path, count: int,
                            progress: bool = True) -> Path:
    """Encode the counterfactual futures of every scene of ``dataset`` (each scene once, kept in its own file,
    so an interrupted run resumes where it stopped and processes sharing the cache split the scenes:
    :func:`write_scene_files`), then fill ``features`` with those of every sample.

    Returns:
        The folder of the per-scene files.
    """
    folder = counterfactual_folder(cache_dir, features, dataset, count)
    write_scene_files(folder, dataset, lambda i: encode_counterfactual_scene(features, dataset, i, count),
                      _store_metadata(count), f"counterfactual futures ({dataset.split})", progress)
    fill_counterfactuals(features, dataset, folder)
    return folder


def scene_file(folder: str | Path, dataset, scene_index: int) -> Path:
    """The file of one scene of ``dataset`` in a per-scene store ``folder``."""
    return Path(folder) / f"{dataset.scene_names[scene_index].rsplit('/', 1)[-1]}.safetensors"


def _store_metadata(count: int) -> dict[str, str]:
    """The header metadata of a per-scene store's files."""
    return {"format": str(FORMAT), "kind": "feature_cache", "alternatives": str(count)}


def write_scene_files(folder: Path, dataset, encode: Callable[[int], dict[str, torch.Tensor]],
                      metadata: dict[str, str], desc: str, progress: bool = True, poll: float = 1.0) -> None:
    """Write the file of every scene of ``dataset`` that ``folder`` lacks: ``encode(scene_index)`` saved whole,
    with ``metadata`` in its header.

    A scene that another process is encoding (it holds the scene's lock file, ``.NAME.safetensors.lock``) is
    left to it and waited for after the rest, checked every ``poll`` seconds; it is taken over if that process
    dies. So `ablate` processes that start together on one cache split its scenes between them.
    """
    from dynflowdrive.io.outputs import lock_path, try_lock

    folder.mkdir(parents=True, exist_ok=True)
    waiting = list(range(len(dataset.scene_names)))
    with tqdm(total=len(waiting), desc=desc, unit="scene", disable=not progress) as bar:
        while waiting:
            busy = []
            for i in waiting:
                path = scene_file(folder, dataset, i)
                if not path.is_file():
                    with try_lock(lock_path(path)) as owner:
                        if owner is not None:
                            busy.append(i)
                            continue
                        if not path.is_file():  # not written by the lock's holder just before
                            atomic_write_bytes(path, save(encode(i), metadata=metadata))
                bar.update()
            if busy:
                time.sleep(poll)
            waiting = busy


def fill_counterfactuals(features: FrozenVaeLatents, dataset, folder: str | Path) -> int:
    """Give ``features`` the alternatives (``counterfactual_trajectories``) and their latents (the cache, under
    the token plus COUNTERFACTUAL_SUFFIX) of every sample of ``dataset`` that has a frame at t + delta.

    Returns:
        The number of samples filled.
    """
    by_scene: dict[int, dict[str, torch.Tensor]] = {}
    filled = 0
    for scene_index, k in dataset.index:
        if scene_index not in by_scene:
            by_scene.clear()  # the index is scene-major: one scene in memory at a time
            with safe_open(str(scene_file(folder, dataset, scene_index)), framework="pt") as handle:
                by_scene[scene_index] = {key: handle.get_tensor(key) for key in handle.keys()}
        scene = by_scene[scene_index]
        if not bool(scene["valid"][k]):
            continue
        token = dataset.token(scene_index, k)
        features.cache[token + COUNTERFACTUAL_SUFFIX] = scene["latents"][k]  # (A, V, C, h, w) float16
        features.counterfactual_trajectories[token] = scene["trajectories"][k]  # (A, T, 3)
        filled += 1
    return filled


def warped_folder(cache_dir: str | Path, features: FrozenVaeLatents, dataset, count: int, subpoints: int) -> Path:
    """Where the warped cameras of ``dataset``'s teacher-forced trajectories live, one file per scene.

    The name hashes what they depend on: everything the counterfactual alternatives depend on
    (:func:`counterfactual_key`), the warp's sub-points and WARP_VERSION.
    """
    alternatives = counterfactual_key(features, dataset, count)
    key = hashlib.sha256(f"{alternatives}|{subpoints}|{WARP_VERSION}|".encode()).hexdigest()[:20]
    return Path(cache_dir) / f"warped-{dataset.split}-{key}"


def teacher_poses(features: FrozenVaeLatents, token: str, gt_trajectory: torch.Tensor, count: int,
                  delta: int) -> torch.Tensor:
    """(1 + A, 3) the poses at t + delta of a sample's teacher-forced trajectories, as training forms them
    (``world_inputs``, model/world_interface.py): the GT, then its A alternatives, zeros where it has none
    (A = 0 without counterfactuals)."""
    gt = gt_trajectory.float()[None]  # (1, T, 3)
    if count:
        default = torch.zeros(count, *gt.shape[1:], dtype=gt.dtype)
        gt = torch.cat([gt, features.counterfactual_trajectories.get(token, default).to(gt.dtype)])
    return gt[:, delta - 1]


def encode_warped_scene(features: FrozenVaeLatents, warp, dataset, scene_index: int, count: int,
                        batch_size: int = 16) -> dict[str, torch.Tensor]:
    """Warp one scene's cameras at each key frame to its teacher-forced poses and encode them.

    Args:
        features: grid world features, with the counterfactual alternatives filled when ``count``.
        warp: the flow's EgoMotionWarp (the flat world).
        dataset: a SyntheticDataset.
        scene_index: which scene.
        count: A, the alternatives per key frame (0: the GT only).
        batch_size: frames per VAE call (those of training's own call, so that the latents are the same).
    Returns:
        ``frames`` (K,) the key frames, ``poses`` (K, 1 + A, 3) and ``latents`` (K, 1 + A, V, C, h, w) float32.
    """
    delta = dataset.data.delta
    frames = [k for scene, k in dataset.index if scene == scene_index]
    poses, images = [], []
    for k in frames:
        sample = dataset.compose(scene_index, k)
        poses.append(teacher_poses(features, dataset.token(scene_index, k),
                                   torch.as_tensor(sample.gt_trajectory), count, delta))
        images.append(torch.from_numpy(np.array(sample.images)))  # off the memory map
    poses_ = torch.stack(poses)  # (K, M, 3)
    return {"frames": torch.tensor(frames, dtype=torch.int64), "poses": poses_,
            "latents": warp_and_encode(features, warp, torch.stack(images), poses_, batch_size)}


def warp_and_encode(features: FrozenVaeLatents, warp, images: torch.Tensor, poses: torch.Tensor,
                    batch_size: int = 16) -> torch.Tensor:
    """The cameras (K, V, 3, H, W) uint8 warped to each of M poses (K, M, 3) and encoded: (K, M, V, C, h, w)
    float32, what ``FlowWorldModel.start`` reads for ``warp_source: pixels``."""
    cameras = images[:, None].expand(-1, poses.shape[1], -1, -1, -1, -1).flatten(0, 1)
    with torch.no_grad():
        warped = warp.warp_images(cameras, poses.flatten(0, 1))  # (K*M, V, 3, H, W) uint8
        latents = encode_views(features.vae, warped, features.config.latent_pool, batch_size)
    return latents.unflatten(0, poses.shape[:2]).contiguous()


def prepare_warped_starts(features: FrozenVaeLatents, warp, dataset, cache_dir: str | Path, count: int,
                          progress: bool = True) -> Path:
    """Encode the warped cameras of every scene of ``dataset`` (each scene once, kept in its own file, so an
    interrupted run resumes where it stopped and processes sharing the cache split the scenes), then fill
    ``features`` with those of every sample (its ``warped_poses`` and the cache under the token plus
    WARPED_SUFFIX). With ``count``, call it after :func:`prepare_counterfactuals`: the alternatives' poses are
    among the teacher-forced ones.

    Returns:
        The folder of the per-scene files.
    """
    folder = warped_folder(cache_dir, features, dataset, count, warp.subpoints)
    write_scene_files(folder, dataset, lambda i: encode_warped_scene(features, warp, dataset, i, count),
                      _store_metadata(count), f"warped cameras ({dataset.split})", progress)
    for i in range(len(dataset.scene_names)):
        with safe_open(str(scene_file(folder, dataset, i)), framework="pt") as handle:
            scene = {key: handle.get_tensor(key) for key in handle.keys()}
        for row, k in enumerate(scene["frames"].tolist()):
            token = dataset.token(i, k)
            features.cache[token + WARPED_SUFFIX] = scene["latents"][row]
            features.warped_poses[token] = scene["poses"][row]
    return folder
