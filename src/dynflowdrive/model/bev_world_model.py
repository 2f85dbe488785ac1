"""A flow world model over the BEV world state, and its safety reading of each candidate (``model.bev_world``).

The state is the BEV raster of ``data/bev.py`` (drivable area, lane boundaries, vehicles, pedestrians in the ego
frame at t), pooled by ``model.bev_pool``, at every 0.5 s from t to 4 s. From the planner's scene queries (detached)
the model reads the present raster x0 = σ(MLP(Q_scene)) (perception), then carries it to the future along a
rectified flow conditioned on a candidate trajectory (paper eqs. 6-12 on this state): the velocity field
v_θ(x_s, s | x0, Q_scene, T_n) is a small convolutional network that sees, besides the state, the candidate's ego
footprint rasterised at each future step; K = ``model.bev_flow_steps`` Euler steps give the predicted future
x̂1 and the velocities whose stability is S_θ (eq. 13, ``flow/stability.py``).

Its safety reading of candidate n (:meth:`BevWorldModel.safety`) is, at each future step, the share of the ego
box's sample points that the predicted road users cover (collision) and that lie off the predicted drivable
area (off-road), each its maximum over the steps: Safe_n = collision_n + off_road_n. The box is where the ego
would drive the candidate: the PDM score's LQR tracker and bicycle model from the ego status at t (the ◇
setting's input), not the candidate's waypoints. That is where the simulator finds the danger: on the logged
future the reading of the tracked box ranks the unsafe mode of close pairs at AUROC 0.91 (collision) and 0.97
(off the road), of the waypoints' box at 0.61 and 0.55 (results/choice/README.md).

It is fitted after the steps on the frozen planner (``train/bev_stage.py``), like the PDM and refine heads: the
planner's own steps are those without it. Training pairs each sample's logged future with its logged trajectory:
the synthetic world's traffic replays its log, so that future is the one every candidate shares.

Dimensions: B batch, N candidates, K future steps (8), C channels (4), h x w pooled cells, Ns scene queries, D width.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from dynflowdrive.data.bev import BOX_SAMPLES, CHANNELS, BevSpec
from dynflowdrive.flow.stability import stability
from dynflowdrive.metrics import pdm_sim as sim
from dynflowdrive.metrics.closed_loop import extend_to_pdm_horizon
from dynflowdrive.metrics.pdm_sim import NAVSIM_EGO

DRIVABLE = CHANNELS.index("drivable")
USERS = [CHANNELS.index("vehicle"), CHANNELS.index("pedestrian")]


def future_poses(trajectories: Tensor, steps: int) -> Tensor:
    """(..., steps, 3) the candidates' poses at every future step of the raster (extended as the PDM score does),
    detached, float32. Args: trajectories (..., T, 3)."""
    lead = trajectories.shape[:-2]
    flat = trajectories.detach().reshape(-1, *trajectories.shape[-2:]).double().cpu().numpy()
    poses = torch.from_numpy(extend_to_pdm_horizon(flat)[:, :steps]).float().to(trajectories.device)
    return poses.reshape(*lead, steps, 3)


def tracked_poses(trajectories: Tensor, ego_status: Tensor | None, steps: int) -> Tensor:
    """(B, N, steps, 3) the poses the ego would drive following each candidate (B, N, T, 3) from its state at t:
    the PDM score's LQR tracker and kinematic bicycle (``metrics.pdm_sim.simulate``) from the ego status (B, E)
    (v_x, v_y, a_x, a_y first), sampled every 0.5 s; the candidates' own poses (:func:`future_poses`) without
    ego status. Detached, float32."""
    planned = future_poses(trajectories, max(steps, sim.NUM_WAYPOINTS))
    if ego_status is None:
        return planned[..., :steps, :]
    waypoints = planned[..., :sim.NUM_WAYPOINTS, :].double().cpu().numpy()
    status = ego_status.detach().double().cpu().numpy()
    per_step = int(round(sim.WAYPOINT_INTERVAL / sim.DT))
    origin = np.zeros(3)
    tracked = []
    for sample, state in zip(waypoints, status, strict=True):
        start = sim.initial_state(origin, state[0:2], state[2:4])
        states = sim.simulate(sim.interpolate_waypoints(sample, origin), start)  # (N, 41, 7)
        tracked.append(states[:, per_step::per_step, :3][:, :steps])
    return torch.from_numpy(np.stack(tracked)).float().to(trajectories.device)


def box_points(poses: Tensor) -> Tensor:
    """(..., P, 2) sample points of the ego's box (the PDM score's) at rear-axle poses (..., 3)."""
    shape = NAVSIM_EGO
    u = torch.linspace(-0.5, 0.5, BOX_SAMPLES, device=poses.device)
    along, across = torch.meshgrid(u * shape.length, u * shape.width, indexing="ij")
    along, across = along.reshape(-1) + shape.rear_axle_to_centre, across.reshape(-1)
    c, s = torch.cos(poses[..., 2:3]), torch.sin(poses[..., 2:3])
    return torch.stack([poses[..., 0:1] + c * along - s * across, poses[..., 1:2] + s * along + c * across], -1)


def pooled_cells(points: Tensor, spec: BevSpec, pool: int) -> tuple[Tensor, Tensor, Tensor]:
    """Row and column of ego-frame points (..., 2) in the raster pooled by ``pool``, and whether each is inside."""
    behind, _, right, _ = spec.extent
    height, width = spec.shape[0] // pool, spec.shape[1] // pool
    size = spec.cell * pool
    rows = torch.floor((points[..., 0] + behind) / size).long()
    cols = torch.floor((points[..., 1] + right) / size).long()
    inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    return rows.clamp(0, height - 1), cols.clamp(0, width - 1), inside


def footprints(trajectories: Tensor, spec: BevSpec, pool: int) -> Tensor:
    """(..., K, h, w) the share of the ego box's sample points in each pooled cell at each future step of
    candidates (..., T, 3)."""
    points = box_points(future_poses(trajectories, spec.steps - 1))  # (..., K, P, 2)
    rows, cols, inside = pooled_cells(points, spec, pool)
    height, width = spec.shape[0] // pool, spec.shape[1] // pool
    flat = torch.zeros(*points.shape[:-2], height * width, device=points.device)
    flat.scatter_add_(-1, rows * width + cols, inside.float() / points.shape[-2])
    return flat.reshape(*points.shape[:-2], height, width)


def step_safety(future: Tensor, trajectories: Tensor, spec: BevSpec, pool: int = 1,
                ego_status: Tensor | None = None) -> Tensor:
    """(..., K, 2) what a raster of the future (..., K, C, h, w) (logged, simulated or predicted; values in [0, 1])
    says of candidates (B, N, T, 3) at each future step: the share of the ego box's sample points on road users
    (the maximum of their layers) and off the drivable area. With ``ego_status`` (B, E) the box is where the ego
    would drive following each candidate (:func:`tracked_poses`), else at the candidate's own poses. Points outside
    the raster are unknown and not counted (a step with none inside reads 0)."""
    poses = tracked_poses(trajectories, ego_status, future.shape[-4]) if ego_status is not None else \
        future_poses(trajectories, future.shape[-4])
    points = box_points(poses)  # (..., K, P, 2)
    rows, cols, inside = pooled_cells(points, spec, pool)
    index = rows * future.shape[-1] + cols  # (..., K, P)
    flat = future.flatten(-2).float()  # (..., K, C, h*w)
    users = flat[..., USERS, :].amax(dim=-2)  # (..., K, h*w)
    count = inside.sum(-1).clamp_min(1)
    collision = (torch.gather(users, -1, index) * inside).sum(-1) / count
    off_road = ((1 - torch.gather(flat[..., DRIVABLE, :], -1, index)) * inside).sum(-1) / count
    return torch.stack([collision, off_road], dim=-1)


class BevWorldModel(nn.Module):
    """Scene queries and candidates -> the predicted BEV future of each candidate, and its safety reading."""

    def __init__(self, width: int, scene_queries: int, spec: BevSpec, pool: int, hidden: int = 32,
                 flow_steps: int = 5) -> None:
        """Args: width: D; scene_queries: Ns; spec: the raster; pool: cells pooled per side; hidden: the field's
        channels; flow_steps: K Euler steps."""
        super().__init__()
        self.spec, self.pool, self.flow_steps = spec, pool, flow_steps
        height, width_cells = spec.shape
        if height % pool or width_cells % pool:
            raise ValueError(f"model.bev_pool: {pool} does not divide the {height} x {width_cells} raster")
        self.cells = (height // pool, width_cells // pool)
        self.future = spec.steps - 1
        channels = len(CHANNELS)
        self.perception = nn.Sequential(nn.Linear(scene_queries * width, 512), nn.ReLU(),
                                        nn.Linear(512, channels * self.cells[0] * self.cells[1]))
        inputs = self.future * channels + channels + self.future + 1  # state, present, footprints, flow time
        self.scene_bias = nn.Linear(scene_queries * width, hidden)
        self.field_in = nn.Conv2d(inputs, hidden, 3, padding=1)
        self.field = nn.Sequential(nn.ReLU(), nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(),
                                   nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(),
                                   nn.Conv2d(hidden, self.future * channels, 1))
        # unfitted it predicts 0.5 everywhere, so every candidate reads alike and the choice is the score head's
        for last in (self.perception[-1], self.field[-1]):
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        self.requires_grad_(False)  # its stage alone fits it

    def present_logits(self, scene: Tensor) -> Tensor:
        """(B, C, h, w) the logits of the present raster from the scene queries (B, Ns, D), detached."""
        return self.perception(scene.detach().flatten(1).float()).reshape(-1, len(CHANNELS), *self.cells)

    def velocity(self, state: Tensor, s: Tensor, present: Tensor, footprints: Tensor, scene: Tensor) -> Tensor:
        """v_θ (R, K*C, h, w) at flow time s (R,) for R rollouts: state (R, K*C, h, w), present (R, C, h, w),
        footprints (R, K, h, w), scene (R, Ns, D)."""
        time = s.reshape(-1, 1, 1, 1).expand(-1, 1, *self.cells)
        hidden = self.field_in(torch.cat([state, present, footprints, time], dim=1))
        hidden = hidden + self.scene_bias(scene.detach().flatten(1).float())[:, :, None, None]
        return self.field(hidden)

    def rollout(self, scene: Tensor, trajectories: Tensor) -> tuple[Tensor, Tensor]:
        """The predicted future of every candidate and the flow's velocities.

        Args:
            scene: (B, Ns, D) scene queries.
            trajectories: (B, N, T, 3) candidates.
        Returns:
            future: (B, N, K, C, h, w) in [0, 1]; velocities: (flow_steps, B, N, K*C*h*w).
        """
        batch, modes = trajectories.shape[:2]
        present = torch.sigmoid(self.present_logits(scene))  # (B, C, h, w)
        repeat = lambda x: x[:, None].expand(-1, modes, *x.shape[1:]).reshape(batch * modes, *x.shape[1:])  # noqa: E731
        present_n, scene_n = repeat(present), repeat(scene)
        prints = footprints(trajectories, self.spec, self.pool).reshape(batch * modes, self.future, *self.cells)
        state = present_n.repeat(1, self.future, 1, 1)  # x0: the present at every future step
        velocities = []
        for k in range(self.flow_steps):
            s = torch.full((batch * modes,), k / self.flow_steps, device=state.device)
            v = self.velocity(state, s, present_n, prints, scene_n)
            velocities.append(v.reshape(batch, modes, -1))
            state = state + v / self.flow_steps
        future = state.clamp(0.0, 1.0).reshape(batch, modes, self.future, len(CHANNELS), *self.cells)
        return future, torch.stack(velocities)

    def safety(self, future: Tensor, trajectories: Tensor, ego_status: Tensor | None = None) -> Tensor:
        """(B, N, 2) collision and off-road readings of candidates (B, N, T, 3) on their predicted futures
        (B, N, K, C, h, w): :func:`step_safety` (tracked from the ego status when given), its maximum over the
        steps."""
        return step_safety(future, trajectories, self.spec, self.pool, ego_status).amax(dim=-2)

    def rate(self, scene: Tensor, trajectories: Tensor, ego_status: Tensor | None = None) -> dict[str, Tensor]:
        """Safe_n (B, N), its collision and off-road parts, and S_θ (B, N) of candidates (B, N, T, 3), each read
        where the ego would drive it from its status (B, E) when given."""
        future, velocities = self.rollout(scene, trajectories)
        reading = self.safety(future, trajectories, ego_status)
        return {"safe": reading.sum(-1), "collision": reading[..., 0], "off_road": reading[..., 1],
                "stability": stability(velocities, batch_dims=2)}

    def losses(self, scene: Tensor, bev: Tensor, gt: Tensor, generator: torch.Generator | None = None
               ) -> dict[str, Tensor]:
        """The fit's losses on a batch: ``present``, the binary cross-entropy of the present raster, and ``flow``,
        the rectified-flow regression toward the logged future under the logged trajectory.

        Args:
            scene: (B, Ns, D) the scene queries.
            bev: (B, K + 1, C, h, w) the logged pooled raster from t.
            gt: (B, T, 3) the logged trajectory.
            generator: draws the flow times.
        """
        logits = self.present_logits(scene)
        present_loss = nn.functional.binary_cross_entropy_with_logits(logits, bev[:, 0])
        present = torch.sigmoid(logits).detach()
        x0 = present.repeat(1, self.future, 1, 1)
        x1 = bev[:, 1:].flatten(1, 2)
        s = torch.rand(len(bev), generator=generator).to(bev.device)
        state = (1 - s[:, None, None, None]) * x0 + s[:, None, None, None] * x1
        v = self.velocity(state, s, present, footprints(gt[:, None], self.spec, self.pool)[:, 0], scene)
        return {"present": present_loss, "flow": (v - (x1 - x0)).pow(2).mean()}
