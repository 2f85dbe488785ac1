"""Counterfactual futures of the synthetic world: what the cameras would see at t + delta had the ego driven
another trajectory (``world_model.counterfactuals``).

A logged future is the consequence of one trajectory only, so a world model trained on logs alone can lower
its loss without reading the trajectory at all. The synthetic world can render the alternative: for every key
frame, a few trajectories of a fixed kinematic family are drawn (:data:`FAMILY`, from the ego's speed at t, not
from the logged future), and the cameras are rendered from the pose each reaches at t + delta, with the other
road users where the log has them then. ``model/latent_store.py`` encodes these frames once into the latent
cache, and training sends each alternative's rollout toward its own future.

The family is an acceleration times a path curvature, integrated as a kinematic unicycle from the ego's
rear axle: ``FAMILY`` lists (m/s^2, 1/m) pairs; (0, 0) is constant velocity. The speed never goes below 0,
and the heading turns with the distance driven, so a stopped ego that brakes stays where it is.

Dimensions: K key frames, A alternatives, T waypoints, V views. Frame: ego at t, x forward, y left.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynflowdrive.data.synthetic.renderer import Renderer
from dynflowdrive.data.synthetic.world.raster import ground_raster
from dynflowdrive.data.synthetic.world.roads import map_from_dict
from dynflowdrive.geometry import planar as geo
from dynflowdrive.geometry.cameras import make_rig

FAMILY_VERSION = 1  # part of the latent cache's key: bump when FAMILY or the integration changes
# (acceleration m/s^2, curvature 1/m): braking, keeping and gaining speed, each straight or turning either way
FAMILY: tuple[tuple[float, float], ...] = tuple((a, k) for a in (-2.5, 0.0, 1.5) for k in (-0.02, 0.0, 0.02))
WAYPOINT_SECONDS = 0.5  # the spacing of trajectory waypoints (the key frames)
SUBSTEPS = 10  # integration steps per waypoint


def kinematic_trajectory(speed: float, acceleration: float, curvature: float, num_future: int) -> np.ndarray:
    """The waypoints (T, 3) of constant acceleration along a path of constant curvature, from the ego at rest
    in its own frame with ``speed`` m/s; the speed is clipped at 0 (a braking ego stops and stays)."""
    dt = WAYPOINT_SECONDS / SUBSTEPS
    x = y = yaw = 0.0
    v = max(float(speed), 0.0)
    out = np.zeros((num_future, 3), np.float32)
    for step in range(num_future * SUBSTEPS):
        v_next = max(v + acceleration * dt, 0.0)
        distance = 0.5 * (v + v_next) * dt
        mid = yaw + 0.5 * curvature * distance
        x, y, yaw, v = x + distance * np.cos(mid), y + distance * np.sin(mid), yaw + curvature * distance, v_next
        if (step + 1) % SUBSTEPS == 0:
            out[(step + 1) // SUBSTEPS - 1] = (x, y, yaw)
    return out


def alternatives(speed: float, count: int, num_future: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` distinct members of :data:`FAMILY`, drawn by ``rng``, as trajectories (A, T, 3)."""
    if not 1 <= count <= len(FAMILY):
        raise ValueError(f"world_model.counterfactuals must be in [1, {len(FAMILY)}], got {count}")
    chosen = np.sort(rng.choice(len(FAMILY), size=count, replace=False))
    return np.stack([kinematic_trajectory(speed, *FAMILY[i], num_future) for i in chosen])


@dataclass
class CounterfactualScene:
    """The counterfactual futures of one scene.

    Attributes:
        trajectories: (K, A, T, 3) the alternatives of every key frame, ego frame at t.
        images: (K, A, V, 3, H, W) uint8, the cameras at t + delta from each alternative's pose.
        valid: (K,) whether key frame k has a frame at t + delta (the others hold zeros).
    """

    trajectories: np.ndarray
    images: np.ndarray
    valid: np.ndarray


def scene_rng(seed: int, split_index: int, scene_index: int, k: int) -> np.random.Generator:
    """The draw of one key frame's alternatives: a stream of its own, so a scene renders the same anywhere."""
    return np.random.default_rng(np.random.SeedSequence([seed, split_index, scene_index, k]))


class FutureRenderer:
    """Renders one stored scene's cameras at key frame k + delta as seen from where a trajectory would be."""

    def __init__(self, folder: Path, world: dict) -> None:
        """Load the scene.

        Args:
            folder: a scene folder of a generated dataset (``log.npz``, ``map.json``).
            world: the dataset manifest's world section (cameras, image size, supersampling).
        """
        with np.load(folder / "log.npz", allow_pickle=False) as log:
            self.log = {key: log[key] for key in ("ego", "boxes", "present", "colours", "keyframe_steps")}
        self.ground = ground_raster(map_from_dict(json.loads((folder / "map.json").read_text())))
        rig = make_rig(world["cameras"], world["image_height"], world["image_width"], world["num_cameras"])
        self.renderer = Renderer(rig, supersample=world["supersample"])
        self.image_shape = (len(rig.names), 3, world["image_height"], world["image_width"])

    @property
    def keyframes(self) -> int:
        """K, the scene's key frames."""
        return len(self.log["keyframe_steps"])

    def ego_speed(self, k: int) -> float:
        """The ego's speed (m/s) at key frame k."""
        return float(self.log["ego"][int(self.log["keyframe_steps"][k]), 3])

    def draw(self, k: int, count: int, num_future: int, seed: int, split_index: int, scene_index: int) -> np.ndarray:
        """Key frame k's ``count`` alternatives (A, T, 3), drawn from :func:`scene_rng` of this scene's place (its
        split's index in ``synthetic.SPLITS`` and its own in the split) at the ego's logged speed."""
        return alternatives(self.ego_speed(k), count, num_future, scene_rng(seed, split_index, scene_index, k))

    def render(self, k: int, trajectories: np.ndarray, delta: int,
               with_depth: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """The cameras (A, V, 3, H, W) uint8 at key frame k + delta from the pose each trajectory (A, T, 3), in
        the ego frame of key frame k, reaches then; the other road users are where the log has them. With
        ``with_depth`` also their inverse depth (A, V, H, W) (``Renderer.render``)."""
        log, steps = self.log, self.log["keyframe_steps"]
        if not 0 <= k < k + delta < len(steps):
            raise ValueError(f"key frame {k} + delta {delta} is outside the scene's {len(steps)} key frames")
        t, step = int(steps[k]), int(steps[k + delta])
        shown = log["present"][step]
        others, colours = log["boxes"][step, shown][:, :7].astype(np.float64), log["colours"][shown]
        poses = geo.local_to_world(trajectories[:, delta - 1].astype(np.float64), log["ego"][t, :3])  # (A, 3)
        frames = [self.renderer.render(self.ground, pose, others, colours, with_depth) for pose in poses]
        if not with_depth:
            return np.stack(frames)
        return np.stack([frame[0] for frame in frames]), np.stack([frame[1] for frame in frames])


def render_counterfactuals(folder: Path, world: dict, delta: int, num_future: int, count: int, seed: int,
                           split_index: int, scene_index: int) -> CounterfactualScene:
    """Draw the alternatives of every key frame of a stored scene and render their futures.

    Args:
        folder: a scene folder of a generated dataset.
        world: the dataset manifest's world section.
        delta: key frames between t and the target frame (``data.delta``); at most ``num_future``.
        num_future: T waypoints of a trajectory.
        count: A alternatives per key frame.
        seed: the draw's seed (:func:`scene_rng`).
        split_index: the split's place in ``synthetic.SPLITS``.
        scene_index: the scene's place in its split.
    """
    if not 1 <= delta <= num_future:
        raise ValueError(f"data.delta must be in [1, data.num_future={num_future}] for counterfactuals, got {delta}")
    scene = FutureRenderer(folder, world)
    frames = scene.keyframes
    trajectories = np.zeros((frames, count, num_future, 3), np.float32)
    images = np.zeros((frames, count, *scene.image_shape), np.uint8)
    valid = np.arange(frames) + delta < frames
    for k in np.nonzero(valid)[0]:
        trajectories[k] = scene.draw(int(k), count, num_future, seed, split_index, scene_index)
        images[k] = scene.render(int(k), trajectories[k], delta)
    return CounterfactualScene(trajectories, images, valid)
