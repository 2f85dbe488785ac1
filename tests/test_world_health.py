"""World-model health (evaluation/world_health.py): its pieces on hand values, and the mechanism on a toy world.

Toy world: z(t + delta) = z(t) + W vec(T) exactly, Ns = 2 tokens of width D = 8, T = 6 waypoints; W fixed at
random. A flow trained on the GT condition must rank the GT above other trajectories; one trained on the
mean over random modes (every mode regressed to the same future) cannot, whatever its capacity.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dynflowdrive.config import SelectionConfig, WorldModelConfig
from dynflowdrive.evaluation.world_health import (
    PERTURBATIONS,
    HealthAccumulator,
    auroc,
    bootstrap_interval,
    counterfactual_errors,
    family_ranking,
    perturbed_trajectories,
    similar_pairs,
    unsafe_kinds,
    unsafe_modes,
)
from dynflowdrive.model.flow_world_model import FlowWorldModel

pytestmark = pytest.mark.usefixtures("one_thread")

TOKENS, WIDTH, FUTURE = 2, 8, 6
TIMES = 0.5 * torch.arange(1, FUTURE + 1)
SMALL = WorldModelConfig(kind="flow", width=32, layers=1, heads=2, feedforward=64, trajectory_scale=10.0)


def test_perturbations_on_hand_values():
    gt = torch.stack([torch.stack([5.0 * TIMES, torch.zeros(FUTURE), torch.zeros(FUTURE)], dim=1)])  # 5 m/s ahead
    other = gt.clone()
    other[..., 1] = 1.0
    out = perturbed_trajectories(gt, TIMES, other)
    assert out.shape == (1, len(PERTURBATIONS), FUTURE, 3)
    np.testing.assert_allclose(out[0, 0, :, 1], 2.0 * TIMES / 3.0)  # left: 2 m at 3 s, linear in time
    np.testing.assert_allclose(out[0, 1, :, 1], -2.0 * TIMES / 3.0)
    np.testing.assert_allclose(out[0, 2, :, 0], 2.5 * TIMES)  # x 0.5
    np.testing.assert_allclose(out[0, 3, :, 0], 7.5 * TIMES)  # x 1.5
    torch.testing.assert_close(out[0, 4], other[0])


def test_auroc_pairs_and_interval_on_hand_values():
    assert auroc(np.array([0.3, 0.2, 0.5]), np.array([0.1, 0.2, 0.9])) == pytest.approx((1 + 0.5 + 0) / 3)
    assert np.isnan(auroc(np.zeros(0), np.zeros(0)))
    low, high = bootstrap_interval(np.full(50, 1.0), np.zeros(50))
    assert low == high == 1.0
    low, high = bootstrap_interval(np.r_[np.ones(50), np.zeros(50)], np.r_[np.zeros(50), np.ones(50)])
    assert low < 0.5 < high
    # modes 0 and 2 are within 0.3 m of ADE and differ in safety; 1 is far; 3 is as unsafe as 0
    unsafe, safe = similar_pairs(np.array([1.0, 2.0, 1.2, 1.1]), np.array([True, False, False, True]))
    assert sorted(zip(unsafe.tolist(), safe.tolist(), strict=True)) == [(0, 2), (3, 2)]


def test_the_selection_sweep_counts_where_n_star_moves_and_how_safe_it_is():
    # two modes per sample, mode 0 the L2-closest everywhere. A: a stability gap of 1 rad against 0.1 m of L2,
    # its closest mode the unsafe one. B: a reconstruction gap of 1 against 0.5 m, its other mode unsafe. C, D: no gap.
    errors = np.array([[1.0, 1.1], [1.0, 1.5], [0.5, 2.0], [0.5, 2.0]])
    rec = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    s = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    unsafe = np.array([[True, False], [False, True], [False, False], [False, False]])
    accumulator = HealthAccumulator(cell_size=0.5)
    accumulator.criterion_terms.append((errors[:2], rec[:2], s[:2], unsafe[:2], np.zeros(2, np.int64)))
    accumulator.criterion_terms.append((errors[2:], rec[2:], s[2:], unsafe[2:], np.zeros(2, np.int64)))
    sweep = accumulator.selection_sweep(SelectionConfig(), rec_weights=(0.0, 1.0), stability_weights=(0.0, 0.3))
    cells = {(row["rec_weight"], row["stability_weight"]): row for row in sweep}
    assert len(sweep) == 4 and cells[0.0, 0.0]["changed"] == 0 and not cells[0.0, 0.0]["meets_target"]
    safer = cells[0.0, 0.3]  # A moves (1.3 > 1.1) to its safe mode
    assert (safer["changed"], safer["nstar_unsafe"], safer["closest_unsafe"]) == (1, 0, 1)
    assert safer["nstar_changed"] == 0.25 and safer["unsafe_difference"] == pytest.approx(-25.0)
    assert safer["meets_target"] and safer["unsafe_per_move"] == -1.0
    # shuffled across A's two modes, its S moves n* on the draws that keep the order: always to the safe mode
    assert safer["control_unsafe_per_move"] == -1.0 and 0.0 < safer["control_nstar_changed"] < 0.25
    worse = cells[1.0, 0.0]  # B moves (2.0 > 1.5) to its unsafe mode
    assert (worse["changed"], worse["nstar_unsafe"], worse["closest_unsafe"]) == (1, 1, 0)
    assert worse["unsafe_difference"] == pytest.approx(25.0) and not worse["meets_target"]
    assert worse["unsafe_per_move"] == 1.0 and worse["control_unsafe_per_move"] == 1.0
    low, high = worse["unsafe_difference_ci95"]
    assert 0.0 <= low <= 25.0 <= high <= 100.0
    both = cells[1.0, 0.3]  # both move: 50 % of samples, beyond the target's 30 %
    assert both["changed"] == 2 and both["unsafe_difference"] == 0.0 and not both["meets_target"]
    assert HealthAccumulator(cell_size=0.5).selection_sweep(SelectionConfig()) == []


def test_unsafe_modes_tell_a_collision_from_leaving_the_road():
    from types import SimpleNamespace

    x = torch.arange(2.0, 14.0, 2.0)  # 6 waypoints, 2 m apart, at a constant y each:
    paths = torch.stack([torch.stack([x, torch.full_like(x, y), torch.zeros_like(x)], dim=1)
                         for y in (5.0, 0.0, -10.0)])  # the logged path clear of the car, into it, off the road
    gt, modes = paths[0], paths[None].numpy()
    raster = torch.ones(1, 100, 100, dtype=torch.bool)  # 0.5 m cells, +-25 m
    raster[:, :, 63:] = False  # right of y = -6.5 m is off the road
    batch = SimpleNamespace(agent_boxes_future=torch.tensor([10.0, 0.0, 4.0, 4.0, 0.0]).expand(1, 6, 1, 5),
                            agent_future_mask=torch.ones(1, 6, 1, dtype=torch.bool),
                            agent_mask=torch.ones(1, 1, dtype=torch.bool), gt_trajectory=gt[None],
                            gt_trajectory_mask=torch.ones(1, 6, dtype=torch.bool), drivable_area=raster)
    collides, off_road = unsafe_kinds(modes, batch, 0.5)
    assert collides.tolist() == [[False, True, False]] and off_road.tolist() == [[False, False, True]]
    assert unsafe_modes(modes, batch, 0.5).tolist() == [[False, True, True]]


def test_family_ranking_on_hand_values():
    futures = torch.randn(2, 3, TOKENS, WIDTH, generator=torch.Generator().manual_seed(0))
    assert family_ranking(futures, futures).tolist() == [1.0, 1.0]  # every trajectory's own consequence
    same = futures[:, :1].expand_as(futures)  # one prediction whatever the trajectory: every pair a tie
    assert family_ranking(same, futures).tolist() == [0.5, 0.5]
    swapped = futures[:, :2].flip(1)  # two conditions, each predicting the other's future
    assert family_ranking(swapped, futures[:, :2]).tolist() == [0.0, 0.0]
    # by hand: futures 0, 1, 10 (one token, one channel) and predictions 0, 5, 10 under the three conditions:
    # for future 1 the prediction under 0 (error 1) beats its own (16); every other ordered pair succeeds
    hand = family_ranking(torch.tensor([0.0, 5.0, 10.0]).reshape(1, 3, 1, 1), torch.tensor([0.0, 1.0, 10.0])
                          .reshape(1, 3, 1, 1))
    assert hand.item() == pytest.approx(5 / 6)


def _toy(count: int, generator: torch.Generator, mixing: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """z0 (B, Ns, D), GT trajectories (B, T, 3), z1 = z0 + W vec(T) (B, Ns, D)."""
    z0 = torch.randn(count, TOKENS, WIDTH, generator=generator)
    speed = 2.0 + 8.0 * torch.rand(count, 1, generator=generator)
    bend = 0.6 * (torch.rand(count, 1, generator=generator) - 0.5)
    x = speed * TIMES
    trajectories = torch.stack([x, bend * x**2 / 10.0, bend * x / 5.0], dim=-1)  # (B, T, 3)
    scaled = trajectories / torch.tensor([10.0, 10.0, 1.0])
    return z0, trajectories, z0 + (scaled.flatten(1) @ mixing).reshape(count, TOKENS, WIDTH)


def _train(condition: str, seed: int = 0, steps: int = 300) -> tuple[FlowWorldModel, torch.Tensor]:
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    mixing = torch.randn(FUTURE * 3, TOKENS * WIDTH, generator=generator)
    model = FlowWorldModel(dataclasses.replace(SMALL, alpha=0.0), WIDTH, TOKENS, FUTURE)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(steps):
        z0, gt, z1 = _toy(32, generator, mixing)
        if condition == "gt":
            modes = gt[:, None]
        else:  # six random trajectories of other samples, every one regressed to this sample's future
            modes = torch.stack([_toy(32, generator, mixing)[1] for _ in range(6)], dim=1)
        loss = model.flow_loss(z0, z1, modes, generator=generator).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return model, mixing


@pytest.mark.parametrize(("condition", "low", "high"), [("gt", 0.9, 1.0), ("mean", 0.3, 0.7)])
def test_the_counterfactual_ranking_needs_the_gt_condition(condition, low, high):
    # seeded reference (torch 2.14.1 CPU, one thread, 300 Adam steps): 0.995 for gt, 0.455 for mean
    model, mixing = _train(condition)
    generator = torch.Generator().manual_seed(99)
    z0, gt, z1 = _toy(256, generator, mixing)
    alternatives = torch.stack([_toy(256, generator, mixing)[1] for _ in range(4)], dim=1)  # other trajectories
    with torch.no_grad():
        errors, _ = counterfactual_errors(model, z0, z1, gt, alternatives)
    ranking = float((errors[:, :1] < errors[:, 1:]).float().mean())
    assert low <= ranking <= high, ranking


def test_the_ranking_margin_says_exactly_when_the_gt_wins_and_by_how_much():
    from dynflowdrive.evaluation.world_health import _margin, ranking_margins
    from dynflowdrive.selection import reconstruction_error

    generator = torch.Generator().manual_seed(3)
    gt_final = torch.randn(64, 4, 8, generator=generator)
    residual = torch.randn(64, 4, 8, generator=generator)  # e: the GT rollout misses the future by this
    effect = torch.randn(64, 2, 4, 8, generator=generator)  # d: each perturbation moves the rollout by this
    z_next = gt_final + residual
    finals = torch.cat([gt_final[:, None], gt_final[:, None] + effect], dim=1)
    response, along = ranking_margins(finals, z_next)
    d, e = effect.flatten(2).double(), residual.flatten(1).double()[:, None]
    torch.testing.assert_close(response, d.norm(dim=2) / 2 / 32 ** 0.5)
    torch.testing.assert_close(along, (e * d).sum(dim=2) / d.norm(dim=2) / 32 ** 0.5)
    errors = reconstruction_error(finals, z_next)  # (B, 1 + P)
    assert torch.equal(along < response, errors[:, :1] < errors[:, 1:])  # the GT wins exactly then
    # a residual that leans along a perturbation's effect by more than half of it loses every pair (bias 2
    # against a response of 1), and with that bias subtracted the noise (0.5) alone would lose none
    entry = _margin([(1.0, 2.0 + x) for x in (-0.5, 0.5, -0.5, 0.5)])
    assert entry == {"response": 1.0, "bias": 2.0, "noise": 0.5, "unbiased_ranking": 1.0}


# --------------------------------------------------------------------------- the design switches
def test_spread_normalisation_counts_in_mode_gaps():
    from dynflowdrive.selection import selection_criterion, spread_normalised

    trajectory = torch.tensor([[0.5, 0.6, 0.7]])  # std 0.08165
    reconstruction = torch.tensor([[10.0, 20.0, 30.0]])  # std 8.165: centred and rescaled to -0.1, 0, 0.1
    torch.testing.assert_close(spread_normalised(reconstruction, trajectory), torch.tensor([[-0.1, 0.0, 0.1]]))
    values = selection_criterion("l2_rec", trajectory, reconstruction, normalise="spread")
    torch.testing.assert_close(values, torch.tensor([[0.4, 0.6, 0.8]]))
    raw = selection_criterion("l2_rec", trajectory, reconstruction)
    torch.testing.assert_close(raw, torch.tensor([[10.5, 20.6, 30.7]]))


def _module_and_batch(tiny_dataset, *overrides):
    from dynflowdrive.compose import compose_config
    from dynflowdrive.data.sample import collate
    from dynflowdrive.data.synthetic.dataset import SyntheticDataset
    from dynflowdrive.train.module import PlannerModule
    from tests.test_visualize import TINY

    root, _ = tiny_dataset
    config = compose_config(["experiment=dynflowdrive", "setting=plain", *TINY, *overrides])
    dataset = SyntheticDataset(root, "train", config.data)
    return PlannerModule(config).eval(), collate([dataset[i] for i in (0, 3)])


def test_teacher_forced_losses_do_not_read_the_planner_modes(tiny_dataset):
    from dynflowdrive.train.world_terms import loss_terms, selected_modes, world_terms

    module, batch = _module_and_batch(tiny_dataset, "world_model.loss_modes=gt")
    with torch.no_grad():
        output = module.planner.forward_batch(batch)
        moved = dataclasses.replace(output, trajectories=output.trajectories + 3.0)
        values = []
        for out in (output, moved):
            torch.manual_seed(0)  # the flow loss's noise
            terms = world_terms(module.world_model, module.world_features, module.config, batch, out,
                                module.planner.encoder)
            values.append(loss_terms(module.config, batch, terms, *selected_modes(module.config, batch, out, terms)))
            assert terms.gt_reconstruction.shape == (2, 1) and terms.flow is None
    assert float(values[0][0]) == float(values[1][0]) > 0 and float(values[0][1]) == float(values[1][1]) > 0
    assert not torch.equal(terms.reconstruction, world_terms(module.world_model, module.world_features,
                                                             module.config, batch, output,
                                                             module.planner.encoder).reconstruction)


def test_the_next_frame_s_queries_read_the_target(tiny_dataset):
    from dynflowdrive.model.world_features import sample_keys
    from dynflowdrive.train.world_terms import world_terms

    module, batch = _module_and_batch(tiny_dataset, "world_model.target_queries=next")
    with torch.no_grad():
        output = module.planner.forward_batch(batch)
        terms = world_terms(module.world_model, module.world_features, module.config, batch, output,
                            module.planner.encoder, with_flow_loss=False)
        queries = module.planner.encoder(batch.next_images, batch.intrinsics, batch.extrinsics)
        expected = module.world_features.target(batch.next_images, queries, sample_keys(batch))
        current = module.world_features.target(batch.next_images, output.scene, sample_keys(batch))
    torch.testing.assert_close(terms.z_next, expected)
    assert not torch.allclose(terms.z_next, current)


def test_without_the_query_residual_z_w_holds_only_what_the_layers_added(tiny_dataset):
    module, batch = _module_and_batch(tiny_dataset)
    features = module.world_features
    features.attention.norm = torch.nn.Identity()  # so the difference is exactly the residual
    with torch.no_grad():
        queries = module.planner.forward_batch(batch).scene
        kept = features(batch.images, queries)
        features.config = dataclasses.replace(features.config, query_residual=False)
        dropped = features(batch.images, queries)
    torch.testing.assert_close(kept - dropped, queries)


def test_rendered_effects_compare_the_fields_effect_with_the_rendered_one():
    from dynflowdrive.evaluation.world_health import rendered_effects
    from dynflowdrive.selection import reconstruction_error

    generator = torch.Generator().manual_seed(5)
    futures = torch.randn(8, 3, 4, 6, generator=generator)  # the logged future, then 2 rendered alternatives
    residual = 0.1 * torch.randn(8, 4, 6, generator=generator)
    rendered = futures[:, 1:] - futures[:, :1]
    gt_rollout = futures[:, 0] - residual
    # a field whose effect is half the rendered one, in its direction
    predictions = torch.cat([gt_rollout[:, None], gt_rollout[:, None] + 0.5 * rendered], dim=1)
    effects = rendered_effects(predictions, futures)
    torch.testing.assert_close(effects["ratio"], torch.full((8, 2), 0.5, dtype=torch.float64))
    torch.testing.assert_close(effects["cosine"], torch.ones(8, 2, dtype=torch.float64))
    torch.testing.assert_close(effects["dot"] / effects["true2"], torch.full((8, 2), 0.5, dtype=torch.float64))
    logged = reconstruction_error(predictions, futures[:, 0])  # (B, 1 + A) against the logged future
    assert torch.equal(effects["logged_win"], logged[:, :1] < logged[:, 1:])
    oracle = reconstruction_error(torch.cat([gt_rollout[:, None], gt_rollout[:, None] + rendered], dim=1),
                                  futures[:, 0])
    assert torch.equal(effects["oracle_win"], oracle[:, :1] < oracle[:, 1:])
