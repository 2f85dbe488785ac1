"""results/choice/summary.json and tables.md from the studies' outputs (research/choice_ceiling.py, bev_safety.py and
``dynflowdrive evaluate --out`` of each reading's checkpoint).

Usage: ``python research/choice_summary.py STUDY OUT`` where STUDY holds ``ceiling/tracked_seedS/ceiling.json``,
``bev/seedS/bev_safety.json`` and ``evals/<reading>_seedS_<split>.json`` for seeds 0, 1, 2, and the seed-0 grid
``ceiling/seed0/ceiling.json``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

SEEDS = (0, 1, 2)
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776}  # two-sided 95 % Student t by degrees of freedom


def interval(values: list[float]) -> list[float]:
    """The 95 % Student-t interval of the mean of ``values``."""
    mean = float(np.mean(values))
    if len(values) < 2:
        return [mean, mean]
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
    ceiling = [read(f"ceiling/tracked_seed{s}/ceiling.json") for s in SEEDS]
    bev = [read(f"bev/seed{s}/bev_safety.json") for s in SEEDS]
    evals = lambda name, split: [read(f"evals/{name}_seed{s}_{split}.json") for s in SEEDS]  # noqa: E731

    def test_rows(name: str) -> dict:
        rows = evals(name, "test")
        return {"test_pdms": [r["closed_loop"]["pdms"] for r in rows],
                "test_l2": [r["open_loop"]["vad"]["l2_avg"] for r in rows],
                "test_cr": [r["open_loop"]["vad"]["collision_avg"] for r in rows],
                "test_sub": [{k: r["closed_loop"][k] for k in ("nc", "dac", "ttc", "ep", "c")} for r in rows]}

    vanilla_val = [c["plan"]["pdms"] for c in ceiling]
    oracle = [c["oracle"]["pdms"] for c in ceiling]
    readings = {
        "vanilla": {"val": vanilla_val, **test_rows("vanilla")},
        "pdm_head": {"val": [c["choice"]["pdms"] for c in ceiling], **test_rows("choice")},
        "pdm_head_guard": {"val": [c["choice_guard"]["pdms"] for c in ceiling], **test_rows("choice_guard")},
        "bev_world_at_inference": {"val": [r["closed_loop"]["pdms"] for r in evals("world", "val")],
                                   **test_rows("world")},
    }
    summary: dict = {"readings": {}, "val_oracle_best_mode": stat(oracle), "seeds": list(SEEDS)}
    base = readings["vanilla"]
    for key, row in readings.items():
        gap = [(v - b) / (o - b) for v, b, o in zip(row["val"], vanilla_val, oracle, strict=True)]
        paired = [t - b for t, b in zip(row["test_pdms"], base["test_pdms"], strict=True)]
        entry = {"val_pdms": stat(row["val"]), "test_pdms": stat(row["test_pdms"]), "test_l2": stat(row["test_l2"], 4),
                 "test_cr": stat(row["test_cr"], 3), "gap_closed": stat(gap, 3), "step_ratio": 1.0,
                 "test_subscores": row["test_sub"]}
        if key != "vanilla":
            entry["paired_vs_vanilla"] = {"test_pdms": {"mean": round(float(np.mean(paired)), 2),
                                                        "ci95": interval(paired), "per_seed": paired}}
        summary["readings"][key] = entry
    safe = {}
    for kind in ("collision", "off_road"):
        safe[kind] = {"per_seed": [b["auroc"][kind][kind] for b in bev],
                      "oracle_per_seed": [b["auroc"][kind][f"oracle_{kind}"] for b in bev],
                      "stability_per_seed": [b["auroc"][kind]["stability"] for b in bev]}
        safe[kind]["mean"] = round(float(np.mean([p["auroc"] for p in safe[kind]["per_seed"]])), 3)
        safe[kind]["ci95"] = [round(float(np.mean([p["ci95"][i] for p in safe[kind]["per_seed"]])), 3) for i in (0, 1)]
    summary["readings"]["bev_world_at_inference"]["auroc_safe"] = safe
    summary["readings"]["bev_world_at_inference"]["inference_cost_ratio"] = stat(
        [b["inference_cost_ratio"] for b in bev])
    summary["readings"]["bev_world_at_inference"]["safe_weight_per_seed"] = [b["chosen_on_val"]["safe_weight"]
                                                                             for b in bev]
    summary["readings"]["pdm_head"]["chosen_on_val_per_seed"] = [c["chosen_on_val"] for c in ceiling]
    better = [k for k, v in summary["readings"].items() if k != "vanilla" and v["paired_vs_vanilla"]["test_pdms"]
              ["ci95"][0] > 0]
    summary["recommended"] = "vanilla" if not better else max(
        better, key=lambda k: summary["readings"][k]["val_pdms"]["mean"])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps({k: {m: v[m]["mean"] for m in ("val_pdms", "test_pdms", "gap_closed")}
                      for k, v in summary["readings"].items()}, indent=1))
    print("recommended:", summary["recommended"])


if __name__ == "__main__":
    main()
