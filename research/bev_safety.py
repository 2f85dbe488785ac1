"""Does a world model over the BEV world state see danger, and does its reading choose safer modes? (results/choice/)

For a finished suite run (its planner frozen, as the stage runs), this script:

1. fits the BEV world model (``model.bev_world``, ``train/bev_stage.py``) on every ``train.bev_stride``-th train
   key frame and times it;
2. on every val key frame rates each of the command's modes: Safe_n and its collision and off-road parts on the
   model's predicted future, S_θ of its rollout, and the same reading on the logged BEV future (the oracle a world
   model over this state can at best reach), each where the ego would drive the mode from its state (the PDM
   score's tracker);
3. over pairs of one sample's modes whose ADE to the logged trajectory differs by < 0.3 m and of which exactly
   one is unsafe (by the PDM simulator: NC < 1 a collision, DAC < 1 off the road), the AUROC with which each
   reading ranks the unsafe mode higher, with a bootstrap 95 % interval (world_health's functions);
4. for each weight λ of a grid, the val PDMS of the mode of the largest log softmax(score) − λ Safe_n (the choice
   ``selection.at_inference: world_model`` makes, before the refine stage), read from the modes' PDM labels;
5. the inference cost: the planner's forward with the world model rating the candidates against without, on the
   same val batches, as a ratio.

The val labels are read from ``--labels`` (research/choice_ceiling.py's cache, bound to these modes) or scored.
It prints and writes OUT/bev_safety.json, OUT/world.safetensors (the fitted model) and OUT/world_choice.safetensors,
the planner with the world model choosing at inference at the weight best on val, its refine stage refitted on those
choices (evaluate it with ``dynflowdrive evaluate``). The test split is never read here.

Usage: ``python research/bev_safety.py RUN_DIR DATA OUT [--labels FILE]``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from dynflowdrive.config import apply_overrides, config_from_dict, config_to_dict
from dynflowdrive.data.sources import open_split
from dynflowdrive.evaluation.world_health import SIMILAR_ADE, auroc, bootstrap_interval, similar_pairs
from dynflowdrive.io.files import atomic_write_text
from dynflowdrive.losses import trajectory_distance
from dynflowdrive.metrics import pdm
from dynflowdrive.model.bev_world_model import step_safety
from dynflowdrive.train.bev_stage import bev_inputs, fit_bev_world
from dynflowdrive.train.checkpoint import save_checkpoint
from dynflowdrive.train.loop import prepare_trunk
from dynflowdrive.train.pdm_stage import mode_labels
from dynflowdrive.train.refine_stage import fit_refine_head, frozen_outputs

WEIGHTS = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 64.0)
BATCH = 64


def pair_auroc(score: np.ndarray, unsafe: np.ndarray, ade: np.ndarray) -> dict:
    """AUROC [95 % interval] (pairs) of ``score`` (S, N) ranking the unsafe (S, N) mode of close pairs higher."""
    high, low = [], []
    for sample in range(len(score)):
        bad, good = similar_pairs(ade[sample], unsafe[sample])
        high.append(score[sample, bad])
        low.append(score[sample, good])
    high, low = np.concatenate(high), np.concatenate(low)
    lower, upper = bootstrap_interval(high, low)
    return {"auroc": round(auroc(high, low), 3), "ci95": [round(lower, 3), round(upper, 3)], "pairs": len(high)}


def main() -> None:
    from choice_ceiling import build, read_run  # the sibling script's (research/ is the script's folder)

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("data")
    parser.add_argument("out", type=Path)
    parser.add_argument("--labels", type=Path)
    parser.add_argument("--stride", type=int, help="train.bev_stride (default: the run's config)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    state, stored = read_run(args.run)
    if args.stride:
        stored["train"]["bev_stride"] = args.stride
    module, config = build(stored, state, ["model.bev_world=true", "selection.at_inference=world_model"])
    planner = module.planner
    train, val = open_split(config, "train", args.data), open_split(config, "val", args.data)
    prepare_trunk(module, config, (train, val), verbose=False)
    started = time.perf_counter()
    data = bev_inputs(planner, train, config, config.train.bev_stride, progress=True)
    built = time.perf_counter()
    history = fit_bev_world(planner, train, config, progress=True, data=data)
    fitted = time.perf_counter()
    weights = {name: tensor.contiguous() for name, tensor in planner.bev_world.state_dict().items()}
    save_file(weights, str(args.out / "world.safetensors"))
    held = bev_inputs(planner, val, config, 1, progress=True)
    model, spec, pool = planner.bev_world.eval(), planner.bev_world.spec, planner.bev_world.pool
    readings: dict[str, list[torch.Tensor]] = {"collision": [], "off_road": [], "safe": [], "stability": [],
                                               "oracle_collision": [], "oracle_off_road": []}
    with torch.no_grad():
        for index in torch.arange(len(held["bev"])).split(BATCH):
            status = held["ego_status"][index]
            rated = model.rate(held["scene"][index], held["modes"][index], status)
            for key in ("collision", "off_road", "safe", "stability"):
                readings[key].append(rated[key])
            logged = held["bev"][index, 1:, None].expand(-1, -1, held["modes"].shape[1], -1, -1, -1)
            oracle = step_safety(logged.transpose(1, 2), held["modes"][index], spec, pool, status).amax(dim=-2)
            readings["oracle_collision"].append(oracle[..., 0])
            readings["oracle_off_road"].append(oracle[..., 1])
    values = {key: torch.cat(parts).numpy() for key, parts in readings.items()}
    values["oracle_safe"] = values["oracle_collision"] + values["oracle_off_road"]
    labels = mode_labels(val, held["meta"], held["modes"].double(), config, args.labels, progress=True).numpy()
    mask = torch.ones(held["gt"].shape[:2], dtype=torch.bool)
    ade = trajectory_distance(held["modes"], held["gt"], mask).numpy()
    column = {key: pdm.SCORE_KEYS.index(key) for key in ("pdms", "nc", "dac")}
    unsafe = {"collision": labels[..., column["nc"]] < 1, "off_road": labels[..., column["dac"]] < 1}
    summary: dict = {"run": str(args.run), "similar_ade": SIMILAR_ADE, "bev_fit_loss": [round(h, 4) for h in history],
                     "seconds": {"bev_targets": round(built - started, 1), "fit": round(fitted - built, 1)},
                     "auroc": {}}
    for kind, bad in unsafe.items():
        summary["auroc"][kind] = {name: pair_auroc(values[name], bad, ade) for name in
                                  (kind, "safe", "stability", f"oracle_{kind}", "oracle_safe")}
    scores = torch.log_softmax(held["scores"], dim=1).numpy()
    rows = np.arange(len(scores))
    pdms = labels[..., column["pdms"]]
    summary["selection"] = {}
    for weight in WEIGHTS:
        for name in ("safe", "oracle_safe"):
            chosen = (scores - weight * values[name]).argmax(1)
            summary["selection"][f"{name}/{weight:g}"] = {
                "pdms": round(100 * float(pdms[rows, chosen].mean()), 2),
                "nc": round(100 * float(labels[rows, chosen, column["nc"]].mean()), 2),
                "dac": round(100 * float(labels[rows, chosen, column["dac"]].mean()), 2),
                "changed": round(100 * float((chosen != scores.argmax(1)).mean()), 1)}
    summary["selection"]["oracle_best_mode"] = round(100 * float(pdms.max(1).mean()), 2)
    summary["selection"]["highest"] = round(100 * float(pdms[rows, scores.argmax(1)].mean()), 2)
    summary["inference_cost_ratio"] = inference_cost(planner, val, config)
    # the checkpoint of the weight best on val: the world model at inference, the refine stage refitted on its choices
    weight = max(WEIGHTS, key=lambda w: summary["selection"][f"safe/{w:g}"]["pdms"])
    summary["chosen_on_val"] = {"safe_weight": weight}
    planner.safe_weight = weight
    chosen_config = config_from_dict(apply_overrides(config_to_dict(config), [f"selection.safe_weight={weight}"]))
    if chosen_config.model.refine:
        refine_start = build(stored, state, [])[0].planner.refine_head.state_dict()
        planner.refine_head.load_state_dict(refine_start)
        fit_refine_head(planner, train, chosen_config, progress=False)
    save_checkpoint(args.out / "world_choice", planner, chosen_config)
    print(json.dumps(summary, indent=1))
    atomic_write_text(args.out / "bev_safety.json", json.dumps(summary, indent=1) + "\n")


def inference_cost(planner, dataset, config, repeats: int = 2) -> float:
    """The planner's forward time with the world model rating the candidates over without, the same val batches."""
    seconds = {}
    for at_inference in (False, True, False, True):  # interleaved: a slow moment weighs on both
        planner.world_at_inference = at_inference
        started = time.perf_counter()
        for _ in range(repeats):
            for _batch, _output in frozen_outputs(planner, torch.utils.data.Subset(dataset, range(256)),
                                                  config.data.workers, "timing"):
                pass
        seconds[at_inference] = seconds.get(at_inference, 0.0) + time.perf_counter() - started
    planner.world_at_inference = True
    return round(seconds[True] / seconds[False], 2)


if __name__ == "__main__":
    main()
