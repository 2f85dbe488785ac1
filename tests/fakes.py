"""Fake canonical samples whose images determine the future trajectory (for the planner's tests).

Each sample drives an arc of constant curvature kappa at constant speed v. The front camera (view 0) shows
a bright vertical bar across its whole height: its column encodes kappa (left of centre = turning left),
its brightness encodes v. The other views show a bar of random place and brightness that carries no
information, so the planner has to find the right camera. A constant-velocity extrapolation of the ego
status (x = v t, y = 0) misses the whole curve, which is what a planner that reads the images beats.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import torch
from torch.utils.data import Dataset

from dynflowdrive.data.loader import make_loader
from dynflowdrive.data.sample import Sample, command_from_trajectory
from dynflowdrive.metrics import pdm_sim as sim
from dynflowdrive.metrics.pdm import PDMScene
from dynflowdrive.metrics.pdm_reference import reference_trajectory
from dynflowdrive.metrics.pdm_sim import DT as SIM_DT
from dynflowdrive.model.planner import Planner

KAPPA_MAX = 0.04  # 1/m; at 9 m/s for 3 s the lateral offset reaches about 12 m
SPEED_RANGE = (5.0, 9.0)  # m/s
DT = 0.5  # s between waypoints
CAMERA_YAWS = (0.0, -60.0, 60.0, 180.0, 120.0, -120.0)  # degrees, nuScenes order (front, front right, ...)
# camera (x right, y down, z forward) -> ego (x forward, y left, z up) for a camera looking forward
CAMERA_TO_EGO = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def arc(kappa: float, speed: float, num_future: int) -> np.ndarray:
    """(T, 3) poses (x, y, yaw) of a constant-curvature drive at 0.5 s steps, ego frame."""
    s = speed * DT * np.arange(1, num_future + 1)  # (T,) arc length, metres
    yaw = kappa * s
    if abs(kappa) < 1e-9:
        return np.stack([s, np.zeros_like(s), yaw], axis=1).astype(np.float32)
    return np.stack([np.sin(yaw) / kappa, (1 - np.cos(yaw)) / kappa, yaw], axis=1).astype(np.float32)


def rig(views: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics (V, 3, 3) of 90-degree cameras and extrinsics (V, 4, 4) on a 1.6 m high mast."""
    intrinsics = np.array([[width / 2, 0, width / 2], [0, width / 2, height / 2], [0, 0, 1]], np.float32)
    extrinsics = np.zeros((views, 4, 4), np.float32)
    for v, yaw_deg in enumerate(CAMERA_YAWS[:views]):
        yaw = math.radians(yaw_deg)
        rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        extrinsics[v, :3, :3] = rz @ CAMERA_TO_EGO
        extrinsics[v, :3, 3] = (1.0 * math.cos(yaw), 1.0 * math.sin(yaw), 1.6)
        extrinsics[v, 3, 3] = 1.0
    return np.repeat(intrinsics[None], views, axis=0), extrinsics


def draw_bar(image: np.ndarray, centre: float, brightness: int) -> None:
    """A 12-pixel-wide full-height bar at column ``centre`` of a (3, H, W) image, in place."""
    width = image.shape[-1]
    left = int(round(centre)) - 6
    image[:, :, max(left, 0):min(left + 12, width)] = brightness


class CueDataset(Dataset):
    """``size`` fake samples, deterministic in ``seed``; kappa and v are uniform in their ranges."""

    def __init__(self, size: int, seed: int = 0, views: int = 6, num_future: int = 6, height: int = 64,
                 width: int = 112) -> None:
        rng = np.random.default_rng(seed)
        self.kappa = rng.uniform(-KAPPA_MAX, KAPPA_MAX, size)
        self.speed = rng.uniform(*SPEED_RANGE, size)
        self.seed, self.views, self.num_future, self.height, self.width = seed, views, num_future, height, width
        self.intrinsics, self.extrinsics = rig(views, height, width)

    def __len__(self) -> int:
        return len(self.kappa)

    def images(self, index: int) -> np.ndarray:
        """(V, 3, H, W) uint8: noise, the cue bar in view 0, a meaningless bar in the others."""
        rng = np.random.default_rng([self.seed, index])
        images = rng.integers(20, 60, (self.views, 3, self.height, self.width), dtype=np.uint8)
        kappa, speed = self.kappa[index], self.speed[index]
        column = self.width / 2 - kappa / KAPPA_MAX * (self.width / 2 - 8)  # left turn: bar left of centre
        low, high = SPEED_RANGE
        draw_bar(images[0], column, int(120 + 130 * (speed - low) / (high - low)))
        for v in range(1, self.views):
            draw_bar(images[v], rng.uniform(6, self.width - 6), int(rng.integers(120, 250)))
        return images

    def __getitem__(self, index: int) -> Sample:
        kappa, speed = float(self.kappa[index]), float(self.speed[index])
        trajectory = arc(kappa, speed, self.num_future)
        images = self.images(index)
        agents = 4
        return Sample(
            images=images,
            next_images=np.roll(images, 4, axis=-1),  # some future view; the planner must never read it
            next_valid=True,
            intrinsics=self.intrinsics,
            extrinsics=self.extrinsics,
            command=command_from_trajectory(trajectory[:, :2]),
            ego_status=np.array([speed, 0.0, 0.0, 0.0, speed * kappa], np.float32),
            gt_trajectory=trajectory,
            gt_trajectory_mask=np.ones(self.num_future, bool),
            agent_boxes=np.zeros((agents, 5), np.float32),
            agent_types=np.zeros(agents, np.int64),
            agent_mask=np.zeros(agents, bool),
            agent_boxes_future=np.zeros((self.num_future, agents, 5), np.float32),
            agent_future_mask=np.zeros((self.num_future, agents), bool),
            drivable_area=np.ones((8, 8), bool),
            route=np.zeros((4, 2), np.float32),
            meta={"index": index},
        )


class Modified(Dataset):
    """A dataset whose samples pass through ``change(index, sample) -> sample``."""

    def __init__(self, base: Dataset, change) -> None:
        self.base, self.change = base, change

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> Sample:
        return self.change(index, self.base[index])


def constant_velocity(ego_status: torch.Tensor, num_future: int) -> torch.Tensor:
    """(B, T, 3) straight-ahead extrapolation x = vx t of the ego status (B, E) at 0.5 s steps."""
    t = DT * torch.arange(1, num_future + 1, dtype=torch.float32)  # (T,)
    trajectory = torch.zeros(len(ego_status), num_future, 3)
    trajectory[..., 0] = ego_status[:, :1] * t
    return trajectory


def expert_trajectory(log_arrays: Mapping[str, np.ndarray], step: int) -> np.ndarray:
    """(8, 3) the logged ego poses 0.5, 1.0, ..., 4.0 s after ``step``, in the ego frame at ``step``."""
    ego = np.asarray(log_arrays["ego"], dtype=np.float64)
    future = step + int(round(sim.WAYPOINT_INTERVAL / SIM_DT)) * np.arange(1, sim.NUM_WAYPOINTS + 1)
    if future[-1] >= len(ego):
        raise ValueError(f"the log ends at step {len(ego) - 1}; the expert at step {step} needs {future[-1]}")
    pose = ego[step, :3]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = ego[future, :2] - pose[:2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], sim.wrap(ego[future, 2] - pose[2])], 1)


def constant_velocity_trajectory(scene: PDMScene) -> np.ndarray:
    """(8, 3) straight ahead at the current speed: NavSim's constant-velocity agent."""
    t = sim.WAYPOINT_INTERVAL * np.arange(1, sim.NUM_WAYPOINTS + 1)
    return np.stack([scene.ego_velocity[0] * t, np.zeros_like(t), np.zeros_like(t)], axis=1)


def score_trajectories(scene: PDMScene, trajectories: np.ndarray, reference: np.ndarray | None = None,
                       regulariser: sim.VelocityRegulariser = "navsim"):
    """``pdm.score_trajectories`` against NavSim's EP reference of the scene when none is given."""
    from dynflowdrive.metrics import pdm

    if reference is None:
        reference = reference_trajectory(scene, regulariser)
    return pdm.score_trajectories(scene, trajectories, reference, regulariser)


@torch.inference_mode()
def predict(planner: Planner, dataset: Dataset, batch_size: int = 8, device: str | torch.device = "cpu",
            num_workers: int = 0) -> dict[str, np.ndarray]:
    """Plans for every sample of a dataset of Samples, in dataset order.

    Args:
        planner: the model; it is moved to ``device``, run in eval mode and left in the mode it had.
        dataset: a map-style dataset of Sample records.
        batch_size: samples per forward pass.
        device: where to run.
        num_workers: DataLoader worker processes.
    Returns:
        trajectory (S, T, 3) the plan; trajectories (S, N, T, 3) and scores (S, N) the command's modes;
        command (S,). NumPy float32 / int64.
    """
    loader = make_loader(dataset, batch_size, shuffle=False, workers=num_workers)
    was_training = planner.training
    planner.eval().to(device)
    parts: dict[str, list[np.ndarray]] = {"trajectory": [], "trajectories": [], "scores": [], "command": []}
    for batch in loader:
        output = planner.forward_batch(batch.to(device))
        parts["trajectory"].append(output.best_trajectory.float().cpu().numpy())
        parts["trajectories"].append(output.trajectories.float().cpu().numpy())
        parts["scores"].append(output.scores.float().cpu().numpy())
        parts["command"].append(batch.command.cpu().numpy())
    planner.train(was_training)
    return {name: np.concatenate(values) for name, values in parts.items()}


def plans_before_and_after_reload(config, folder, side_file) -> tuple[np.ndarray, np.ndarray]:
    """The modes (S, N, T, 3) of a fresh planner of ``config`` (seed 0) on four CueDataset samples, and those of its
    checkpoint in ``folder`` reloaded after ``side_file`` (a file the config names) was deleted."""
    from dynflowdrive.model.planner import build_planner
    from dynflowdrive.train.checkpoint import load_planner, save_checkpoint

    torch.manual_seed(0)
    planner = build_planner(config.model, config.data.num_future)
    path = save_checkpoint(folder / "model", planner, config, {"val/l2": 1.0})
    side_file.unlink()
    reloaded, _ = load_planner(path)
    samples = CueDataset(4, seed=3, views=1)
    return predict(planner, samples)["trajectories"], predict(reloaded, samples)["trajectories"]
