"""Matplotlib drawing helpers shared by ``dynflowdrive inspect`` and ``dynflowdrive visualize``.

Bird's-eye views are drawn in the ego frame at t with x (forward) pointing up and y (left) pointing left:
the horizontal plot axis is y with its limits reversed, so every helper plots (y, x). Units are metres.
The helpers draw into a given ``Axes`` and hold no state; callers create the figure (``matplotlib.figure.Figure``
needs no pyplot and no display) and write it with :func:`save_png`.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dynflowdrive.data.sample import AGENT_TYPES
from dynflowdrive.data.synthetic.world.traffic import EGO_CENTRE_AHEAD, EGO_LENGTH, EGO_WIDTH
from dynflowdrive.geometry.planar import box_corners
from dynflowdrive.io.files import atomic_write_bytes

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

AGENT_COLOURS = ("tab:blue", "tab:red", "dimgray")  # per AGENT_TYPES entry
EGO_BOX = np.array([EGO_CENTRE_AHEAD, 0.0, EGO_LENGTH, EGO_WIDTH, 0.0])  # (x, y, length, width, yaw), rear axle at 0


def draw_drivable(ax: Axes, drivable: np.ndarray, cell_size: float) -> float:
    """The ego-centred drivable-area raster (row 0 the front, column 0 the left); returns its half extent in metres.

    Args:
        ax: where to draw.
        drivable: (X, Y) bool raster.
        cell_size: metres per cell.
    """
    from matplotlib.colors import ListedColormap

    half = drivable.shape[0] / 2 * cell_size
    ground = ListedColormap(["#e9e4d8", "#a9a9ad"])  # off-road, drivable
    ax.imshow(drivable, cmap=ground, vmin=0, vmax=1, extent=(half, -half, -half, half))
    return half


def draw_boxes(ax: Axes, boxes: np.ndarray, types: np.ndarray, mask: np.ndarray, alpha: float = 0.8,
               zorder: float = 2) -> None:
    """Road-user boxes filled in the colour of their type.

    Args:
        ax: where to draw.
        boxes: (A, 5) x, y, length, width, yaw in the ego frame.
        types: (A,) index into AGENT_TYPES.
        mask: (A,) True for the boxes to draw.
        alpha: fill opacity (faded for future ghosts).
        zorder: matplotlib drawing order.
    """
    from matplotlib.patches import Polygon as PolygonPatch

    for box, kind, ok in zip(boxes, types, mask, strict=True):
        if ok:
            corners = box_corners(np.asarray(box, np.float64))  # (4, 2) as (x, y)
            ax.add_patch(PolygonPatch(corners[:, ::-1], closed=True, color=AGENT_COLOURS[int(kind)], alpha=alpha,
                                      zorder=zorder))


def draw_ego(ax: Axes) -> None:
    """The ego car, black, at the origin."""
    from matplotlib.patches import Polygon as PolygonPatch

    ax.add_patch(PolygonPatch(box_corners(EGO_BOX)[:, ::-1], closed=True, color="black", zorder=4))


def draw_path(ax: Axes, xy: np.ndarray, *style, **kwargs):
    """A polyline of (n, 2) ego-frame points (x, y); ``style`` and ``kwargs`` go to ``Axes.plot``. Returns its line."""
    xy = np.asarray(xy)
    return ax.plot(xy[:, 1], xy[:, 0], *style, **kwargs)[0]


def agent_handles() -> list:
    """Legend entries of the road-user types."""
    from matplotlib.patches import Patch

    return [Patch(color=AGENT_COLOURS[i], label=AGENT_TYPES[i]) for i in range(len(AGENT_TYPES))]


def set_bev_axes(ax: Axes, half: float) -> None:
    """Limits (x up, y left) of a square view of ``half`` metres around the ego, and axis labels."""
    ax.set_xlim(half, -half)
    ax.set_ylim(-half, half)
    ax.set_xlabel("y (left), m")
    ax.set_ylabel("x (forward), m")


def save_png(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Write ``fig`` as a PNG atomically (temporary file, then rename); returns the path."""
    from dynflowdrive import __version__

    buffer = io.BytesIO()  # the Software chunk records its kind, a figure (dynflowdrive.io.kinds.file_kind)
    fig.savefig(buffer, format="png", dpi=dpi, metadata={"Software": f"dynflowdrive {__version__}"})
    atomic_write_bytes(Path(path), buffer.getvalue())
    return Path(path)
