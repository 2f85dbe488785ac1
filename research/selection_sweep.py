"""The criterion's weights tuned on val: can any (lambda_rec, lambda_theta) move n* toward safety?

Reads the ``selection_sweep`` of world-health JSON files (``dynflowdrive world-health ... --split val
--selection-sweep --out FILE``), one per seed, and writes them together as JSON, a markdown table and a chart: per
weighting and seed, how often n* leaves the L2-closest mode (x) against how many more samples n* is unsafe on than
the L2-closest mode (y, points of all samples), beside the shuffled control that moves n* on the same share. The
target (n* moves on 5-30 % of samples and is no less safe) is the shaded box.

Usage: ``python research/selection_sweep.py OUT_STEM SEED0.json SEED1.json ...`` from the repository root; it writes
OUT_STEM.json, OUT_STEM.md and OUT_STEM.png (results/selection_sweep/ holds the committed ones).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from dynflowdrive.io.files import atomic_write_text
from dynflowdrive.viz.plotting import save_png

COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")


def load(paths: list[str]) -> dict[str, list[dict]]:
    sweeps = {}
    for seed, path in enumerate(paths):
        health = json.loads(Path(path).read_text())
        if "selection_sweep" not in health:
            raise SystemExit(f"{path}: no selection_sweep (run world-health with --selection-sweep)")
        sweeps[f"seed{seed}"] = health["selection_sweep"]
    return sweeps


def table(sweeps: dict[str, list[dict]]) -> str:
    seeds = list(sweeps)
    lines = ["| λ_rec | λ_θ | " + " | ".join(f"{seed}: n* moved %, unsafe n* / closest, per move (control)"
                                              for seed in seeds) + " |", "|---|---|" + "---|" * len(seeds)]
    for cells in zip(*sweeps.values(), strict=True):
        row = [f"{cells[0]['rec_weight']:g}", f"{cells[0]['stability_weight']:g}"]
        for cell in cells:
            mark = " ✓" if cell["meets_target"] else ""
            row.append(f"{100 * cell['nstar_changed']:.1f}, {cell['nstar_unsafe']} / {cell['closest_unsafe']}, "
                       f"{cell['unsafe_per_move']:+.2f} ({cell['control_unsafe_per_move']:+.2f}){mark}"
                       if cell["changed"] else "0.0, —")
        lines.append("| " + " | ".join(row) + " |")
    meets = sum(cell["meets_target"] for cells in sweeps.values() for cell in cells)
    lines += ["", f"Weightings within the target (n* moves on 5–30 % and is unsafe on no more samples than the "
              f"L2-closest mode), over all seeds: {meets} of {sum(len(cells) for cells in sweeps.values())}."]
    return "\n".join(lines)


def chart(sweeps: dict[str, list[dict]], path: Path) -> None:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(7.5, 5))
    axis = figure.subplots()
    axis.axvspan(5, 30, color="0.92", zorder=0)
    axis.axhline(0, color="0.5", lw=0.8)
    for (seed, cells), colour in zip(sweeps.items(), COLOURS, strict=False):
        moved = [cell for cell in cells if cell["changed"]]
        x = [100 * cell["nstar_changed"] for cell in moved]
        axis.scatter(x, [cell["unsafe_difference"] for cell in moved], color=colour, s=22,
                     label=f"{seed}: the world terms")
        axis.scatter([100 * cell["control_nstar_changed"] for cell in moved],
                     [100 * cell["control_nstar_changed"] * cell["control_unsafe_per_move"] for cell in moved],
                     facecolors="none", edgecolors=colour, s=22, label=f"{seed}: shuffled, same share")
    axis.set_xlabel("n* leaves the L2-closest mode (% of val samples)")
    axis.set_ylabel("n* unsafe minus L2-closest unsafe (points of all samples)")
    axis.set_title("Every weighting (λ_rec, λ_θ) of the criterion; target: the shaded band, at or below 0")
    axis.legend(fontsize=7, ncol=2)
    figure.tight_layout()
    save_png(figure, path)


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        raise SystemExit(__doc__.split("Usage: ")[1])
    stem, sweeps = Path(argv[0]), load(argv[1:])
    record = {"command": f"python research/selection_sweep.py {' '.join(argv)}", "per_seed": sweeps}
    atomic_write_text(stem.with_suffix(".json"), json.dumps(record, indent=1) + "\n")
    text = table(sweeps)
    atomic_write_text(stem.with_suffix(".md"), text + "\n")
    chart(sweeps, stem.with_suffix(".png"))
    print(text)


if __name__ == "__main__":
    main(sys.argv[1:])
