"""Time the NavSim v1.1 PDM score: 256 candidate trajectories of one synthetic scene (one core).

Usage: ``python bench/bench_pdm.py [--data DIR] [--split val] [--step 100] [--repeats 10]``. Without
``--data`` it generates a one-scene world into a temporary folder first. The candidates are 256
constant-curvature arcs (16 speeds x 16 curvatures), like an anchor vocabulary. Prints the scene, the
reference planner's time (once per scene), then ms to score 256 trajectories (the figure, last).
"""

from __future__ import annotations

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from dynflowdrive.config import WorldConfig  # noqa: E402
from dynflowdrive.data.synthetic.generate import generate_dataset  # noqa: E402
from dynflowdrive.data.synthetic.logs import build_scene_from_log  # noqa: E402
from dynflowdrive.metrics import pdm, pdm_reference  # noqa: E402


def arc_anchors(speeds: np.ndarray, curvatures: np.ndarray) -> np.ndarray:
    """(S * K, 8, 3) ego-frame poses at 0.5 s steps along arcs of constant speed and curvature."""
    t = 0.5 * np.arange(1, 9)
    v, kappa = np.meshgrid(speeds, curvatures, indexing="ij")
    s = v.reshape(-1, 1) * t  # (S*K, 8) arc length
    k = kappa.reshape(-1, 1)
    yaw = k * s
    safe = np.where(np.abs(k) > 1e-9, k, 1.0)
    x = np.where(np.abs(k) > 1e-9, np.sin(yaw) / safe, s)
    y = np.where(np.abs(k) > 1e-9, (1.0 - np.cos(yaw)) / safe, 0.0)
    return np.stack([x, y, yaw], axis=-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--split", default="val")
    parser.add_argument("--step", type=int, default=100, help="10 Hz step of the scene's log")
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            data = Path(tmp) / "world"
            world = dataclasses.replace(WorldConfig(), train_scenes=0, val_scenes=1, scene_seconds=12.0, workers=1)
            generate_dataset(data, world, seed=0, progress=False)
        folder = sorted((data / args.split).iterdir())[0]
        with np.load(folder / "log.npz") as log:
            arrays = {key: log[key] for key in log.files}
        map_data = json.loads((folder / "map.json").read_text())
    scene = build_scene_from_log(arrays, map_data, args.step)
    print(f"scene {folder.name} step {args.step}: {int(scene.agent_present[0].sum())} road users, "
          f"{len(scene.lanes)} lanes, {len(scene.drivable_area)} drivable polygons, "
          f"ego {scene.ego_velocity[0]:.1f} m/s")
    anchors = arc_anchors(np.linspace(0.0, 15.0, 16), np.linspace(-0.12, 0.12, 16))
    start = time.perf_counter()
    for _ in range(args.repeats):
        reference = pdm_reference.reference_trajectory(scene)
    print(f"reference planner (15 IDM proposals, simulated and scored): "
          f"{(time.perf_counter() - start) / args.repeats * 1e3:.1f} ms/scene")
    pdm.score_trajectories(scene, anchors, reference)  # warm the cached filter matrices
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        scores = pdm.score_trajectories(scene, anchors, reference)
        times.append(time.perf_counter() - start)
    means = ", ".join(f"{key} {getattr(scores, key).mean():.2f}" for key in pdm.SCORE_KEYS)
    print(f"anchor means: {means}")
    print(f"score 256 trajectories: {np.median(times) * 1e3:.1f} ms (median of {args.repeats})")


if __name__ == "__main__":
    main()
