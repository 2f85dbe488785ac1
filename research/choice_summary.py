"""results/choice/summary.json and tables.md from the studies' outputs (research/choice_ceiling.py, bev_safety.py and
``dynflowdrive evaluate --out`` of each reading's checkpoint).

Usage: ``python research/choice_summary.py STUDY OUT`` where STUDY holds ``ceiling/tracked_seedS/ceiling.json``,
``bev/seedS/bev_safety.json`` and ``evals/<reading>_seedS_<split>.json``; each reading is summarised over the seeds
whose files are all there, and a reading is recommended only over 3 seeds with a paired interval above 0.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

SEEDS = (0, 1, 2)
SUBSCORES = ("nc", "dac", "ttc", "ep", "c")
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776}  # two-sided 95 % Student t by degrees of freedom


def interval(values: list[float]) -> list[float] | None:
    """The 95 % Student-t interval of the mean of ``values`` (None for fewer than two)."""
    mean = float(np.mean(values))
    if len(values) < 2:
        return None
    half = T95[len(values) - 1] * float(np.std(values, ddof=1)) / math.sqrt(len(values))
    return [round(mean - half, 2), round(mean + half, 2)]


def stat(values: list[float], digits: int = 2) -> dict:
    return {"mean": round(float(np.mean(values)), digits), "per_seed": [round(v, digits) for v in values]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("study", type=Path)
    parser.add_argument("out", type=Path)
    args = parser.parse_args()
    study = args.study
    read = lambda path: json.loads((study / path).read_text())  # noqa: E731
    have = lambda path: (study / path).is_file()  # noqa: E731
    pdm_seeds = [s for s in SEEDS if have(f"ceiling/tracked_seed{s}/ceiling.json")
                 and have(f"evals/choice_guard_seed{s}_test.json")]
    bev_seeds = [s for s in SEEDS if have(f"bev/seed{s}/bev_safety.json") and have(f"evals/world_seed{s}_val.json")
                 and have(f"evals/world_seed{s}_test.json")]
    ceiling = {s: read(f"ceiling/tracked_seed{s}/ceiling.json") for s in SEEDS
               if have(f"ceiling/tracked_seed{s}/ceiling.json")}
    bev = [read(f"bev/seed{s}/bev_safety.json") for s in bev_seeds]

    def row(name: str, seeds: list[int], val) -> dict:
        tests = [read(f"evals/{name}_seed{s}_test.json") for s in seeds]
        return {"seeds": seeds, "val": [val(s) for s in seeds],
                "test_pdms": [r["closed_loop"]["pdms"] for r in tests],
                "test_l2": [r["open_loop"]["vad"]["l2_avg"] for r in tests],
                "test_cr": [r["open_loop"]["vad"]["collision_avg"] for r in tests],
                "test_sub": [{k: round(r["closed_loop"][k], 2) for k in SUBSCORES} for r in tests]}

    world_val = lambda s: read(f"evals/world_seed{s}_val.json")["closed_loop"]["pdms"]  # noqa: E731
    readings = {
        "vanilla": row("vanilla", sorted(ceiling), lambda s: ceiling[s]["plan"]["pdms"]),
        "pdm_head": row("choice", pdm_seeds, lambda s: ceiling[s]["choice"]["pdms"]),
        "pdm_head_guard": row("choice_guard", pdm_seeds, lambda s: ceiling[s]["choice_guard"]["pdms"]),
        "bev_world_at_inference": row("world", bev_seeds, world_val),
    }
    summary: dict = {"readings": {}, "seeds": list(SEEDS),
                     "val_oracle_best_mode": stat([ceiling[s]["oracle"]["pdms"] for s in sorted(ceiling)]),
                     "note": "each reading over the seeds it lists (seeds); paired differences over those seeds"}
    base = readings["vanilla"]
    for key, reading in readings.items():
        seeds = reading["seeds"]
        if not seeds:
            continue
        plan = [ceiling[s]["plan"]["pdms"] for s in seeds]
        oracle = [ceiling[s]["oracle"]["pdms"] for s in seeds]
        gap = [(v - b) / (o - b) for v, b, o in zip(reading["val"], plan, oracle, strict=True)]
        paired = [t - base["test_pdms"][base["seeds"].index(s)] for s, t in zip(seeds, reading["test_pdms"],
                                                                               strict=True)]
        entry = {"seeds": seeds, "val_pdms": stat(reading["val"]), "test_pdms": stat(reading["test_pdms"]),
                 "test_l2": stat(reading["test_l2"], 4), "test_cr": stat(reading["test_cr"], 3),
                 "gap_closed": stat(gap, 3), "step_ratio": 1.0, "test_subscores": reading["test_sub"]}
        if key != "vanilla":
            entry["paired_vs_vanilla"] = {"test_pdms": {"mean": round(float(np.mean(paired)), 2),
                                                        "ci95": interval(paired), "per_seed": [round(p, 2)
                                                                                               for p in paired]}}
        summary["readings"][key] = entry
    if bev:
        safe = {}
        for kind in ("collision", "off_road"):
            safe[kind] = {"per_seed": [b["auroc"][kind][kind] for b in bev],
                          "oracle_per_seed": [b["auroc"][kind][f"oracle_{kind}"] for b in bev],
                          "stability_per_seed": [b["auroc"][kind]["stability"] for b in bev]}
            safe[kind]["mean"] = round(float(np.mean([p["auroc"] for p in safe[kind]["per_seed"]])), 3)
            safe[kind]["ci95"] = [round(float(np.mean([p["ci95"][i] for p in safe[kind]["per_seed"]])), 3)
                                  for i in (0, 1)]
        world = summary["readings"]["bev_world_at_inference"]
        world["auroc_safe"] = safe
        world["inference_cost_ratio"] = stat([b["inference_cost_ratio"] for b in bev])
        world["safe_weight_per_seed"] = [b["chosen_on_val"]["safe_weight"] for b in bev]
    summary["readings"]["pdm_head"]["chosen_on_val_per_seed"] = [ceiling[s]["chosen_on_val"] for s in pdm_seeds]
    better = [k for k, v in summary["readings"].items() if k != "vanilla" and len(v["seeds"]) >= 3
              and v["paired_vs_vanilla"]["test_pdms"]["ci95"] and v["paired_vs_vanilla"]["test_pdms"]["ci95"][0] > 0]
    summary["recommended"] = "vanilla" if not better else max(
        better, key=lambda k: summary["readings"][k]["val_pdms"]["mean"])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps({k: {m: v[m]["mean"] for m in ("val_pdms", "test_pdms", "gap_closed")}
                      for k, v in summary["readings"].items()}, indent=1))
    print("recommended:", summary["recommended"])


if __name__ == "__main__":
    main()
