"""An episode of ``dynflowdrive drive`` as an animated GIF: the bird's-eye view with the road users and the plan
beside the front camera, one frame per plan (0.5 s, played in real time)."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import shapely

from dynflowdrive.data.sample import TURN_LEFT, TURN_RIGHT
from dynflowdrive.geometry import planar as geo
from dynflowdrive.io.files import atomic_write_bytes
from dynflowdrive.viz.plotting import agent_handles, draw_boxes, draw_ego, draw_path, set_bev_axes

COMMANDS = {TURN_RIGHT: "right", TURN_LEFT: "left"}
VIEW_HALF = 35.0  # metres around the ego
GIF_COLOURS = 64


def _frame(drivable: Sequence[shapely.Geometry], state: np.ndarray, frame, plan: np.ndarray, expert: np.ndarray,
           camera: np.ndarray, title: str) -> np.ndarray:
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon as PolygonPatch

    fig = Figure(figsize=(8.4, 4.2), dpi=72, layout="constrained")
    bev, cam = fig.subplots(1, 2, width_ratios=(1, 1.3))
    pose = state[:3]
    reach = 2 * VIEW_HALF
    near = shapely.box(pose[0] - reach, pose[1] - reach, pose[0] + reach, pose[1] + reach)
    for polygon in drivable:
        if not polygon.intersects(near):
            continue
        for part in getattr(polygon, "geoms", [polygon]):
            ring = geo.to_frame(np.asarray(part.exterior.coords), pose)
            bev.add_patch(PolygonPatch(ring[:, ::-1], closed=True, color="#c9c9cc", zorder=0))
    boxes = np.zeros((len(frame.boxes), 5))
    boxes[:, :2] = geo.to_frame(frame.boxes[:, :2], pose) if len(frame.boxes) else 0.0
    boxes[:, 2:4] = frame.boxes[:, 3:5]
    boxes[:, 4] = frame.boxes[:, 6] - pose[2]
    draw_boxes(bev, boxes, frame.types, np.ones(len(boxes), bool))
    draw_ego(bev)
    draw_path(bev, geo.to_frame(expert[:, :2], pose), "--", color="tab:green", lw=1, label="logged expert")
    draw_path(bev, np.vstack([[0.0, 0.0], geo.to_frame(plan[:, :2], pose)]), "-o", color="tab:orange", ms=3,
              lw=2, label="plan")
    set_bev_axes(bev, VIEW_HALF)
    bev.set_aspect("equal")
    bev.set_facecolor("#e9e4d8")
    bev.legend(handles=[*agent_handles(), *bev.get_lines()], loc="lower left", fontsize=6)
    cam.imshow(np.transpose(camera, (1, 2, 0)))
    cam.set_axis_off()
    cam.set_title("front camera", fontsize=9)
    fig.suptitle(title, fontsize=9)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    from PIL import Image

    return np.asarray(Image.open(buffer).convert("RGB"))


def write_episode_gif(path: str | Path, drivable: Sequence[shapely.Geometry], episode, front: int,
                      label: str) -> Path:
    """Write one recorded episode (``evaluation.drive.Episode`` with ``record``) as a GIF, atomically.

    Args:
        path: the .gif file.
        drivable: the scene's drivable polygons.
        episode: the episode.
        front: the index of the front camera.
        label: planner and traffic, for the title.
    """
    from PIL import Image

    from dynflowdrive import __version__

    events = {round(e["time"], 1): e for e in episode.events}
    images = []
    for shot in episode.recording:
        k = shot["step"]
        state = episode.states[k]
        seen = [e for t, e in events.items() if t <= k * 0.1 + 0.5]
        status = "; ".join(f"{e['kind']} at {e['time']:.1f} s" for e in seen) or "no infraction"
        title = (f"{episode.scene}  {label}  t = {k * 0.1:4.1f} s  v = {state[3]:4.1f} m/s  command "
                 f"{COMMANDS.get(shot['command'], 'straight')}  |  {status}")
        expert = episode.expert[k : k + 31]
        rgb = Image.fromarray(_frame(drivable, state, episode.frames[k], shot["plan"], expert, shot["camera"][front],
                                     title))
        # a palette of its own per frame (octree keeps the few plan and agent colours), undithered: small files
        images.append(rgb.quantize(colors=GIF_COLOURS, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE))
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=500, loop=0,
                   optimize=True, comment=f"dynflowdrive {__version__}".encode())
    atomic_write_bytes(Path(path), buffer.getvalue())
    return Path(path)
