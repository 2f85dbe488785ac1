"""World-model health: can the flow world model steer the selection at all? (``dynflowdrive world-health``)

Measured on a split with the training-time world model (``NAME.world.safetensors`` beside a checkpoint),
through the same :func:`~dynflowdrive.train.world_terms.world_terms` and ``selected_modes`` that training
uses, so the n* reported here is the n* that trained the score head. Over the samples with a frame at
t + delta:

- ``latent_change``: mean ||z_w(t+delta) - z_w(t)|| over the spread of z_w(t) (the root mean squared
  distance of a sample's z_w(t) from the mean latent token of the split, ``world_features.latent_spread``);
  near 0 the world latent ignores the frame.
- ``rollout_skill``: 1 - MSE(rollout conditioned on the GT trajectory, z_w(t+delta)) / MSE(z_w(t),
  z_w(t+delta)): skill against copying the present (1 perfect, 0 no better than copying, < 0 worse).
- ``counterfactual_ranking``: P[L_rec(GT) < L_rec(T')] over perturbations T' of the GT (``PERTURBATIONS``:
  +-2 m lateral at 3 s growing linearly in time, every position x0.5 and x1.5, and another sample's GT with
  the same command); chance is 0.5; per perturbation in ``counterfactual_by_kind``.
- ``counterfactual_margin``: per perturbation, where that ranking is won or lost (:func:`ranking_margins`).
  With d = rollout(T') - rollout(GT) and e = z_w(t+delta) - rollout(GT), the GT wins exactly when the residual
  along d, e.d/|d|, is below |d|/2. ``response`` is the median |d|/2, ``bias`` and ``noise`` the mean and std of
  e.d/|d| (all as root-mean-square per latent element), and ``unbiased_ranking`` the ranking with the bias
  subtracted: a ranking near 0.5 with a large bias is a systematic error of the rollout along the trajectory's
  effect, one with a small response a trajectory the field hardly reads.
- ``mode_spread_s`` / ``mode_spread_rec``: the mean over samples of the std across the planner's modes of
  S_n (radians) and of L_rec,n relative to its mean over the modes; ``noise_spread_s`` / ``noise_spread_rec``
  the same std over NOISE_DRAWS repeated rollouts of one mode (0 unless the rollout starts from the noisy
  anchor).
- ``safety_auroc_s`` / ``safety_auroc_rec``: over pairs of one sample's modes whose ADE differs by less than
  SIMILAR_ADE and of which exactly one is unsafe (a VAD box collision at some step, or a waypoint off the
  drivable raster), the AUROC with which S (and L_rec) rank the unsafe mode above the safe one (ties 0.5),
  with a bootstrap 95 % interval (BOOTSTRAP resamples of the pairs, seeded) and the number of pairs.
- ``nstar_changed``: the share of samples whose n* is not the L2-closest mode; on those samples the unsafe
  rates of n* and of the L2-closest mode (``nstar_unsafe``, ``closest_unsafe``).
- ``selection_sweep`` (with ``selection_sweep``): the same n* figures had the criterion weighed its world terms
  otherwise, for every pair of ``SWEEP_REC_WEIGHTS`` x ``SWEEP_STABILITY_WEIGHTS`` (lambda_rec, lambda_theta), with
  the run's L_traj metric, lambda_traj and normalisation, on the same planner modes and world terms
  (:meth:`HealthAccumulator.selection_sweep`). It is where the criterion's weights are tuned, on val: the planner's
  modes are those of the trained run, so it reads what each weighting would pick, not what a run trained with it
  would have learnt.
- ``rendered_ranking`` (with ``rendered`` alternatives, the synthetic world only): the world renders what each
  of ``rendered`` alternative trajectories of the counterfactual family (``data/synthetic/counterfactual.py``)
  would have led to at t + delta; over the GT and the alternatives, the share of ordered pairs (a, b) in which
  the rollout under a is closer to a's own future than the rollout under b is (ties 1/2;
  :func:`family_ranking`). Chance is 0.5, a world model that predicts every trajectory's consequence 1. Unlike
  ``counterfactual_ranking`` it compares each trajectory with its own future, not every trajectory with the
  logged one.
- ``rendered_response`` (with ``rendered``): how the field's effect of switching from the GT to an alternative,
  rollout(T_a) - rollout(GT), compares with the rendered effect z(t+delta | T_a) - z(t+delta | logged)
  (:func:`rendered_effects`): the median ``norm_ratio`` of the two, their mean ``cosine``, the ``slope`` of the
  field's effect on the rendered one; ``logged_ranking``, how often the GT beats the alternative on the logged
  future as the field predicts both, and ``oracle_ranking``, the same had the field predicted the rendered
  effect exactly. An oracle ranking near 1 with a low logged one is a field whose response to the trajectory
  fails, not a residual too large.
- ``perturbation_oracle`` (with ``perturbation_oracle``, the synthetic world only): the same comparison for each of
  ``counterfactual_ranking``'s perturbations, whose futures the world renders from the pose each reaches at
  t + delta: per kind, ``logged_ranking`` (``counterfactual_by_kind`` again), ``oracle_ranking`` (had the field
  predicted each perturbation's rendered effect), the field's effect's ``norm_ratio`` and ``cosine`` to the rendered
  one, and ``rendered_response``, the median |rendered effect| / 2 per latent element (``counterfactual_margin``'s
  ``response`` had the field been right). An oracle ranking below the target is a ceiling the residual sets, not the
  field's response.

Dimensions: B batch, M modes, P perturbations, T waypoints, Ns tokens, D width.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from dynflowdrive.data.sample import Batch
from dynflowdrive.errors import UserError
from dynflowdrive.losses import trajectory_distance
from dynflowdrive.metrics.open_loop import vad_collisions
from dynflowdrive.model.ego_warp import PixelSource
from dynflowdrive.model.world_features import latent_spread
from dynflowdrive.selection import reconstruction_error, trajectory_error

FORMAT = "dynflowdrive world-health v1"
LATERAL_SHIFT, SHIFT_SECONDS = 2.0, 3.0  # metres at 3 s, growing linearly in time
SPEED_FACTORS = (0.5, 1.5)
PERTURBATIONS = ("left", "right", "slower", "faster", "other")
NOISE_DRAWS = 4
SIMILAR_ADE = 0.3  # metres: mode pairs of "similar geometric error"
BOOTSTRAP = 1000
SWEEP_REC_WEIGHTS = (0.0, 0.1, 0.3, 1.0, 3.0)  # lambda_rec
SWEEP_STABILITY_WEIGHTS = (0.0, 0.03, 0.1, 0.3, 1.0, 3.0)  # lambda_theta
CONTROL_DRAWS = 20  # the selection sweep's shuffles of the world terms across a sample's modes
CONTROL_SCALES, CONTROL_STEPS = (-12.0, 8.0), 14  # log2 of its weights' scale, bisected for the same share
NSTAR_TARGET = (0.05, 0.30)  # the share of samples whose n* may leave the L2-closest mode
TARGETS = {"latent_change": 0.1, "rollout_skill": 0.2, "counterfactual_ranking": 0.8, "mode_spread_s": 1e-2,
           "safety_auroc_s": 0.6}


def perturbed_trajectories(gt: Tensor, times: Tensor, other: Tensor | None) -> Tensor:
    """(B, P, T, 3) the GT's perturbations, in PERTURBATIONS order.

    Args:
        gt: (B, T, 3) GT poses (x forward, y left, yaw).
        times: (T,) seconds of each waypoint.
        other: (B, T, 3) another sample's GT per sample, or None to repeat the GT there (and skip it).
    """
    shift = (LATERAL_SHIFT * times / SHIFT_SECONDS)[None, :].to(gt.dtype)  # (1, T)
    left, right = gt.clone(), gt.clone()
    left[..., 1] += shift
    right[..., 1] -= shift
    scaled = []
    for factor in SPEED_FACTORS:
        moved = gt.clone()
        moved[..., :2] *= factor
        scaled.append(moved)
    return torch.stack([left, right, *scaled, gt if other is None else other], dim=1)


def batch_perturbations(batch: Batch, times: Tensor) -> Tensor:
    """(B, P, T, 3) :func:`perturbed_trajectories` of a batch's GT, "other" from :func:`other_gt`."""
    return perturbed_trajectories(batch.gt_trajectory, times, other_gt(batch))


def counterfactual_errors(world_model, z_t: Tensor, z_next: Tensor, gt: Tensor, alternatives: Tensor,
                          generator: torch.Generator | None = None,
                          source: Tensor | PixelSource | None = None) -> tuple[Tensor, Tensor]:
    """L_rec of the rollout conditioned on the GT and on each alternative trajectory.

    Args:
        world_model: a ``FlowWorldModel``.
        z_t: (B, Ns, D) the world latent at t.
        z_next: (B, Ns, D) the logged future latent.
        gt: (B, T, 3) the trajectory the logged future followed.
        alternatives: (B, P, T, 3) counterfactual trajectories.
        generator: for the anchor noise (``rollout_start: anchor``).
        source: the finer grid the flow's ego-motion warp moves (``WorldTerms.source``), or None.
    Returns:
        errors: (B, 1 + P), column 0 the GT's; ``errors[:, :1] < errors[:, 1:]`` is the ranking's success.
        finals: (B, 1 + P, Ns, D) the rollouts' ends, column 0 conditioned on the GT.
    """
    conditions = torch.cat([gt[:, None], alternatives], dim=1)
    rollout = world_model.rollout(z_t, conditions, world_model.condition(z_t, conditions, source), generator)
    return reconstruction_error(rollout.final, z_next), rollout.final


def ranking_margins(finals: Tensor, z_next: Tensor) -> tuple[Tensor, Tensor]:
    """Where each perturbation's ranking is won or lost: L_rec(GT) < L_rec(T') exactly when ``along < response``.

    Args:
        finals: (B, 1 + P, Ns, D) :func:`counterfactual_errors`' rollouts, column 0 the GT's.
        z_next: (B, Ns, D) the logged future.
    Returns:
        response: (B, P) |d| / 2 with d = rollout(T') - rollout(GT), the perturbation's effect on the rollout.
        along: (B, P) e.d / |d| with e = z_next - rollout(GT), the GT rollout's residual along that effect.
        Both are divided by sqrt(Ns * D), so they read as root-mean-square per latent element.
    """
    d, e = _effects_and_residual(finals, z_next)
    norm = d.norm(dim=2).clamp_min(1e-30)
    scale = d.shape[2] ** 0.5
    return norm / 2 / scale, (e * d).sum(dim=2) / norm / scale


def _effects_and_residual(finals: Tensor, logged: Tensor) -> tuple[Tensor, Tensor]:
    """In float64: each condition's effect on the rollout against the GT's, (B, C - 1, Ns*D), and the GT rollout's
    residual to the logged future, (B, 1, Ns*D); ``finals`` (B, C, Ns, D) with the GT in column 0."""
    finals = finals.double()
    return (finals[:, 1:] - finals[:, :1]).flatten(2), (logged.double() - finals[:, 0]).flatten(1)[:, None]


def rendered_effects(predictions: Tensor, futures: Tensor) -> dict[str, Tensor]:
    """The field's effect of each alternative against its rendered effect (``rendered_response``).

    Args:
        predictions: (B, 1 + A, Ns, D) the rollout's end under the GT (column 0) and each alternative.
        futures: (B, 1 + A, Ns, D) the logged future (column 0) and each alternative's rendered one.
    Returns:
        (B, A) each: ``dot`` and ``true2`` (the effects' inner product and the rendered one's squared norm),
        ``ratio`` and ``cosine`` of the two effects, ``logged_win`` (the GT's rollout is closer to the logged
        future than the alternative's) and ``oracle_win`` (the same with the alternative's rollout moved by the
        rendered effect instead).
    """
    predicted, residual = _effects_and_residual(predictions, futures[:, 0])  # (B, A, Ns*D), (B, 1, Ns*D)
    rendered = _effects_and_residual(futures, futures[:, 0])[0]
    norm_p, norm_r = predicted.norm(dim=2), rendered.norm(dim=2).clamp_min(1e-30)
    miss = residual.pow(2).sum(dim=2)
    return {"dot": (predicted * rendered).sum(dim=2), "true2": norm_r.pow(2), "ratio": norm_p / norm_r,
            "cosine": (predicted * rendered).sum(dim=2) / (norm_p.clamp_min(1e-30) * norm_r),
            "logged_win": miss < (residual - predicted).pow(2).sum(dim=2),
            "oracle_win": miss < (residual - rendered).pow(2).sum(dim=2)}


def family_ranking(predictions: Tensor, futures: Tensor) -> Tensor:
    """Per sample, the share of ordered pairs (a, b), a != b, of its C conditions in which the prediction under a
    is closer (mean squared error) to a's own future than the prediction under b is; ties count 1/2.

    Args:
        predictions: (B, C, Ns, D) the rollout's end under each condition.
        futures: (B, C, Ns, D) each condition's own future.
    Returns:
        (B,) in [0, 1].
    """
    conditions = predictions.shape[1]
    errors = (predictions[:, :, None] - futures[:, None]).double().pow(2).mean(dim=(3, 4))  # (B, C under, C future)
    own = errors.diagonal(dim1=1, dim2=2)[:, None, :]  # (B, 1, C): the prediction under a against a's future
    better = (own < errors).double() + 0.5 * (own == errors).double()  # (B, b, a)
    pairs = ~torch.eye(conditions, dtype=torch.bool)
    return (better * pairs).sum(dim=(1, 2)) / pairs.sum()


@dataclass
class RenderedFutures:
    """The counterfactual family's alternatives of a batch and the world latent of each one's rendered future.

    Attributes:
        trajectories: (B, A, T, 3) ego frame at t.
        latents: (B, A, Ns, D) z_w of the cameras at t + delta seen from where each alternative is then.
        valid: (B,) whether the sample has a frame at t + delta.
    """

    trajectories: Tensor
    latents: Tensor
    valid: Tensor


def rendered_futures(dataset, samples: list[int], count: int, features, queries: Tensor) -> RenderedFutures:
    """Render and read the futures of ``count`` alternatives for samples ``samples`` of a SyntheticDataset.

    The alternatives are drawn as training draws its counterfactuals (``data/synthetic/counterfactual.py``, seeded per
    split, scene and key frame); z_w is read from the frozen VAE latents as the logged future's is.

    Args:
        dataset: the SyntheticDataset the batch came from.
        samples: its indices of the batch's samples.
        count: A alternatives per sample.
        features: the run's world features (``features: vae`` or ``grid``).
        queries: (B, Ns, D) the planner's scene queries at t (what ``vae`` features read the future with).
    """
    from dynflowdrive.data.synthetic.generate import SPLITS
    from dynflowdrive.model.latent_store import COUNTERFACTUAL_SEED

    steps = dataset.data.num_future
    split = SPLITS.index(dataset.split)
    return render_trajectories(dataset, samples, features, queries,
                               lambda renderer, scene, k: renderer.draw(k, count, steps, COUNTERFACTUAL_SEED, split,
                                                                        scene))


def render_trajectories(dataset, samples: list[int], features, queries: Tensor, trajectories) -> RenderedFutures:
    """The futures of given trajectories for samples ``samples`` of a SyntheticDataset, read as the logged one.

    Args:
        dataset: the SyntheticDataset the batch came from.
        samples: its indices of the batch's samples.
        features: the run's world features (``features: vae`` or ``grid``).
        queries: (B, Ns, D) the planner's scene queries at t (None for ``grid`` features, which do not read them).
        trajectories: (B, A, T, 3) ego-frame trajectories per sample, or a function (renderer, scene index, key
            frame) -> (A, T, 3) that draws them.
    """
    from dynflowdrive.data.synthetic.counterfactual import FutureRenderer

    delta = dataset.data.delta
    renderer, scene_of = None, None
    drawn, images, valid = [], [], []
    for row, i in enumerate(samples):
        scene_index, k = dataset.index[i]
        if scene_index != scene_of:  # samples are scene-major: one scene's renderer at a time
            renderer, scene_of = FutureRenderer(dataset.root / dataset.scene_names[scene_index],
                                                dataset.manifest["world"]), scene_index
        paths = (trajectories(renderer, scene_index, k) if callable(trajectories)
                 else np.asarray(trajectories[row], np.float32))
        ok = k + delta < renderer.keyframes
        drawn.append(paths)
        images.append(renderer.render(k, paths, delta) if ok else np.zeros((len(paths), *renderer.image_shape),
                                                                             np.uint8))
        valid.append(ok)
    count = len(drawn[0])
    frames = torch.from_numpy(np.stack(images))  # (B, A, V, 3, H, W)
    latents = features.latents(frames.flatten(0, 1))  # (B*A, V, C, h, w)
    repeated = None if queries is None else queries.repeat_interleave(count, dim=0)  # (B*A, Ns, D)
    read = features.read(latents, repeated).unflatten(0, (len(samples), count))  # (B, A, Ns, D)
    return RenderedFutures(torch.from_numpy(np.stack(drawn)), read, torch.tensor(valid))


def unsafe_modes(trajectories: np.ndarray, batch: Batch, cell_size: float) -> np.ndarray:
    """(B, M) whether each mode collides (VAD boxes, any step) or puts a waypoint off the drivable raster
    (:func:`unsafe_kinds`, either)."""
    collides, off_road = unsafe_kinds(trajectories, batch, cell_size)
    return collides | off_road


def unsafe_kinds(trajectories: np.ndarray, batch: Batch, cell_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Whether each mode collides (VAD boxes, any step), and whether it puts a waypoint off the drivable raster,
    (B, M) each.

    Args:
        trajectories: (B, M, T, 3) ego-frame poses.
        batch: the agents' future boxes and the drivable raster (row 0 the front, column 0 the left).
        cell_size: metres per raster cell (``data.drivable_resolution``).
    """
    count, modes, steps = trajectories.shape[:3]
    boxes = batch.agent_boxes_future.numpy()  # (B, T, A, 5)
    masks = (batch.agent_future_mask & batch.agent_mask[:, None]).numpy()  # (B, T, A)
    gt = batch.gt_trajectory[..., :2].numpy()
    hit = np.zeros((count, modes), bool)
    for m in range(modes):
        hit[:, m] = vad_collisions(trajectories[:, m, :, :2], gt, boxes, masks).any(axis=1)
    raster = batch.drivable_area.numpy()  # (B, X, Y)
    cells = raster.shape[1]
    row = np.floor(cells / 2 - trajectories[..., 0] / cell_size).astype(np.int64)  # (B, M, T)
    col = np.floor(cells / 2 - trajectories[..., 1] / cell_size).astype(np.int64)
    inside = (row >= 0) & (row < cells) & (col >= 0) & (col < raster.shape[2])
    b = np.broadcast_to(np.arange(count)[:, None, None], row.shape)
    drivable = np.zeros(row.shape, bool)
    drivable[inside] = raster[b[inside], row[inside], col[inside]]
    valid = batch.gt_trajectory_mask.numpy()[:, None, :]  # the steps the sample has
    return hit, ((~drivable) & valid).any(axis=2)


def auroc(unsafe: np.ndarray, safe: np.ndarray) -> float:
    """P[unsafe > safe] + 0.5 P[tie] over paired scores (K,) each; NaN without pairs."""
    if not len(unsafe):
        return float("nan")
    return float(np.mean((unsafe > safe) + 0.5 * (unsafe == safe)))


def bootstrap_interval(unsafe: np.ndarray, safe: np.ndarray, resamples: int = BOOTSTRAP,
                       seed: int = 0) -> tuple[float, float]:
    """The 2.5 and 97.5 percentiles of :func:`auroc` over ``resamples`` resamplings of the pairs."""
    if not len(unsafe):
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(unsafe), (resamples, len(unsafe)))
    values = ((unsafe[picks] > safe[picks]) + 0.5 * (unsafe[picks] == safe[picks])).mean(axis=1)
    return float(np.percentile(values, 2.5)), float(np.percentile(values, 97.5))


def similar_pairs(ade: np.ndarray, unsafe: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (K,) (unsafe mode, safe mode) of one sample whose ADE (M,) differs by < SIMILAR_ADE."""
    first, second = np.triu_indices(len(ade), k=1)
    keep = (np.abs(ade[first] - ade[second]) < SIMILAR_ADE) & (unsafe[first] != unsafe[second])
    first, second = first[keep], second[keep]
    swap = ~unsafe[first]
    return np.where(swap, second, first), np.where(swap, first, second)


@dataclass
class HealthAccumulator:
    """Collects the health figures batch by batch; :meth:`compute` gives the module docstring's keys."""

    cell_size: float
    moved: list[float] = field(default_factory=list)
    latents: list[np.ndarray] = field(default_factory=list)
    rollout_error: float = 0.0
    copy_error: float = 0.0
    ranking: dict[str, list[bool]] = field(default_factory=lambda: {kind: [] for kind in PERTURBATIONS})
    margins: dict[str, list[tuple[float, float]]] = field(default_factory=lambda: {k: [] for k in PERTURBATIONS})
    spread_s: list[float] = field(default_factory=list)
    spread_rec: list[float] = field(default_factory=list)
    noise_s: list[float] = field(default_factory=list)
    noise_rec: list[float] = field(default_factory=list)
    pair_s: list[tuple[float, float]] = field(default_factory=list)
    pair_rec: list[tuple[float, float]] = field(default_factory=list)
    changed: list[bool] = field(default_factory=list)
    nstar_unsafe: list[bool] = field(default_factory=list)
    closest_unsafe: list[bool] = field(default_factory=list)
    # per batch, over its scored samples: L_traj, L_rec and S per mode (B', M), unsafe (B', M), the L2-closest (B',)
    criterion_terms: list[tuple[np.ndarray, ...]] = field(default_factory=list)
    family: list[float] = field(default_factory=list)
    effects: dict[str, list[float]] = field(default_factory=dict)
    oracle: dict[str, dict[str, list[float]]] = field(default_factory=lambda: {k: {} for k in PERTURBATIONS})

    def add_oracle(self, batch: Batch, effects: dict[str, Tensor], valid: Tensor) -> None:
        """Add one batch's :func:`rendered_effects` (B, P each) of the perturbations against their rendered
        futures (``perturbation_oracle``), counted as ``counterfactual_by_kind`` counts them."""
        keep = scored_samples(batch) & valid.numpy()
        has_other = has_same_command(batch.command.numpy())
        for p, kind in enumerate(PERTURBATIONS):
            rows = keep & has_other if kind == "other" else keep
            for key, values in effects.items():
                self.oracle[kind].setdefault(key, []).extend(values[:, p].double().numpy()[rows].tolist())

    def add_family(self, batch: Batch, ranking: Tensor, valid: Tensor,
                   effects: dict[str, Tensor] | None = None) -> None:
        """Add one batch's :func:`family_ranking` (B,) and :func:`rendered_effects` (B, A each), counted where the
        sample and its renders have a future."""
        keep = scored_samples(batch) & valid.numpy()
        self.family += ranking.numpy()[keep].tolist()
        for key, values in (effects or {}).items():
            self.effects.setdefault(key, []).extend(values.double().numpy()[keep].ravel().tolist())

    def update(self, batch: Batch, trajectories: Tensor, stability: Tensor, reconstruction: Tensor,
               z_t: Tensor, z_next: Tensor, selected: Tensor, closest: Tensor, gt_final: Tensor,
               counterfactual: Tensor, noise_stability: Tensor, noise_reconstruction: Tensor,
               margins: tuple[Tensor, Tensor] | None = None, *, mode_errors: Tensor) -> None:
        """Add one batch.

        Args:
            batch: the batch.
            trajectories: (B, M, T, 3) the planner's modes.
            stability: (B, M) S_n of the planner's modes.
            reconstruction: (B, M) their L_rec,n.
            z_t: (B, Ns, D) the world latent at t.
            z_next: (B, Ns, D) at t + delta.
            selected: (B,) n*.
            closest: (B,) the L2-closest mode.
            gt_final: (B, Ns, D) the rollout conditioned on the GT trajectory.
            counterfactual: (B, 1 + P) L_rec of the GT (column 0) and of each perturbation.
            noise_stability: (R, B) S of mode 0 over R noise draws.
            noise_reconstruction: (R, B) its L_rec over the same draws.
            margins: :func:`ranking_margins` of the perturbations, (B, P) each, or None.
            mode_errors: (B, M) the criterion's L_traj of the modes, kept for :meth:`selection_sweep`.
        """
        valid = scored_samples(batch)
        if not valid.any():
            return
        keep = torch.from_numpy(valid)
        z_t, z_next = z_t[keep].double(), z_next[keep].double()
        self.moved += (z_next - z_t).flatten(1).norm(dim=1).tolist()
        self.latents.append(z_t.numpy())
        self.rollout_error += float((gt_final[keep].double() - z_next).pow(2).mean(dim=(1, 2)).sum())
        self.copy_error += float((z_t - z_next).pow(2).mean(dim=(1, 2)).sum())
        errors = counterfactual[keep].double().numpy()  # (B', 1 + P)
        has_other = has_same_command(batch.command.numpy())[valid]  # other_gt picks among the whole batch
        response, along = (None, None) if margins is None else (m[keep].double().numpy() for m in margins)
        for p, kind in enumerate(PERTURBATIONS):
            rows = np.arange(len(errors)) if kind != "other" else np.nonzero(has_other)[0]
            self.ranking[kind] += (errors[rows, 0] < errors[rows, p + 1]).tolist()
            if margins is not None:
                self.margins[kind] += list(zip(response[rows, p].tolist(), along[rows, p].tolist(), strict=True))
        s, rec = stability[keep].double().numpy(), reconstruction[keep].double().numpy()  # (B', M)
        self.spread_s += s.std(axis=1).tolist()
        self.spread_rec += (rec.std(axis=1) / np.maximum(np.abs(rec.mean(axis=1)), 1e-12)).tolist()
        noise_s, noise_rec = noise_stability[:, keep].double().numpy(), noise_reconstruction[:, keep].double().numpy()
        self.noise_s += noise_s.std(axis=0).tolist()
        self.noise_rec += (noise_rec.std(axis=0) / np.maximum(np.abs(noise_rec.mean(axis=0)), 1e-12)).tolist()
        modes = trajectories.detach().numpy()
        unsafe = unsafe_modes(modes, batch, self.cell_size)[valid]  # (B', M)
        ade = trajectory_distance(trajectories, batch.gt_trajectory, batch.gt_trajectory_mask).numpy()[valid]
        for i in range(len(ade)):
            bad, good = similar_pairs(ade[i], unsafe[i])
            self.pair_s += list(zip(s[i, bad], s[i, good], strict=True))
            self.pair_rec += list(zip(rec[i, bad], rec[i, good], strict=True))
        star, near = selected.numpy()[valid], closest.numpy()[valid]
        rows = np.arange(len(star))
        changed = star != near
        self.changed += changed.tolist()
        self.nstar_unsafe += unsafe[rows, star][changed].tolist()
        self.closest_unsafe += unsafe[rows, near][changed].tolist()
        self.criterion_terms.append((mode_errors[keep].double().numpy(), rec, s, unsafe, near))

    def selection_sweep(self, selection, rec_weights=SWEEP_REC_WEIGHTS,
                        stability_weights=SWEEP_STABILITY_WEIGHTS) -> list[dict]:
        """n* under other criterion weights, one entry per (lambda_rec, lambda_theta), on the kept terms.

        Each entry has a control: world terms that know nothing, each sample's (L_rec, S) pairs shuffled across
        its modes (CONTROL_DRAWS seeded shuffles), weighed in the entry's ratio and scaled (CONTROL_SCALES) so that
        they move n* on as many samples as the entry does. Moving away from the L2-closest mode tends to make n*
        less safe whatever moves it; the control says how much at the same share, so that a world term's own
        effect reads as the difference.

        Args:
            selection: the run's ``SelectionConfig``: its trajectory weight and normalisation are kept.
            rec_weights: the grid's lambda_rec.
            stability_weights: its lambda_theta.
        Returns:
            per pair: the weights, ``nstar_changed`` and ``changed`` (samples), ``nstar_unsafe`` and
            ``closest_unsafe`` (how many of those samples each mode is unsafe on), ``unsafe_difference`` (n*'s
            unsafe rate minus the L2-closest mode's over all samples, percentage points) with a bootstrap 95 %
            interval over samples (``unsafe_difference_ci95``), ``unsafe_per_move`` ((nstar_unsafe -
            closest_unsafe) / changed), the control's ``control_nstar_changed`` (near ``nstar_changed``) and
            ``control_unsafe_per_move`` (pooled over its shuffles), and ``meets_target``: n* moves on a share
            within NSTAR_TARGET and is unsafe on no more samples than the L2-closest mode.
        """
        if not self.criterion_terms:
            return []
        errors, rec, s, unsafe, near = (np.concatenate(parts) for parts in zip(*self.criterion_terms, strict=True))
        rng = np.random.default_rng(0)
        picks = rng.integers(0, len(near), (BOOTSTRAP, len(near)))
        order = np.argsort(rng.random((CONTROL_DRAWS, *rec.shape)), axis=2)  # (R, S, M) a shuffle per sample
        shuffled = [np.take_along_axis(term[None], order, axis=2).reshape(-1, term.shape[1]) for term in (rec, s)]
        control = (np.tile(errors, (CONTROL_DRAWS, 1)), *shuffled, np.tile(near, CONTROL_DRAWS),
                   np.tile(unsafe, (CONTROL_DRAWS, 1)))
        sweep = []
        for rec_weight in rec_weights:
            for stability_weight in stability_weights:
                weights = (selection, rec_weight, stability_weight)
                star_unsafe, near_unsafe = _moved_unsafe(_winners(*weights, errors, rec, s), near, unsafe)
                changed = ~np.isnan(star_unsafe)
                control_unsafe, control_near = _matched_control(selection, rec_weight, stability_weight,
                                                                float(changed.mean()), control)
                control_changed = ~np.isnan(control_unsafe)
                worse = np.nan_to_num(star_unsafe - near_unsafe)  # (S,) in {-1, 0, 1}; 0 where n* stays
                low, high = np.percentile(100 * worse[picks].mean(axis=1), [2.5, 97.5])
                share, moves = float(changed.mean()), int(changed.sum())
                star_count, near_count = int(star_unsafe[changed].sum()), int(near_unsafe[changed].sum())
                control_moves = int(control_changed.sum())
                control_worse = float((control_unsafe - control_near)[control_changed].sum())
                sweep.append({"rec_weight": rec_weight, "stability_weight": stability_weight, "nstar_changed": share,
                              "changed": moves, "nstar_unsafe": star_count, "closest_unsafe": near_count,
                              "unsafe_difference": float(100 * worse.mean()),
                              "unsafe_difference_ci95": [float(low), float(high)],
                              "unsafe_per_move": (star_count - near_count) / moves if moves else float("nan"),
                              "control_nstar_changed": float(control_changed.mean()),
                              "control_unsafe_per_move": control_worse / control_moves if control_moves
                              else float("nan"),
                              "meets_target": bool(NSTAR_TARGET[0] <= share <= NSTAR_TARGET[1]
                                                   and star_count <= near_count)})
        return sweep

    def compute(self) -> dict:
        """The health figures (NaN where no sample allows one) and ``samples``."""
        samples = len(self.moved)
        if not samples:
            return {"format": FORMAT, "samples": 0}
        spread = float(latent_spread(torch.from_numpy(np.concatenate(self.latents))))
        scale = float(np.prod(self.latents[0].shape[1:])) ** 0.5  # sqrt(Ns * D): per-element RMS
        by_kind = {kind: _mean(values) for kind, values in self.ranking.items()}
        pooled = [v for values in self.ranking.values() for v in values]
        result = {"format": FORMAT, "samples": samples,
                  "latent_change": float(np.mean(self.moved)) / max(spread, 1e-12),
                  "rollout_skill": 1.0 - self.rollout_error / max(self.copy_error, 1e-30),
                  "counterfactual_ranking": _mean(pooled), "counterfactual_by_kind": by_kind,
                  "counterfactual_margin": {kind: _margin(pairs) for kind, pairs in self.margins.items() if pairs},
                  "mode_spread_s": _mean(self.spread_s), "noise_spread_s": _mean(self.noise_s),
                  "mode_spread_rec": _mean(self.spread_rec), "noise_spread_rec": _mean(self.noise_rec)}
        for name, pairs in (("s", self.pair_s), ("rec", self.pair_rec)):
            bad, good = (np.array([pair[k] for pair in pairs]) for k in (0, 1))
            result[f"safety_auroc_{name}"] = auroc(bad, good)
            result[f"safety_auroc_{name}_ci95"] = list(bootstrap_interval(bad, good))
        result["safety_pairs"] = len(self.pair_s)
        result["nstar_changed"] = _mean(self.changed)
        result["nstar_unsafe"] = _mean(self.nstar_unsafe)
        result["closest_unsafe"] = _mean(self.closest_unsafe)
        if self.family:
            result["rendered_ranking"] = _mean(self.family)
        if self.effects.get("ratio"):
            effect = {key: np.array(values) for key, values in self.effects.items()}
            result["rendered_response"] = {
                "norm_ratio": float(np.median(effect["ratio"])), "cosine": float(effect["cosine"].mean()),
                "slope": float(effect["dot"].sum() / max(effect["true2"].sum(), 1e-30)),
                "logged_ranking": float(effect["logged_win"].mean()),
                "oracle_ranking": float(effect["oracle_win"].mean()), "pairs": len(effect["ratio"])}
        if any(self.oracle.values()):
            result["perturbation_oracle"] = {kind: _oracle(values, scale) for kind, values in self.oracle.items()
                                             if values.get("ratio")}
        result["targets"] = TARGETS
        return result


def _winners(selection, rec_weight: float, stability_weight: float, errors: np.ndarray, rec: np.ndarray,
             s: np.ndarray) -> np.ndarray:
    """(S,) n* under these criterion weights, from the terms (S, M) of S samples (the run's L_traj metric, lambda_traj
    and normalisation from ``selection``)."""
    from dynflowdrive.selection import selection_criterion, winner_mode

    return winner_mode(selection_criterion(
        "l2_rec_stability", *(torch.from_numpy(a) for a in (errors, rec, s)), traj_weight=selection.traj_weight,
        rec_weight=rec_weight, stability_weight=stability_weight, normalise=selection.normalise)).numpy()


def _matched_control(selection, rec_weight: float, stability_weight: float, share: float,
                     control: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_moved_unsafe` of the shuffled world terms ``control`` (errors, rec, s, near, unsafe), the weights
    scaled so that n* moves on the share nearest ``share``: a bisection of log2 of the scale over CONTROL_SCALES
    (the share grows with the scale), keeping the nearest seen. NaN (nothing moves) when ``share`` is 0."""
    if share == 0.0:
        nothing = np.full(len(control[3]), np.nan)
        return nothing, nothing
    low, high = CONTROL_SCALES
    best = None
    for _ in range(CONTROL_STEPS):
        scale = 2.0 ** ((low + high) / 2)
        moved = _moved_unsafe(_winners(selection, scale * rec_weight, scale * stability_weight, *control[:3]),
                              *control[3:])
        reached = float((~np.isnan(moved[0])).mean())
        if best is None or abs(reached - share) < best[0]:
            best = (abs(reached - share), moved)
        low, high = ((low + high) / 2, high) if reached < share else (low, (low + high) / 2)
    return best[1]


def _moved_unsafe(star: np.ndarray, near: np.ndarray, unsafe: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whether n* ``star`` and the L2-closest mode ``near`` (S,) are unsafe (``unsafe`` (S, M)), as 0/1 floats (S,)
    each, NaN where n* is the L2-closest mode."""
    rows = np.arange(len(near))
    moved = star != near
    return (np.where(moved, unsafe[rows, star], np.nan), np.where(moved, unsafe[rows, near], np.nan))


def _oracle(values: dict[str, list[float]], scale: float) -> dict:
    """One perturbation's ``perturbation_oracle`` entry from its :func:`rendered_effects` values."""
    effect = {key: np.array(items) for key, items in values.items()}
    return {"logged_ranking": float(effect["logged_win"].mean()), "oracle_ranking": float(effect["oracle_win"].mean()),
            "norm_ratio": float(np.median(effect["ratio"])), "cosine": float(effect["cosine"].mean()),
            "rendered_response": float(np.median(np.sqrt(effect["true2"]))) / 2 / scale, "pairs": len(effect["ratio"])}


def _margin(pairs: list[tuple[float, float]]) -> dict:
    """One perturbation's ``counterfactual_margin`` entry from its (response, along) pairs."""
    response, along = (np.array([pair[k] for pair in pairs]) for k in (0, 1))
    bias = float(along.mean())
    return {"response": float(np.median(response)), "bias": bias, "noise": float(along.std()),
            "unbiased_ranking": float(np.mean(along - bias < response))}


def scored_samples(batch: Batch) -> np.ndarray:
    """(B,) the samples the figures count: a frame at t + delta and a complete GT."""
    return batch.next_valid.numpy() & batch.gt_trajectory_mask.all(dim=1).numpy()


def can_render(features: str, target_queries: str) -> bool:
    """Whether rendered futures read like the logged one: ``vae`` (with the queries of t) or ``grid`` features."""
    return features != "scene" and target_queries == "current"


def _mean(values: list) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def has_same_command(commands: np.ndarray) -> np.ndarray:
    """(B,) whether another sample of the batch has the same command."""
    return (commands[:, None] == commands[None]).sum(axis=1) > 1


def other_gt(batch: Batch) -> Tensor:
    """(B, T, 3) for each sample the GT of the next sample in the batch with the same command (itself if none)."""
    commands = batch.command.tolist()
    picks = []
    for i, command in enumerate(commands):
        later = [j for j in list(range(i + 1, len(commands))) + list(range(i)) if commands[j] == command]
        picks.append(later[0] if later else i)
    return batch.gt_trajectory[picks]


def format_world_health(health: dict) -> str:
    """The health figures for a person, each with its target."""
    if not health.get("samples"):
        return "world-model health: no sample with a frame at t + delta"

    def pick(key: str, digits: str = ".3g") -> str:
        value = health[key]
        target = f" (target >= {TARGETS[key]:g})" if key in TARGETS else ""
        return f"{value:{digits}}{target}"

    low, high = health["safety_auroc_s_ci95"]
    return "\n".join([
        f"world-model health over {health['samples']} samples:",
        f"- latent change {pick('latent_change')}; rollout skill {pick('rollout_skill')}",
        f"- counterfactual ranking {pick('counterfactual_ranking')} (chance 0.5; "
        + ", ".join(f"{k} {v:.2f}" for k, v in health["counterfactual_by_kind"].items()) + ")",
        *(["- its margin per kind, response |d|/2 against the residual along d (bias ± noise): "
           + ", ".join(f"{k} {m['response']:.2g} vs {m['bias']:+.2g} ± {m['noise']:.2g}"
                       for k, m in health["counterfactual_margin"].items())]
          if health.get("counterfactual_margin") else []),
        f"- spread across modes: S {pick('mode_spread_s')} rad (noise {health['noise_spread_s']:.3g}), L_rec "
        f"{health['mode_spread_rec']:.3g} (noise {health['noise_spread_rec']:.3g})",
        f"- safety AUROC of S {pick('safety_auroc_s')} [{low:.2f}, {high:.2f}], of L_rec "
        f"{health['safety_auroc_rec']:.3g}, over {health['safety_pairs']} mode pairs within {SIMILAR_ADE} m of ADE",
        f"- n* differs from the L2-closest mode in {100 * health['nstar_changed']:.1f}% of samples "
        f"(unsafe there: n* {health['nstar_unsafe']:.2f}, L2-closest {health['closest_unsafe']:.2f})",
        *([f"- rendered ranking {health['rendered_ranking']:.3g} (chance 0.5): each trajectory's rollout against its "
           "own rendered future"] if "rendered_ranking" in health else []),
        *([f"- the field's effect of an alternative against the rendered one: norm ratio {r['norm_ratio']:.2f}, cosine "
           f"{r['cosine']:.2f}; the GT beats it on the logged future in {r['logged_ranking']:.2f} of pairs, "
           f"{r['oracle_ranking']:.2f} had the field predicted the rendered effect"
           for r in [health["rendered_response"]]] if "rendered_response" in health else []),
        *(["- each perturbation against its rendered future: ranking on the logged future / had the field predicted "
           "the rendered effect, the field's effect's norm ratio and cosine to it: "
           + ", ".join(f"{k} {o['logged_ranking']:.2f}/{o['oracle_ranking']:.2f} ({o['norm_ratio']:.2f}, "
                       f"{o['cosine']:.2f})" for k, o in health["perturbation_oracle"].items())]
          if "perturbation_oracle" in health else [])])


def format_selection_sweep(sweep: list[dict]) -> str:
    """``selection_sweep`` as a markdown table: per (lambda_rec, lambda_theta), how often n* moves, how safe it is."""
    lines = ["| λ_rec | λ_θ | n* moved (% of samples) | unsafe there: n* / L2-closest | n* − L2-closest unsafe, "
             "pp [95 % bootstrap] | per move: world terms / shuffled at the same share | within target |",
             "|---|---|---|---|---|---|---|"]
    for row in sweep:
        low, high = row["unsafe_difference_ci95"]
        lines.append(f"| {row['rec_weight']:g} | {row['stability_weight']:g} | {100 * row['nstar_changed']:.1f} "
                     f"({row['changed']}) | {row['nstar_unsafe']} / {row['closest_unsafe']} | "
                     f"{row['unsafe_difference']:+.2f} [{low:+.2f}, {high:+.2f}] | {row['unsafe_per_move']:+.2f} / "
                     f"{row['control_unsafe_per_move']:+.2f} (moved {100 * row['control_nstar_changed']:.1f} %) | "
                     f"{'yes' if row['meets_target'] else 'no'} |")
    return "\n".join(lines)


@torch.inference_mode()
def measure_batch(flow, planner, batch: Batch, accumulator: HealthAccumulator, times: Tensor,
                  output=None, rendered: RenderedFutures | None = None,
                  perturbed: RenderedFutures | None = None) -> None:
    """Run the world model of ``flow`` (``evaluation.flow_world.FlowWorld``) on one batch and add it to ``accumulator``.

    ``output`` is the planner's output of ``batch`` when the caller already has it; ``rendered`` the batch's
    rendered counterfactual futures, for ``rendered_ranking``; ``perturbed`` the rendered futures of
    :func:`batch_perturbations`, for ``perturbation_oracle``.
    """
    from dynflowdrive.train.world_terms import selected_modes, world_terms

    config = flow.config
    generator = torch.Generator().manual_seed(config.seed)
    output = planner.forward_batch(batch) if output is None else output
    terms = world_terms(flow.world_model, flow.features, config, batch, output, planner.encoder,
                        with_flow_loss=False, generator=generator)
    selected, closest = selected_modes(config, batch, output, terms)
    gt, world = batch.gt_trajectory, flow.world_model
    mode_errors = trajectory_error(output.trajectories.detach(), gt, batch.gt_trajectory_mask,
                                   config.selection.trajectory_metric)
    counterfactual, finals = counterfactual_errors(world, terms.z_t, terms.z_next, gt,
                                                   batch_perturbations(batch, times), generator, terms.source)
    if perturbed is not None:
        futures = torch.cat([terms.z_next[:, None], perturbed.latents.to(terms.z_next.dtype)], dim=1)
        accumulator.add_oracle(batch, rendered_effects(finals, futures), perturbed.valid)
    first = output.trajectories[:, :1]
    condition = world.condition(terms.z_t, first, terms.source)  # the same for every draw
    draws = [world.rollout(terms.z_t, first, condition, generator) for _ in range(NOISE_DRAWS)]
    noise_s = torch.stack([draw.stability[:, 0] for draw in draws])  # (R, B)
    noise_rec = torch.stack([reconstruction_error(draw.final, terms.z_next)[:, 0] for draw in draws])
    accumulator.update(batch, output.trajectories, terms.stability, terms.reconstruction, terms.z_t, terms.z_next,
                       selected, closest, finals[:, 0], counterfactual, noise_s, noise_rec,
                       ranking_margins(finals, terms.z_next), mode_errors=mode_errors)
    if rendered is not None:
        conditions = torch.cat([gt[:, None], rendered.trajectories.to(gt.dtype)], dim=1)  # (B, 1 + A, T, 3)
        finals = world.rollout(terms.z_t, conditions, world.condition(terms.z_t, conditions, terms.source),
                               generator).final
        futures = torch.cat([terms.z_next[:, None], rendered.latents.to(terms.z_next.dtype)], dim=1)
        accumulator.add_family(batch, family_ranking(finals, futures), rendered.valid,
                               rendered_effects(finals, futures))


def world_health_of_checkpoint(checkpoint: str | Path, data: str | Path, split: str = "val", batch_size: int = 16,
                               limit: int | None = None, progress: bool = True, rendered: int = 0,
                               perturbation_oracle: bool = False, selection_sweep: bool = False) -> dict:
    """The health figures of a run's flow world model on a split of a synthetic dataset.

    Args:
        checkpoint: the planner checkpoint; its ``NAME.world.safetensors`` holds the world model.
        data: the dataset folder.
        split: which split.
        batch_size: samples per batch.
        limit: score only the first ``limit`` samples (None: the whole split).
        progress: a tqdm bar over batches.
        rendered: alternatives per sample whose futures are rendered for ``rendered_ranking`` (0: none). Needs
            ``features: vae`` (read with the queries of t) or ``grid``.
        perturbation_oracle: also render the future of each of ``counterfactual_ranking``'s perturbations and
            report ``perturbation_oracle``; the same features as ``rendered``.
        selection_sweep: also report ``selection_sweep``, n* under the grid of criterion weights.
    Raises:
        UserError: no flow world model beside the checkpoint, an empty split, or ``rendered`` for features the
            rendered futures cannot be read with.
    """
    from tqdm import tqdm

    from dynflowdrive.data.sample import collate
    from dynflowdrive.data.sources import open_split
    from dynflowdrive.evaluation.flow_world import load_flow_world
    from dynflowdrive.train.checkpoint import checkpoint_record, load_planner
    from dynflowdrive.train.run_folder import check_inputs

    planner, config = load_planner(checkpoint)
    flow, note = load_flow_world(checkpoint, config)
    if flow is None:
        raise UserError(f"{checkpoint}: {note}")
    dataset = open_split(config, split, data)
    if len(dataset) == 0:
        raise UserError(f"{data}: split {split!r} has no samples")
    check_inputs(checkpoint_record(checkpoint).get("inputs"), dataset[0], Path(checkpoint), f"{data} ({split})")
    world = config.world_model
    if (rendered or perturbation_oracle) and not can_render(world.features, world.target_queries):
        raise UserError(f"{checkpoint}: rendered futures are read like the logged one only with world_model.features "
                        f"vae or grid and target_queries current; this run has {world.features} and "
                        f"{world.target_queries}")
    count = len(dataset) if limit is None else min(limit, len(dataset))
    times = torch.arange(1, config.data.num_future + 1, dtype=torch.float32) / config.world.keyframe_hz
    accumulator = HealthAccumulator(config.data.drivable_resolution)
    starts = range(0, count, batch_size)
    for start in tqdm(starts, desc="world-health", unit="batch", disable=not progress):
        indices = list(range(start, min(start + batch_size, count)))
        batch = collate([dataset[i] for i in indices])
        output = futures = perturbed = None
        if rendered or perturbation_oracle:
            with torch.inference_mode():
                output = planner.forward_batch(batch)
                if rendered:
                    futures = rendered_futures(dataset, indices, rendered, flow.features, output.scene)
                if perturbation_oracle:
                    perturbed = render_trajectories(dataset, indices, flow.features, output.scene,
                                                    batch_perturbations(batch, times).numpy())
        measure_batch(flow, planner, batch, accumulator, times, output, futures, perturbed)
    health = accumulator.compute()
    if selection_sweep and health["samples"]:
        health["selection_sweep"] = accumulator.selection_sweep(config.selection)
    return health


def write_world_health(health: dict, path: str | Path) -> Path:
    """Write the figures as JSON atomically."""
    from dynflowdrive.io.files import atomic_write_text

    def finite(value):  # NaN (no sample allowed the figure) is written as null
        if isinstance(value, dict):
            return {key: finite(item) for key, item in value.items()}
        if isinstance(value, list):
            return [finite(item) for item in value]
        return None if isinstance(value, float) and not np.isfinite(value) else value

    path = Path(path)
    atomic_write_text(path, json.dumps(finite(health), indent=1, allow_nan=False) + "\n")
    return path
