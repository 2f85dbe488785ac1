"""Time the surround-view renderer and the LiDAR BEV on a busy synthetic frame (one core).

Usage: ``python bench/bench_render.py [--frames 200] [--png render_check.png]``. Prints the LiDAR
time, then ms/frame of 6 cameras at 64x112 with supersample 1 and 2 (the target figure, last).
"""

from __future__ import annotations

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from dynflowdrive.data.synthetic.lidar import lidar_bev  # noqa: E402
from dynflowdrive.data.synthetic.renderer import (  # noqa: E402
    CROSSWALK,
    JUNCTION,
    MARKING_WHITE,
    MARKING_YELLOW,
    ROAD,
    SHOULDER,
    SIDEWALK,
    GroundRaster,
    Renderer,
)
from dynflowdrive.geometry.cameras import make_rig, tile_views  # noqa: E402

RESOLUTION = 0.1  # metres per cell of the 2000 x 2000 raster (200 m square centred on the world origin)


def make_scene(seed: int = 0, num_boxes: int = 30) -> tuple[GroundRaster, np.ndarray, np.ndarray, np.ndarray]:
    """A four-way junction at the world origin with markings, crosswalks, cars and pedestrians.

    Args:
        seed: random seed of the road users.
        num_boxes: number of boxes (about one in five is a pedestrian).
    Returns:
        ground: the raster; boxes: (N, 7) world boxes; colours: (N, 3) uint8; kerbs: (S, 2, 2) road edges.
    """
    rng = np.random.default_rng(seed)
    size = 2000
    coords = (np.arange(size) + 0.5) * RESOLUTION - 100.0  # cell centres, world metres
    x, y = np.meshgrid(coords, coords)  # row index grows with y, column with x
    classes = np.zeros((size, size), np.uint8)
    half_road, shoulder, walk = 7.0, 1.0, 3.0
    for across in (y, x):  # the east-west road, then the north-south road
        dist = np.abs(across)
        classes[(dist < half_road + shoulder + walk) & (classes == 0)] = SIDEWALK
        classes[(dist < half_road + shoulder) & (classes != ROAD)] = SHOULDER
        classes[dist < half_road] = ROAD
    junction = (np.abs(x) < half_road) & (np.abs(y) < half_road)
    for across, along in ((y, x), (x, y)):
        outside = (np.abs(along) > half_road + shoulder + walk) & (np.abs(across) < half_road)
        dashes = (np.abs(np.abs(across) - 3.5) < 0.08) & ((along % 6.0) < 3.0)
        classes[outside & (np.abs(across) < 0.12)] = MARKING_YELLOW
        classes[outside & dashes] = MARKING_WHITE
        classes[outside & (np.abs(across) > half_road - 0.25)] = MARKING_WHITE
        zebra = (np.abs(np.abs(along) - 9.5) < 1.5) & (np.abs(across) < half_road) & ((across % 1.2) < 0.6)
        classes[zebra] = CROSSWALK
    classes[junction] = JUNCTION
    ground = GroundRaster(classes, (-100.0, -100.0), RESOLUTION)

    boxes = []
    for _ in range(num_boxes):
        if rng.random() < 0.2:  # pedestrian on a sidewalk
            along, side = rng.uniform(-60, 60), rng.choice([-1, 1]) * rng.uniform(8.5, 10.5)
            size_lwh = (0.6, 0.6, rng.uniform(1.6, 1.9))
        else:  # car in a lane
            along, side = rng.uniform(-70, 70), rng.choice([-5.25, -1.75, 1.75, 5.25]) + rng.normal(0, 0.2)
            size_lwh = (rng.uniform(4.0, 5.0), rng.uniform(1.8, 2.0), rng.uniform(1.4, 1.8))
        heading = (0.0 if side < 0 else np.pi) + rng.normal(0, 0.05)
        if rng.random() < 0.5:
            pos, heading = (side, along), heading + np.pi / 2
        else:
            pos = (along, side)
        if abs(pos[1] + 1.75) < 2.5 and -28.0 < pos[0] < -10.0:  # keep the ego's path (see ``pose``) free
            pos = (pos[0] + 40.0, pos[1])
        boxes.append((*pos, 0.0, *size_lwh, heading))
    # a lead car about 10 m ahead of the ego and one alongside it in the next lane
    boxes[:2] = [(-8.0, -1.75, 0.0, 4.6, 1.9, 1.5, 0.0), (-18.5, -5.25, 0.0, 4.8, 1.9, 1.6, 0.02)]
    colours = rng.integers(40, 230, (num_boxes, 3)).astype(np.uint8)
    edge = half_road + shoulder
    kerbs = []
    for sign in (-1, 1):
        for a, b in ((-100.0, -edge), (edge, 100.0)):
            kerbs += [((a, sign * edge), (b, sign * edge)), ((sign * edge, a), (sign * edge, b))]
    return ground, np.array(boxes), colours, np.array(kerbs)


def time_frames(fn, frames: int) -> tuple[float, float]:
    """Median wall-clock and CPU ms per call of ``fn(frame_index)`` over ``frames`` calls after a warm-up."""
    for k in range(5):
        fn(k)
    wall, cpu = [], []
    for k in range(frames):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn(k)
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return 1000 * float(np.median(wall)), 1000 * float(np.median(cpu))


def main() -> None:
    """Run the benchmark."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--png", default="", help="also save a tiled render of the scene here")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    ground, boxes, colours, kerbs = make_scene()
    rig = make_rig("nuscenes", 64, 112)

    def pose(k: int) -> np.ndarray:
        return np.array([-20.0 + 0.05 * (k % 40), -1.75, 0.02 * np.sin(k)])

    wall, cpu = time_frames(lambda k: lidar_bev(pose(k), boxes, kerbs), args.frames // 4)
    print(f"lidar_bev 128x128 (cpu {cpu:.2f} ms): {wall:.2f} ms/frame")
    for supersample in (1, 2):
        renderer = Renderer(rig, supersample=supersample)
        wall, cpu = time_frames(lambda k, r=renderer: r.render(ground, pose(k), boxes, colours), args.frames)
        if args.png and supersample == 2:
            tiled = tile_views(renderer.render(ground, pose(0), boxes, colours), rig.names)
            cv2.imwrite(
                args.png, cv2.resize(tiled[..., ::-1], None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
            )
        print(
            f"render 6 x 64x112, 30 boxes, supersample {supersample} (cpu {cpu:.2f} ms): {wall:.2f} ms/frame"
        )


if __name__ == "__main__":
    main()
