"""The PDM head's fit (``model.pdm_head``, ``model.pdm_target``, ``train.pdm_epochs``, ``train.pdm_stride``;
docs/design.md 3.2), and the PDM labels of a planner's modes it is fitted on.

Like the refine head, the PDM head is frozen while the planner trains and fitted once the steps are done, on
the frozen planner: one pass over every ``train.pdm_stride``-th train key frame reads what the head reads of
each of the command's modes, and the PDM simulator scores every mode on the key frame's logged scene (the
synthetic world's logs, ``data.synthetic.logs``; a planner never sees them). The head then learns its target
for ``train.pdm_epochs`` epochs (AdamW at PDM_LR, batches of PDM_BATCH, a generator of its own seeded by
``seed``). It runs before the refine stage, which then refines the mode the head chooses. The planner's other
tensors do not change.

The labels are every mode's PDM sub-scores (``metrics.pdm.SCORE_KEYS``). Scoring is the stage's cost (about
6 modes x 0.02 s a key frame), so :func:`mode_labels` keeps them in a file (``pdm-labels``) bound to the modes it
scored: the SHA-256 of the modes' poses, the data's manifest and the scorer's settings. A later stage on the same
modes (a head refitted, world-health's gap) reads them back; other modes are scored again.

Dimensions: S scored key frames, N modes, F the head's input width, K = 7 sub-scores, Ns scene queries, D width.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save
from torch import Tensor
from torch.utils.data import Subset

from dynflowdrive.config import Config
from dynflowdrive.data.synthetic.logs import SyntheticLogs, pdm_logs
from dynflowdrive.errors import UserError
from dynflowdrive.io.files import atomic_write_bytes, sha256
from dynflowdrive.metrics import pdm
from dynflowdrive.metrics.closed_loop import extend_to_pdm_horizon
from dynflowdrive.model.planner import Planner
from dynflowdrive.model.trajectory_decoder import PDM_SUBSCORES
from dynflowdrive.train.refine_stage import fit_frozen_head, frozen_outputs

PDM_LR = 1e-3
PDM_BATCH = 64
SEED_OFFSET = 104729  # the stage's generator differs from the data order's and the refine stage's
LABELS_FORMAT = "dynflowdrive-pdm-labels"
LABELS_VERSION = 1
SUBSCORE_COLUMNS = [pdm.SCORE_KEYS.index(key) for key in PDM_SUBSCORES]  # the head's sub-scores in the labels


def read_planner_pass(planner: Planner, dataset, config: Config, progress: bool = False) -> dict[str, Tensor]:
    """What the PDM head reads on every sample of ``dataset`` and the command's modes, in order: features (S, N, F)
    (with a PDM head), scene (S, Ns, D) (when the head reads it), modes (S, N, T, 3) float64, highest (S,) the mode
    the score head rates highest, chosen (S,) the planned mode (the PDM head's choice where there is one), plans
    (S, T, 3) float64 the planned trajectories (refined with ``model.refine``), and meta, the samples' meta dicts.
    The planner runs in eval mode on its device; it is left in the mode it had."""
    columns: dict[str, list[Tensor]] = {"features": [], "scene": [], "modes": [], "highest": [], "chosen": [],
                                        "plans": []}
    metas: list[dict] = []
    reads_scene = planner.pdm_head is not None and planner.pdm_head.reads_scene
    for batch, output in frozen_outputs(planner, dataset, config.data.workers, "PDM stage: reading the planner",
                                        progress):
        metas.extend(batch.meta)
        if output.pdm_inputs is not None:
            columns["features"].append(output.pdm_inputs.float().cpu())
        if reads_scene:
            columns["scene"].append(output.scene.float().cpu())
        columns["modes"].append(output.trajectories.double().cpu())
        columns["highest"].append(output.scores.argmax(dim=1).cpu())
        columns["chosen"].append(output.best_mode.cpu())
        columns["plans"].append(output.best_trajectory.double().cpu())
    return {"meta": metas, **{key: torch.cat(values) for key, values in columns.items() if values}}


def _modes_sha256(modes: Tensor) -> str:
    """SHA-256 of the modes' poses (S, N, T, 3) as float64 bytes: the identity of what the labels score."""
    return hashlib.sha256(np.ascontiguousarray(modes.double().numpy()).tobytes()).hexdigest()


def _labels_binding(dataset, modes: Tensor, config: Config) -> dict[str, str]:
    """What a labels file is bound to: the modes, the data's manifest and the scorer's settings."""
    root = getattr(dataset.dataset if isinstance(dataset, Subset) else dataset, "root", None)
    manifest = Path(root) / "manifest.json" if root is not None else None
    return {"format": LABELS_FORMAT, "version": str(LABELS_VERSION), "modes_sha256": _modes_sha256(modes),
            "manifest_sha256": sha256(manifest) if manifest is not None and manifest.is_file() else "",
            "regulariser": config.pdm.velocity_regulariser, "pdm_version": pdm.VERSION}


def score_modes(dataset, metas: list[dict], modes: Tensor, config: Config, progress: bool = False,
                workers: int | None = None) -> Tensor:
    """(S, N, K) float64 the PDM sub-scores (``pdm.SCORE_KEYS``) of each sample's modes (S, N, T, 3), each mode
    scored as it would be as the plan (its EP against the reference alone). ``metas`` name the samples of
    ``dataset`` (a SyntheticDataset, or a Subset of one); one scene per task on ``workers`` processes (None: the
    CPUs this process may use), forked as in ``SyntheticLogs.prefetch``; the scores are those scored one by one.

    Raises:
        UserError: when ``dataset`` carries no PDM scenes (only the stored synthetic world does).
    """
    from tqdm.auto import tqdm

    base = dataset.dataset if isinstance(dataset, Subset) else dataset
    logs, note = pdm_logs(base, config.pdm.velocity_regulariser)
    if logs is None:
        raise UserError(f"scoring a planner's modes needs the PDM scenes: {note}")
    by_scene: dict[str, list[int]] = {}
    for row, meta in enumerate(metas):
        by_scene.setdefault(meta["scene"], []).append(row)
    tasks = [(str(logs.root), logs.regulariser, name, [int(metas[row]["keyframe"]) for row in rows],
              modes[rows].numpy()) for name, rows in by_scene.items()]
    workers = min(len(tasks), workers or len(os.sched_getaffinity(0)))
    bar = tqdm(total=len(metas), desc="PDM stage: scoring the modes", unit="sample", disable=not progress)
    if workers < 2:
        results = (_score_scene(*task) for task in tasks)
    else:
        context = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")
        pool = ProcessPoolExecutor(workers, mp_context=context)
        results = pool.map(_score_scene, *zip(*tasks, strict=True))
    labels = np.zeros((*modes.shape[:2], len(pdm.SCORE_KEYS)))
    try:
        for rows, scores in zip(by_scene.values(), results, strict=True):
            labels[rows] = scores
            bar.update(len(rows))
    finally:
        bar.close()
        if workers >= 2:
            pool.shutdown()
    return torch.from_numpy(labels)


def _score_scene(root: str, regulariser: str, name: str, keyframes: list[int], modes: np.ndarray) -> np.ndarray:
    """(k, N, K) the sub-scores of one scene's key frames' modes (k, N, T, 3) (a task of :func:`score_modes`)."""
    logs = SyntheticLogs(root, regulariser)
    rows = []
    for keyframe, sample_modes in zip(keyframes, modes, strict=True):
        scene, reference = logs.scene_and_reference({"scene": name, "keyframe": keyframe})
        scores = pdm.score_trajectories(scene, extend_to_pdm_horizon(sample_modes), reference, logs.regulariser)
        rows.append(np.stack([getattr(scores, key) for key in pdm.SCORE_KEYS], axis=-1))
    return np.stack(rows)


def mode_labels(dataset, metas: list[dict], modes: Tensor, config: Config, cache: Path | None = None,
                progress: bool = False) -> Tensor:
    """:func:`score_modes`, read from ``cache`` (a ``pdm-labels`` safetensors file) when it scored these very modes
    on this data with these settings, else scored and written there (atomically; a file of another kind is refused).
    """
    binding = _labels_binding(dataset, modes, config)
    if cache is not None and cache.is_file():
        from safetensors import safe_open

        from dynflowdrive.io.kinds import KINDS, file_kind

        kind = file_kind(cache)
        if kind != "pdm_labels":
            what = "a file dynflowdrive did not write" if kind is None else KINDS[kind]
            raise UserError(f"{cache}: {what}, not PDM labels; it is kept, name another path")
        with safe_open(str(cache), "pt") as handle:
            if (handle.metadata() or {}) == binding:
                return load_file(str(cache))["labels"]
    labels = score_modes(dataset, metas, modes, config, progress)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(cache, save({"labels": labels.contiguous()}, metadata=binding))
    return labels


def pdm_targets(planner: Planner, dataset, config: Config, progress: bool = False,
                cache: Path | None = None) -> dict[str, Tensor]:
    """Every ``train.pdm_stride``-th sample of ``dataset``: features (S, N, F), what the PDM head reads of each mode,
    scene (S, Ns, D) when it reads the scene queries, labels (S, N, K) each mode's PDM sub-scores and pdms (S, N)
    its PDM score in [0, 1] (NavSim v1.1, ``config.pdm.velocity_regulariser``), read from ``cache`` when it holds
    these modes' labels. The planner runs in eval mode on its device; it is left in the mode it had.

    Raises:
        UserError: when ``dataset`` carries no PDM scenes (only the stored synthetic world does).
    """
    logs, note = pdm_logs(dataset, config.pdm.velocity_regulariser)
    if logs is None:  # before the planner's pass
        raise UserError(f"model.pdm_head is fitted on the PDM scores of the train split's modes: {note}")
    subset = Subset(dataset, range(0, len(dataset), config.train.pdm_stride))
    data = read_planner_pass(planner, subset, config, progress)
    labels = mode_labels(subset, data["meta"], data["modes"], config, cache, progress).float()
    data.update(labels=labels, pdms=labels[..., pdm.SCORE_KEYS.index("pdms")])
    return data


def head_loss(target: str, logits: Tensor, labels: Tensor) -> Tensor:
    """The PDM head's loss for ``model.pdm_target`` from its logits ((B, N) or (B, N, 5)) and the labels (B, N, K).

    pdms: binary cross-entropy against each mode's PDMS; best: cross-entropy toward the modes of the largest PDMS
    (ties share the target); subscores: the mean binary cross-entropy of NC, DAC, TTC, EP and C.
    """
    scores = labels[..., pdm.SCORE_KEYS.index("pdms")]
    if target == "pdms":
        return torch.nn.functional.binary_cross_entropy_with_logits(logits, scores)
    if target == "best":
        best = (scores >= scores.amax(dim=1, keepdim=True) - 1e-6).float()
        return torch.nn.functional.cross_entropy(logits, best / best.sum(dim=1, keepdim=True))
    return torch.nn.functional.binary_cross_entropy_with_logits(logits, labels[..., SUBSCORE_COLUMNS])


def fit_pdm_head(planner: Planner, dataset, config: Config, progress: bool = False,
                 cache: Path | None = None) -> list[float]:
    """Fit ``planner.pdm_head`` for ``config.train.pdm_epochs`` epochs on ``dataset`` (the train split), toward
    ``model.pdm_target``; the labels are read from or written to ``cache`` (:func:`mode_labels`).

    Returns:
        The mean loss (:func:`head_loss`) over each epoch's batches.
    Raises:
        ValueError: when the planner has no PDM head (``model.pdm_head`` is false).
    """
    head = planner.pdm_head
    if head is None:
        raise ValueError("the planner has no PDM head: model.pdm_head is false")
    data = pdm_targets(planner, dataset, config, progress, cache)
    return fit_head_on(head, data, config, progress)


def fit_head_on(head, data: dict[str, Tensor], config: Config, progress: bool = False) -> list[float]:
    """Fit ``head`` on :func:`pdm_targets`' output (its target is the head's own); the planner is not read."""
    device = next(head.parameters()).device
    scene = data.get("scene")

    def batch_loss(index: Tensor) -> Tensor:
        features, labels = data["features"][index].to(device), data["labels"][index].to(device)
        memory = None if scene is None else scene[index].to(device)
        return head_loss(head.target, head.logits(features, memory), labels)

    return fit_frozen_head(head, len(data["labels"]), batch_loss, config.train.pdm_epochs, PDM_LR, PDM_BATCH,
                           config.seed + SEED_OFFSET, config.train.weight_decay, "PDM stage: fitting", progress)


def mode_choice(planner: Planner, dataset, config: Config, progress: bool = False,
                cache: Path | None = None) -> dict[str, float]:
    """How the planner's choice among its modes scores on ``dataset`` (every sample), PDMS in points (0-100):
    ``plan`` (the planned trajectory), ``chosen_mode`` (the planned mode unrefined), ``highest_mode`` (the score
    head's), ``best_mode`` (the best of the modes by PDMS, an oracle), ``mode_mean``, and ``gap`` = best_mode - plan.

    Raises:
        UserError: when ``dataset`` carries no PDM scenes.
    """
    data = read_planner_pass(planner, dataset, config, progress)
    column = pdm.SCORE_KEYS.index("pdms")
    labels = mode_labels(dataset, data["meta"], data["modes"], config, cache, progress)[..., column]
    plans = score_modes(dataset, data["meta"], data["plans"][:, None], config)[:, 0, column]
    rows = torch.arange(len(labels))
    points = {"plan": plans.mean(), "chosen_mode": labels[rows, data["chosen"]].mean(),
              "highest_mode": labels[rows, data["highest"]].mean(), "best_mode": labels.amax(dim=1).mean(),
              "mode_mean": labels.mean()}
    result = {key: round(100 * float(value), 2) for key, value in points.items()}
    result["gap"] = round(result["best_mode"] - result["plan"], 2)
    result["samples"] = len(labels)
    return result
