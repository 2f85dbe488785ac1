"""A frozen perception trunk (``model.trunk``): another run's backbone and projection, features computed once.

With ``model.trunk`` the planner takes the backbone and the 1x1 projection of a trained planner's checkpoint
and keeps them fixed. Their output for a sample then never changes, so a run computes it once per sample of
its train and val splits and every step reads it from the scene encoder's cache: a step trains only the
attention layers and the heads (on the CPU default the trunk is about two thirds of a step). With
``model.trunk_cache_dir`` the features of each split are written there, under a name made of the trunk's
weights' and the split's digests, and every run with that trunk and data reads the same file. The exported
planner holds the trunk and computes the features from the images, as any planner does.

Dimensions: N samples, V views, D width, h x w feature cells.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch
from safetensors import safe_open
from tqdm import tqdm

from dynflowdrive.data.store import split_files
from dynflowdrive.errors import UserError
from dynflowdrive.io.files import module_digest, write_safetensors
from dynflowdrive.model.scene_encoder import SceneEncoder

FORMAT = 1
TRUNK_PARTS = ("backbone", "projection")  # the SceneEncoder attributes a trunk is made of


def load_trunk(encoder: SceneEncoder, state: dict[str, torch.Tensor], origin: str | Path) -> None:
    """Copy the backbone and projection of a planner's state dict (read from the checkpoint ``origin``) into
    ``encoder``.

    Raises:
        UserError: its trunk does not fit the config's (another backbone, width or ``model.history``).
    """
    for part in TRUNK_PARTS:
        module = getattr(encoder, part)
        prefix = f"encoder.{part}."
        tensors = {name[len(prefix):]: value for name, value in state.items() if name.startswith(prefix)}
        expected = module.state_dict()
        if set(tensors) != set(expected) or any(tensors[k].shape != v.shape for k, v in expected.items()):
            raise UserError(f"model.trunk: {origin} holds another {part} than model.backbone / width / history "
                            f"build ({len(tensors)} tensors against {len(expected)}, or other shapes)")
        module.load_state_dict(tensors)


def trunk_digest(encoder: SceneEncoder) -> str:
    """sha256 over the trunk's weights and whether it reads the past frame too."""
    parts = "|".join(module_digest(getattr(encoder, part)) for part in TRUNK_PARTS)
    return hashlib.sha256(f"{parts}|history={encoder.history}".encode()).hexdigest()


def store_path(cache_dir: str | Path, encoder: SceneEncoder, dataset) -> Path | None:
    """Where the trunk features of ``dataset`` live, or None for a dataset without a manifest to key them by.

    The name hashes what they depend on: the trunk (with whether it reads the past frame) and the split's
    image files (their checksums in the manifest).
    """
    if getattr(dataset, "manifest", None) is None or not hasattr(dataset, "split"):
        return None
    key = hashlib.sha256(f"{trunk_digest(encoder)}|{dataset.split}|".encode()
                         + split_files(dataset, ("/images.npy",))).hexdigest()[:20]
    return Path(cache_dir) / f"trunk-{dataset.split}-{key}.safetensors"


def batch_features(encoder: SceneEncoder, batch) -> dict[str, torch.Tensor]:
    """The trunk's features (V, D, h, w) of every sample of ``batch``, by sample token."""
    if any("token" not in meta for meta in batch.meta):
        raise UserError("model.trunk: the samples carry no token to cache their features by")
    with torch.no_grad():
        features = encoder.trunk(batch.images, batch.prev_images if encoder.history else None)
    return {meta["token"]: value.contiguous() for meta, value in zip(batch.meta, features, strict=True)}


def encode_dataset(encoder: SceneEncoder, dataset, workers: int = 0, batch_size: int = 16,
                   progress: bool = True) -> dict[str, torch.Tensor]:
    """The trunk's features (V, D, h, w) float32 of every sample of ``dataset``, by sample token."""
    from dynflowdrive.data.loader import make_loader

    was_training = encoder.training
    encoder.eval()
    out: dict[str, torch.Tensor] = {}
    loader = make_loader(dataset, batch_size, shuffle=False, workers=workers)
    split = getattr(dataset, "split", "data")
    try:
        for batch in tqdm(loader, desc=f"trunk features ({split})", unit="batch", disable=not progress):
            out.update(batch_features(encoder, batch))
    finally:
        encoder.train(was_training)
    return out


def prepare_trunk_features(encoder: SceneEncoder, dataset, cache_dir: str | Path = "", workers: int = 0,
                           progress: bool = True) -> Path | None:
    """Fill ``encoder.feature_cache`` with the trunk features of every sample of ``dataset``.

    They are read from ``cache_dir`` when an earlier run wrote them there, else computed (and, with a
    ``cache_dir``, written atomically for the next run).

    Returns:
        The cache file, or None when the features stay in memory only.
    """
    path = store_path(cache_dir, encoder, dataset) if cache_dir else None
    if path is not None and path.is_file():
        with safe_open(str(path), framework="pt") as handle:
            features = {name: handle.get_tensor(name) for name in handle.keys()}
    else:
        features = encode_dataset(encoder, dataset, workers, progress=progress)
        if path is not None:
            write_safetensors(path, features, {"format": str(FORMAT), "kind": "feature_cache",
                                               "split": getattr(dataset, "split", "")})
    encoder.feature_cache.update(features)
    return path
