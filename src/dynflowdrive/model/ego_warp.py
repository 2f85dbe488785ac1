"""The latent grid as the cameras would see it from another ego pose: an ego-motion warp of z_w(t).

``world_model.ego_warp`` (beyond the paper, for ``features: grid``). How a trajectory changes what the cameras see
at t + delta is mostly geometry: turning shifts every view sideways, driving forward pulls the ground towards the
car. A learned field has to discover that from a few alternatives per key frame, and at scale trunk it found 16 %
of the effect's size (docs/world_model.md). The warp supplies it: each cell of the grid at the pose the trajectory
reaches at t + delta is traced back to where the cameras at t saw the same point, and the grid at t is sampled
there. The flow's rollout then starts from the warped grid and the field learns what the warp misses (the other
road users' motion, what comes into view), as BEV planners align the previous frame's features by ego motion.
``world_model.warp_source: latent`` warps the VAE latent at its own (cached) resolution and pools the result to
the grid, which keeps what moves within a cell. ``warp_source: pixels`` warps the cameras themselves, every pixel
a cell (:meth:`EgoMotionWarp.warp_images`), and the world features encode and read the warped frames again
(:class:`PixelSource`): the VAE latent of a moved camera is not the moved latent, and a change of speed shows in
the former (docs/world_model.md "A warp of the pixels").

A cell's ray below the horizon hits the ground (z = 0) at most ``MAX_GROUND`` metres away; a ray above it, or
further, is a direction at infinity, which only the ego's turn moves. The point is projected into every camera
at t; the cell's own camera gives the sample if it sees the point, else the camera that sees it nearest its
image centre, bilinear over its grid with the border cells repeated. A point that no camera at t sees keeps the
cell's own value.

``world_model.warp_depth: learned`` corrects that flat world where it is wrong (another car is nearer than the ground
behind it, and grows as the ego approaches): a linear head reads each cell of the source at t and adds an inverse
depth to the cell's flat-world one (1 / ground distance, 0 at infinity). A cell's point is then the homogeneous
(rho * origin + direction, rho), which is the ground point or the direction at infinity when rho is the flat-world
inverse depth. The head starts at zero (the flat-world warp) and learns through the bilinear sampling, from the
flow's loss toward the futures of the trajectories; it reads the cell at t with the same index as the cell at the
new pose, which is the first-order guess of what that cell sees.

Dimensions: R rows (sample-modes), V views, r x c cells per view, Ns = V*r*c tokens, D the latent width, S
sub-points per cell.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor, nn

from dynflowdrive.geometry.cameras import NEAR_PLANE, CameraRig, back_project

MAX_GROUND = 60.0  # metres: a ground point further than this is treated as a direction at infinity
PIXEL_CHUNK = 8  # rows (sample-modes) of camera frames warped at a time: a row of 6 views is 43,008 rays


@dataclasses.dataclass(frozen=True)
class PixelSource:
    """What ``warp_source: pixels`` warps: the cameras at t, and how the world features read warped frames.

    Attributes:
        images: (B, V, 3, H, W) uint8 the cameras at t.
        encode: frames (N, V, 3, H, W) uint8 -> their world latent (N, Ns, D), read as z_w(t) is; no gradient.
    """

    images: Tensor
    encode: Callable[[Tensor], Tensor]


@dataclasses.dataclass(frozen=True)
class _Trace:
    """The rays of one grid at the pose t + delta, P sub-points, and the cameras at t."""

    points: Tensor  # (P, 4) the flat world's homogeneous points: w = 1 a ground point, w = 0 a direction
    origins: Tensor  # (P, 3) the camera centre of each ray, ego frame
    directions: Tensor  # (P, 3) each ray's direction at unit camera depth
    inverse: Tensor  # (P,) the flat world's inverse depth: 1 / the ground distance, 0 at infinity
    ego_to_camera: Tensor  # (V, 4, 4)
    intrinsics: Tensor  # (V, 3, 3)
    own_view: Tensor  # (P, V) one-hot: each sub-point's own camera


class EgoMotionWarp(nn.Module):
    """A latent grid (R, V*r*c, D) and the ego pose at t + delta (R, 3) -> the grid seen from that pose.

    The rays of a grid are traced once per grid size and device (a module holds no weights), so one warp serves
    the world latent's cells and the finer VAE latent alike (``world_model.warp_source``).
    """

    def __init__(self, rig: CameraRig, subpoints: int = 1, depth_width: int = 0) -> None:
        """Keep the cameras.

        Args:
            rig: the cameras (the same rig at t and at t + delta).
            subpoints: S = subpoints^2 rays per cell, averaged, so that a cell samples its whole area; 1 (one ray
                through the cell's centre) makes the warp to the pose at t exactly the identity.
            depth_width: D of the grids warped, for a learned inverse depth per cell (``warp_depth: learned``);
                0 keeps the flat world and no weights.
        """
        super().__init__()
        self.rig, self.views, self.subpoints = rig, len(rig.names), subpoints ** 2
        self._side = subpoints
        self._traced: dict[tuple[int, int, str], _Trace] = {}
        self.depth = nn.Linear(depth_width, 1) if depth_width else None
        if self.depth is not None:  # the flat-world warp at the start
            nn.init.zeros_(self.depth.weight)
            nn.init.zeros_(self.depth.bias)

    def _trace(self, grid: tuple[int, int], device: torch.device) -> _Trace:
        """Every sub-point of ``grid`` in the ego frame at t + delta, and the cameras (:class:`_Trace`)."""
        key = (*grid, str(device))
        if key not in self._traced:
            rig, (rows, columns), side = self.rig, grid, self._side
            offsets = (np.arange(side) + 0.5) / side  # within a cell, in cell units
            u = (np.arange(columns)[:, None] + offsets).reshape(-1) * rig.width / columns  # (c*side,)
            v = (np.arange(rows)[:, None] + offsets).reshape(-1) * rig.height / rows  # (r*side,)
            uu, vv = np.meshgrid(u, v)  # (r*side, c*side)
            # view-major, then cell row, cell column, then the sub-points of the cell
            uv = np.stack([uu, vv], -1).reshape(rows, side, columns, side, 2).transpose(0, 2, 1, 3, 4)
            uv = np.broadcast_to(uv.reshape(1, -1, 2), (self.views, rows * columns * side ** 2, 2))
            origins, directions = back_project(rig, uv)  # (V, 3), (V, N, 3)
            origins = np.broadcast_to(origins[:, None], directions.shape)
            down = directions[..., 2] < 0
            with np.errstate(divide="ignore"):
                reach = np.where(down, -origins[..., 2] / np.where(down, directions[..., 2], -1.0), np.inf)
            ground = down & (np.linalg.norm(directions[..., :2], axis=-1) * reach <= MAX_GROUND)
            point = np.where(ground[..., None], origins + np.where(ground, reach, 0.0)[..., None] * directions,
                             directions)  # a ground point (w = 1) or a direction (w = 0)
            homogeneous = np.concatenate([point, ground[..., None].astype(np.float64)], -1).reshape(-1, 4)
            inverse = np.where(ground, 1.0 / np.where(ground, reach, 1.0), 0.0).reshape(-1)
            own = torch.arange(self.views).repeat_interleave(rows * columns * self.subpoints)  # (P,)
            self._traced[key] = _Trace(*(torch.as_tensor(np.ascontiguousarray(a)).float().to(device) for a in (
                homogeneous, origins.reshape(-1, 3), directions.reshape(-1, 3), inverse,
                np.linalg.inv(rig.extrinsics.astype(np.float64)), rig.intrinsics.astype(np.float64))),
                nn.functional.one_hot(own, self.views).float().to(device))
        return self._traced[key]

    def sources(self, poses: Tensor, grid: tuple[int, int], inverse_depth: Tensor | None = None
                ) -> tuple[Tensor, Tensor, Tensor]:
        """Where the cameras at t see every sub-point of ``grid`` at ``poses``.

        Args:
            poses: (R, 3) x, y (metres) and yaw (radians) of the ego at t + delta in the ego frame at t.
            grid: (rows, columns) cells per view.
            inverse_depth: (R, P) 1 / the distance along each sub-point's ray (per unit of camera depth), 0 a
                direction at infinity; None the flat world (:meth:`inverse_depth`).
        Returns:
            view: (R, P) the camera at t that samples each of the P = Ns*S sub-points: its own camera if that sees
                it, else the one that sees it nearest its image centre;
            cell: (R, P, 2) continuous cell coordinates (column, row) in that camera's grid, cell centres at
                integers;
            seen: (R, P) whether any camera at t sees the sub-point.
        """
        trace = self._trace(grid, poses.device)
        cos, sin = poses[:, 2].cos(), poses[:, 2].sin()  # (R,)
        zero, one = torch.zeros_like(cos), torch.ones_like(cos)
        pose = torch.stack([torch.stack([cos, -sin, zero, poses[:, 0]], -1),
                            torch.stack([sin, cos, zero, poses[:, 1]], -1),
                            torch.stack([zero, zero, one, zero], -1),
                            torch.stack([zero, zero, zero, one], -1)], 1)  # (R, 4, 4) ego(t+delta) -> ego(t)
        if inverse_depth is None:
            at_t = torch.einsum("rij,pj->rpi", pose, trace.points)  # (R, P, 4)
        else:  # (rho * origin + direction, rho): the same point as (origin + direction / rho, 1)
            rho = inverse_depth[..., None]  # (R, P, 1)
            points = torch.cat([rho * trace.origins + trace.directions, rho], -1)  # (R, P, 4)
            at_t = torch.einsum("rij,rpj->rpi", pose, points)
        camera = torch.einsum("vij,rpj->rpvi", trace.ego_to_camera, at_t)[..., :3]  # (R, P, V, 3), times rho
        depth = camera[..., 2]
        # in front of the near plane (in units of w, 1 or rho); a direction (w = 0) only needs to face the camera
        w = at_t[..., 3:]  # (R, P, 1)
        near = torch.where(w > 0, NEAR_PLANE * w, 1e-6)
        pixels = torch.einsum("vij,rpvj->rpvi", trace.intrinsics, camera)
        uv = pixels[..., :2] / pixels[..., 2:].clamp_min(1e-6)  # (R, P, V, 2)
        height, width = self.rig.height, self.rig.width
        inside = ((depth > near) & (uv[..., 0] >= 0) & (uv[..., 0] < width) & (uv[..., 1] >= 0)
                  & (uv[..., 1] < height))
        off_centre = (uv[..., 0] / width - 0.5).abs() - trace.own_view  # (R, P, V): the cell's own camera first
        view = off_centre.masked_fill(~inside, float("inf")).argmin(-1)  # (R, P)
        chosen = uv.gather(2, view[..., None, None].expand(-1, -1, 1, 2))[:, :, 0]  # (R, P, 2)
        rows, columns = grid
        cell = chosen / chosen.new_tensor([width / columns, height / rows]) - 0.5
        return view, cell, inside.any(-1)

    def flat_inverse_depth(self, grid: tuple[int, int], device: torch.device | str = "cpu") -> Tensor:
        """(P,) each sub-point's inverse depth in the flat world: 1 / its ground distance, 0 at infinity."""
        return self._trace(grid, torch.device(device)).inverse

    def inverse_depth(self, z: Tensor, grid: tuple[int, int]) -> Tensor | None:
        """Each sub-point's inverse depth (R, P): the flat world's plus what the head reads in its cell of z
        (R, Ns, D), at least 0; None without a head (the flat world, exactly as traced)."""
        if self.depth is None:
            return None
        flat = self.flat_inverse_depth(grid, z.device)  # (P,)
        learned = self.depth_offset(z).repeat_interleave(self.subpoints, dim=1)  # (R, P)
        return (flat + learned).clamp_min(0.0)

    def depth_offset(self, z: Tensor) -> Tensor:
        """What the head adds to the flat world's inverse depth in each cell of z (..., D): (...), 1/m, before the
        clamp at 0."""
        return self.depth(z.float()).squeeze(-1)

    def warp_images(self, images: Tensor, poses: Tensor, inverse_depth: Tensor | None = None) -> Tensor:
        """The cameras at t (R, V, 3, H, W) uint8 as the flat world looks from ``poses`` (R, 3): every pixel a cell
        of the warp (``warp_source: pixels``), rounded back to uint8; PIXEL_CHUNK rows at a time. ``inverse_depth``
        (R, V*H*W), if given, replaces the flat world's (:meth:`forward`)."""
        if self.depth is not None and inverse_depth is None:
            raise ValueError("a warp of the pixels has no learned depth (its head reads latent cells): give one")
        rows, views, _, height, width = images.shape
        if (views, height, width) != (self.views, self.rig.height, self.rig.width):
            raise ValueError(f"warp_images needs ({self.views}, 3, {self.rig.height}, {self.rig.width}) frames per "
                             f"row (the rig's), got {tuple(images.shape[1:])}")
        out = torch.empty_like(images)
        for first in range(0, rows, PIXEL_CHUNK):
            chunk = images[first:first + PIXEL_CHUNK]
            pixels = chunk.permute(0, 1, 3, 4, 2).flatten(1, 3).float()  # (r, V*H*W, 3)
            depth = None if inverse_depth is None else inverse_depth[first:first + PIXEL_CHUNK]
            warped = self(pixels, poses[first:first + PIXEL_CHUNK], (height, width), depth)
            frames = warped.unflatten(1, (views, height, width)).permute(0, 1, 4, 2, 3)
            out[first:first + PIXEL_CHUNK] = frames.round().clamp(0, 255).to(images.dtype)
        return out

    def forward(self, z: Tensor, poses: Tensor, grid: tuple[int, int], inverse_depth: Tensor | None = None) -> Tensor:
        """The grid z (R, Ns, D), view-major then row-major, as seen from ``poses`` (R, 3); differentiable in z.

        Args:
            z: (R, Ns, D) the latent grid at t, Ns = V * rows * columns.
            poses: (R, 3) the ego pose at t + delta in the ego frame at t.
            grid: (rows, columns) cells per view.
            inverse_depth: (R, P) a given inverse depth per sub-point (:meth:`sources`) instead of the flat or
                learned one (a measurement with the world's true depth, ``research/depth_oracle.py``).
        Returns:
            (R, Ns, D): each cell the mean of its sub-points' bilinear samples of z; a sub-point that no camera
            sees takes the cell's own value.
        """
        rows, columns = grid
        count, width = z.shape[0], z.shape[2]
        if z.shape[1] != self.views * rows * columns:
            raise ValueError(f"ego_warp needs Ns = {self.views} views x {rows} x {columns} cells, got {z.shape[1]}")
        depth = self.inverse_depth(z, grid) if inverse_depth is None else inverse_depth
        view, cell, seen = self.sources(poses.float(), grid, depth)
        low = cell.floor()
        fraction = (cell - low).to(z.dtype)  # (R, P, 2)
        samples = z.new_zeros(count, view.shape[1], width)
        for dc, dr in ((0, 0), (1, 0), (0, 1), (1, 1)):
            column = (low[..., 0] + dc).clamp(0, columns - 1).long()
            row = (low[..., 1] + dr).clamp(0, rows - 1).long()
            weight = (fraction[..., 0] if dc else 1 - fraction[..., 0]) * (fraction[..., 1] if dr else
                                                                              1 - fraction[..., 1])
            index = (view * rows + row) * columns + column  # (R, P)
            samples = samples + weight[..., None] * z.gather(1, index[..., None].expand(-1, -1, width))
        own = z.repeat_interleave(self.subpoints, dim=1)  # (R, P, D)
        samples = torch.where(seen[..., None], samples, own)
        return samples.unflatten(1, (-1, self.subpoints)).mean(2)
