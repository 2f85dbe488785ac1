"""Closed-loop evaluation of a planner's samples with the NavSim v1.1 PDM score (docs/metrics.md "Closed loop").

Each sample of a split becomes one PDM scene: the stored scene log and map at the sample's key frame
(``data.synthetic.logs.build_scene_from_log``), the planned trajectory scored against it
(``pdm.score_trajectories``), and the dataset PDMS is the mean over these scenes (``pdm.aggregate_pdm``). The
synthetic world stores what the score needs (a 10 Hz log of every road user, lanes, drivable area, route); a
source without scene logs and maps (nuScenes) is skipped with a note.

The planner's horizon. PDMS scores 8 poses over 4 s. A planner with T >= 8 waypoints gives its first 8;
one with T < 8 (the nuScenes-style default T = 6, 3 s) is extended to 4 s by repeating its last step's
motion: the displacement and turn of pose T-1 -> T, in the frame of pose T-1, is composed onto pose T
again and again (a constant speed and yaw-rate continuation; straight lines stay straight, arcs stay on
their circle, a stop stays a stop). The extension is part of the plan that is scored, so a T = 6 PDMS
is not a NavSim PDMS: the JSON says which rule produced it (``horizon``).

Dimensions: B samples, T planned waypoints. Poses (x, y, yaw) in the ego frame at t, metres, radians.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from dynflowdrive.metrics import pdm
from dynflowdrive.metrics import pdm_sim as sim
from dynflowdrive.metrics.pdm_sim import NUM_WAYPOINTS

SCORE_NAMES = {"pdms": "PDMS", "nc": "NC", "dac": "DAC", "ddc": "DDC", "ttc": "TTC", "ep": "EP", "c": "C"}


def extend_to_pdm_horizon(trajectories: np.ndarray) -> np.ndarray:
    """The PDM score's 8 poses of planned trajectories at 0.5 s steps.

    Args:
        trajectories: (B, T, 3) poses at 0.5, 1.0, ..., 0.5 T s, T >= 1.
    Returns:
        (B, 8, 3) float64: the first 8 poses, or for T < 8 the T poses and the last step's motion repeated.
    """
    trajectories = np.asarray(trajectories, dtype=np.float64)
    if trajectories.ndim != 3 or trajectories.shape[1] < 1 or trajectories.shape[2] != 3:
        raise ValueError(f"trajectories must be (B, T >= 1, 3), got {trajectories.shape}")
    if trajectories.shape[1] >= NUM_WAYPOINTS:
        return trajectories[:, :NUM_WAYPOINTS].copy()
    origin = np.zeros((len(trajectories), 1, 3))
    poses = np.concatenate([origin, trajectories], axis=1)  # (B, 1 + T, 3), pose 0 the ego at t
    before, last = poses[:, -2], poses[:, -1]  # (B, 3) each
    c, s = np.cos(before[:, 2]), np.sin(before[:, 2])
    dx, dy = last[:, 0] - before[:, 0], last[:, 1] - before[:, 1]
    step = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)  # (B, 2) the last step in the frame of pose T-1
    turn = last[:, 2] - before[:, 2]  # (B,)
    extended = [trajectories]
    pose = last
    for _ in range(NUM_WAYPOINTS - trajectories.shape[1]):
        c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        pose = np.stack([pose[:, 0] + c * step[:, 0] - s * step[:, 1], pose[:, 1] + s * step[:, 0] + c * step[:, 1],
                         pose[:, 2] + turn], axis=1)
        extended.append(pose[:, None])
    return np.concatenate(extended, axis=1)


REFERENCE_REVISION = 2  # 2: the EP reference follows PDM-Closed's code (docs/metrics.md); 1: the PDM-Closed-style one


def scorer_id(regulariser: sim.VelocityRegulariser) -> str:
    """What a PDMS was computed with: a stored figure whose id differs is scored again, never reused."""
    return f"NavSim {pdm.VERSION} PDM score, {regulariser} velocity fit, EP reference revision {REFERENCE_REVISION}"


def horizon_rule(num_future: int) -> str:
    """How ``extend_to_pdm_horizon`` treats a planner with ``num_future`` waypoints, for the metrics JSON."""
    if num_future == NUM_WAYPOINTS:
        return f"as planned: {NUM_WAYPOINTS} waypoints over 4 s"
    if num_future > NUM_WAYPOINTS:
        return f"the first {NUM_WAYPOINTS} of {num_future} waypoints (4 s)"
    return (f"extended from {num_future} waypoints ({0.5 * num_future:g} s) to {NUM_WAYPOINTS} (4 s) by repeating "
            "the last step's motion (constant speed and yaw rate)")


class SceneSource(Protocol):
    """Where the PDM scenes of a split's samples come from (``data.synthetic.logs.SyntheticLogs``)."""

    regulariser: sim.VelocityRegulariser

    def scene_and_reference(self, meta: dict) -> tuple[pdm.PDMScene, np.ndarray]:
        """The sample's PDM scene and its EP reference trajectory (41, 3)."""


class ClosedLoopAccumulator:
    """Scores every sample's plan as one PDM scene and keeps the per-scene sub-scores.

    Args:
        logs: where the samples' PDM scenes come from.
    """

    def __init__(self, logs: SceneSource) -> None:
        self.logs = logs
        self.rows: list[dict[str, float]] = []
        self.tokens: list[str] = []
        self.num_future: int | None = None
        self.seconds = 0.0

    def update(self, trajectories: np.ndarray, meta: Sequence[dict]) -> None:
        """Score a batch of plans.

        Args:
            trajectories: (B, T, 3) planned poses in each sample's ego frame.
            meta: (B,) the samples' meta dicts (scene and key frame).
        """
        trajectories = np.asarray(trajectories, dtype=np.float64)
        if trajectories.ndim != 3 or len(trajectories) != len(meta):
            raise ValueError(f"trajectories must be (B={len(meta)}, T, 3), got {trajectories.shape}")
        if self.num_future not in (None, trajectories.shape[1]):
            raise ValueError(f"every batch must plan T={self.num_future} waypoints, got {trajectories.shape[1]}")
        self.num_future = trajectories.shape[1]
        start = time.perf_counter()
        for plan, sample in zip(extend_to_pdm_horizon(trajectories), meta, strict=True):
            scene, reference = self.logs.scene_and_reference(sample)
            self.rows.append(pdm.score_trajectories(scene, plan[None], reference, self.logs.regulariser).row(0))
            self.tokens.append(str(sample.get("token", "")))
        self.seconds += time.perf_counter() - start

    def compute(self) -> dict:
        """The dataset PDMS and sub-scores (0-100), version, scene count, horizon rule and scoring time."""
        result = pdm.aggregate_pdm(self.rows)
        result["horizon"] = horizon_rule(self.num_future)
        result["velocity_regulariser"] = self.logs.regulariser
        result["scorer"] = scorer_id(self.logs.regulariser)
        result["seconds"] = self.seconds
        result["scenes_per_second"] = len(self.rows) / self.seconds if self.seconds > 0 else float("nan")
        return result

    def per_scene(self) -> list[dict]:
        """One row per scored scene: the sample token and its sub-scores in [0, 1]."""
        return [{"token": token, **{k: round(v, 6) for k, v in row.items()}}
                for token, row in zip(self.tokens, self.rows, strict=True)]


def format_pdm_table(closed_loop: dict) -> str:
    """A one-row text table of the PDMS and its sub-scores (0-100) with the version and horizon rule."""
    keys = [key for key in SCORE_NAMES if key in closed_loop]
    header = " ".join(f"{SCORE_NAMES[key]:>6}" for key in keys)
    values = " ".join(f"{closed_loop[key]:6.1f}" for key in keys)
    return (f"PDM score {closed_loop['version']}, {closed_loop['scenes']} scenes ({closed_loop['horizon']})\n"
            f"{header}\n{values}")
