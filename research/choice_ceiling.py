"""How much of the gap between the plan and its best mode can a PDM-label score head close? (results/choice/)

The PDM and refine heads are frozen during the steps, so their stages can be run on a finished run and give
what training with the switches gives (research/apply_pdm_head.py does the same for one head). This script takes
a finished run's planner and, for each ``model.pdm_reads`` (mode, scene; with ``+tracked`` also
``model.pdm_tracked``) and ``model.pdm_target`` (pdms, best, subscores):

1. reads the planner's modes on every ``train.pdm_stride``-th train key frame and on every val key frame, and
   labels each mode with the PDM simulator (``train/pdm_stage.py``; the labels are cached in OUT, bound to the
   modes they score);
2. fits the PDM head on the train labels, then on val picks the mode of the largest
   ``log softmax(score) + w * rating`` for each weight ``w`` of a grid, and reads the chosen mode's val PDMS from
   the val labels (unrefined);
3. for the reading of the best unrefined val PDMS, refits the refine head on its choices (as the stage does),
   writes the checkpoint with and without ``model.refine_guard`` (OUT/choice.safetensors, OUT/choice_guard...),
   and scores their val plans with the simulator.

It prints and writes OUT/ceiling.json. The test split is never read: evaluate the written checkpoints on test
with ``dynflowdrive evaluate --split test``.

Usage: ``python research/choice_ceiling.py RUN_DIR DATA OUT [--reads mode scene+tracked ...] [--targets ...]``
(RUN_DIR holds the suite run's metrics.json).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import lightning as L
import torch

from dynflowdrive.config import apply_overrides, config_from_dict, config_to_dict
from dynflowdrive.data.sources import open_split
from dynflowdrive.io.files import atomic_write_text
from dynflowdrive.losses import trajectory_distance
from dynflowdrive.metrics import pdm
from dynflowdrive.train.checkpoint import read_checkpoint, save_checkpoint
from dynflowdrive.train.loop import prepare_trunk
from dynflowdrive.train.module import PlannerModule
from dynflowdrive.train.pdm_stage import fit_head_on, head_loss, pdm_targets, score_modes
from dynflowdrive.train.refine_stage import fit_refine_head, frozen_outputs

WEIGHTS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 64.0, 1000.0)
PDMS = pdm.SCORE_KEYS.index("pdms")


def read_run(run: Path) -> tuple[dict, dict]:
    """A finished suite run's planner state and its stored config (as a dict), from the run's metrics.json."""
    record = json.loads((run / "metrics.json").read_text())
    state, sidecar = read_checkpoint(Path(record["checkpoint"]).with_suffix(""))
    return state, config_to_dict(config_from_dict(sidecar["config"]))


def build(stored: dict, state: dict, overrides: list[str]):
    """A module with the run's weights (its own PDM head absent) and the heads of ``overrides`` at their start."""
    config = config_from_dict(apply_overrides(stored, overrides))
    L.seed_everything(config.seed, verbose=False)  # as training does before building the module
    module = PlannerModule(config)
    fresh = module.planner.state_dict()
    module.planner.load_state_dict({**fresh, **{k: v for k, v in state.items() if not k.startswith("pdm_head.")}})
    return module, config


def plan_scores(planner, dataset, config, metas) -> dict[str, torch.Tensor]:
    """The planner's plans on ``dataset`` and their sub-scores (S, K), the chosen modes and the L2-closest."""
    plans, closest, chosen = [], [], []
    for batch, output in frozen_outputs(planner, dataset, config.data.workers, "val plans"):
        plans.append(output.best_trajectory.double().cpu())
        chosen.append(output.best_mode.cpu())
        closest.append(trajectory_distance(output.trajectories, batch.gt_trajectory,
                                           batch.gt_trajectory_mask).argmin(1).cpu())
    plans = torch.cat(plans)
    return {"labels": score_modes(dataset, metas, plans[:, None], config)[:, 0], "chosen": torch.cat(chosen),
            "closest": torch.cat(closest)}


def mean_scores(labels: torch.Tensor) -> dict[str, float]:
    """(S, K) -> the mean of each sub-score, in points (0-100)."""
    return {key: round(100 * float(labels[:, i].mean()), 2) for i, key in enumerate(pdm.SCORE_KEYS)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("data")
    parser.add_argument("out", type=Path)
    parser.add_argument("--reads", nargs="+", default=["mode", "scene"])
    parser.add_argument("--targets", nargs="+", default=["pdms", "best", "subscores"])
    parser.add_argument("--stride", type=int, help="train.pdm_stride (default: the run's config)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    state, stored = read_run(args.run)
    if args.stride:
        stored = apply_overrides(stored, [f"train.pdm_stride={args.stride}"])
    summary: dict = {"run": str(args.run), "readings": {}}
    best: tuple[float, list[str]] | None = None
    for reading in args.reads:  # mode, scene, and either with "+tracked" (model.pdm_tracked)
        reads, _, tracked = reading.partition("+")
        overrides = ["model.pdm_head=true", f"model.pdm_reads={reads}", f"model.pdm_tracked={bool(tracked)}"]
        module, config = build(stored, state, overrides)
        train, val = open_split(config, "train", args.data), open_split(config, "val", args.data)
        prepare_trunk(module, config, (train, val), verbose=False)
        data = pdm_targets(module.planner, train, config, True, args.out / "labels_train.safetensors")
        val_config = config_from_dict(apply_overrides(config_to_dict(config), ["train.pdm_stride=1"]))
        held = pdm_targets(module.planner, val, val_config, True, args.out / "labels_val.safetensors")
        if "plan" not in summary:  # the run's own plan (the score head's mode, refined) and the oracles
            run_module, run_config = build(stored, state, [])
            prepare_trunk(run_module, run_config, (val,), verbose=False)
            plan = plan_scores(run_module.planner, val, run_config, held["meta"])
            rows = torch.arange(len(held["labels"]))
            summary["plan"] = mean_scores(plan["labels"])
            summary["highest"] = mean_scores(held["labels"][rows, plan["chosen"]])
            summary["closest"] = mean_scores(held["labels"][rows, plan["closest"]])
            summary["oracle"] = mean_scores(held["labels"][rows, held["pdms"].argmax(1)])
            summary["mode_mean"] = mean_scores(held["labels"].mean(1))
            print(json.dumps({key: summary[key]["pdms"] for key in ("plan", "highest", "closest", "oracle")}))
        score_head = torch.log_softmax(held_scores(module.planner, val, config), dim=1)
        for target in args.targets:
            head_module, head_config = build(stored, state, [*overrides, f"model.pdm_target={target}"])
            head = head_module.planner.pdm_head
            history = fit_head_on(head, data, head_config, progress=False)
            with torch.no_grad():
                logits = head.logits(held["features"], held.get("scene"))
                val_loss = float(head_loss(target, logits, held["labels"]))
                rating = head.rating(logits)
            rows = torch.arange(len(rating))
            by_weight = {}
            for weight in WEIGHTS:
                chosen = (score_head + weight * rating).argmax(1)
                by_weight[str(weight)] = mean_scores(held["labels"][rows, chosen])
                changed = (chosen != score_head.argmax(1)).float().mean()
                by_weight[str(weight)]["changed"] = round(100 * float(changed), 1)
            key = f"{target}/{reading}"
            summary["readings"][key] = {"train_loss": round(history[-1], 4), "val_loss": round(val_loss, 4),
                                        "by_weight": by_weight}
            top = max(by_weight.items(), key=lambda item: item[1]["pdms"])
            print(key, "train", round(history[-1], 4), "val", round(val_loss, 4), "best w", top[0], top[1])
            if best is None or top[1]["pdms"] > best[0]:
                best = (top[1]["pdms"], [*overrides, f"model.pdm_target={target}", f"model.pdm_weight={top[0]}"])
    summary["chosen_on_val"] = best[1]
    for guard in (False, True):  # the best reading refined, as the stages run it
        refine = stored["model"]["refine"]
        overrides = [*best[1], "model.refine_guard=true"] if guard and refine else best[1]
        module, config = build(stored, state, overrides)
        refine_start = {k: v.clone() for k, v in module.planner.state_dict().items() if k.startswith("refine_head.")}
        train, val = open_split(config, "train", args.data), open_split(config, "val", args.data)
        prepare_trunk(module, config, (train, val), verbose=False)
        fit = pdm_targets(module.planner, train, config, False, args.out / "labels_train.safetensors")
        fit_head_on(module.planner.pdm_head, fit, config)
        if guard and not config.model.refine:
            break  # nothing to guard
        if config.model.refine:
            module.planner.load_state_dict({**module.planner.state_dict(), **refine_start})
            fit_refine_head(module.planner, train, config, progress=False)
        name = "choice_guard" if guard else "choice"
        save_checkpoint(args.out / name, module.planner, config)
        plan = plan_scores(module.planner, val, config, held["meta"])
        summary[name] = mean_scores(plan["labels"])
        print(name, summary[name])
    text = json.dumps(summary, indent=1)
    atomic_write_text(args.out / "ceiling.json", text + "\n")


def held_scores(planner, dataset, config) -> torch.Tensor:
    """(S, N) the score head's logits of the command's modes on every sample of ``dataset``, in order."""
    return torch.cat([output.scores.float().cpu() for _, output in frozen_outputs(planner, dataset,
                                                                                  config.data.workers, "scores")])


if __name__ == "__main__":
    main()
