"""The synthetic world as a closed-loop simulator: its road users at 10 Hz around an ego that something else drives.

Two kinds of traffic (``dynflowdrive drive --traffic``):

- ``log``: the stored log replayed; nobody reacts to the ego, and the ego's red light is the one the logged
  expert had (its junction entry refused while the expert waited).
- ``reactive``: the scene's own simulation, re-run from its seed to the episode's first step (it reproduces the
  stored log there, which is checked), then stepped on with the ego taken out of the world's hands. Vehicles and
  pedestrians keep their behaviour (IDM, junction grants, crossings) and see the ego where it actually is: it is a
  road user in their corridors, it asks for and holds junction grants by its position on the route, and
  pedestrians wait for it. Its red light is the world's answer to its own request.

Frames: world x, y, metres, radians; the ego pose is its rear axle (x, y, yaw).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from dynflowdrive.config import WorldConfig
from dynflowdrive.data.synthetic.generate import MAX_ATTEMPTS, expert_violations, log_steps, scene_simulator
from dynflowdrive.data.synthetic.world.simulate import Simulator
from dynflowdrive.data.synthetic.world.traffic import EGO_CENTRE_AHEAD, PATH_SPACING, Vehicle
from dynflowdrive.errors import DatasetError

TrafficMode = Literal["reactive", "log"]
TRAFFIC_MODES: tuple[TrafficMode, ...] = ("reactive", "log")
REPRODUCTION_TOLERANCE = 1e-6  # metres and m/s: the re-run must meet the stored log at the first step


@dataclass(frozen=True)
class AgentFrame:
    """The road users of one 10 Hz step (the ego excluded).

    Attributes:
        boxes: (N, 9) x, y, z, length, width, height, yaw, vx, vy (``simulate.BOX_FIELDS``), z the box bottom.
        types: (N,) index into ``data.sample.AGENT_TYPES``.
        colours: (N, 3) uint8 as the cameras see them.
        tracks: (N,) track ids, stable over an episode.
    """

    boxes: np.ndarray
    types: np.ndarray
    colours: np.ndarray
    tracks: np.ndarray


class Traffic(Protocol):
    """The world around the ego during an episode."""

    def frame(self) -> AgentFrame:
        """The road users now."""

    def red_light(self) -> np.ndarray:
        """(2,) where the ego must stop while its junction entry is refused, NaN while it may go."""

    def advance(self, ego: np.ndarray) -> None:
        """Step every road user by 0.1 s with the ego at ``ego`` (x, y, yaw, speed, acceleration) now."""


class LogTraffic:
    """The stored log replayed from ``step`` on (tracks are the log's columns).

    Args:
        log: a scene's ``log.npz`` arrays.
        step: the 10 Hz index of the episode's first step.
    """

    def __init__(self, log: Mapping[str, np.ndarray], step: int) -> None:
        self.log, self.step = log, step

    def frame(self) -> AgentFrame:
        """The logged road users at the current step."""
        present = np.nonzero(self.log["present"][self.step])[0]
        return AgentFrame(self.log["boxes"][self.step, present].astype(np.float64), self.log["types"][present],
                          self.log["colours"][present], present.astype(np.int64))

    def red_light(self) -> np.ndarray:
        """The logged expert's red light at the current step."""
        return np.asarray(self.log["ego_red_light"][self.step], dtype=np.float64)

    def advance(self, ego: np.ndarray) -> None:
        """Move on one logged step; the log does not see the ego."""
        if self.step + 1 >= len(self.log["ego"]):
            raise IndexError(f"the log ends at step {len(self.log['ego']) - 1}")
        self.step += 1


@dataclass
class DrivenEgo(Vehicle):
    """The ego as the world's road users see it once the planner drives: its box is where the ego is, and ``s``
    is its rear axle's arc length along the route path (the junction and crosswalk logic read it)."""

    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def box(self) -> np.ndarray:
        """(x, y, yaw) of the box centre, as driven."""
        return self.centre.copy()


class ReactiveSimulator(Simulator):
    """The world's simulation with an ego that :meth:`take_over` hands to the caller."""

    driven = False

    def take_over(self) -> None:
        """From now on the ego moves only by :meth:`place_ego`; everything else keeps its behaviour."""
        ego = self.ego
        driven = DrivenEgo(ego.track, ego.path, ego.s, ego.v, ego.length, ego.width, ego.height, ego.colour,
                           is_ego=True, accel=ego.accel, headway=ego.headway, centre=ego.box())
        self.vehicles[self.vehicles.index(ego)] = driven
        self.ego, self.driven = driven, True

    def place_ego(self, ego: np.ndarray) -> None:
        """Put the driven ego at (x, y, yaw, speed, acceleration), rear axle."""
        x, y, yaw, speed, accel = (float(v) for v in ego[:5])
        self.ego.centre = np.array([x + EGO_CENTRE_AHEAD * np.cos(yaw), y + EGO_CENTRE_AHEAD * np.sin(yaw), yaw])
        self.ego.s = route_position(self.ego.path.points, np.array([x, y]), self.ego.s)
        self.ego.v, self.ego.accel = speed, accel

    def _drive(self, vh: Vehicle, gap: float, lead_v: float, v0: float) -> None:
        if not (self.driven and vh is self.ego):
            super()._drive(vh, gap, lead_v, v0)
            return
        self.ego_red_light = np.full(2, np.nan)
        self._stop_lines(vh)  # asks for (and holds) the junction grants; sets ego_red_light while refused


def route_position(points: np.ndarray, xy: np.ndarray, previous: float, behind: float = 10.0,
                   ahead: float = 30.0) -> float:
    """Arc length of ``xy`` projected on a path of points PATH_SPACING apart, searched near ``previous``.

    Args:
        points: (n, 2) the path.
        xy: (2,) the point.
        previous: its arc length a step before.
        behind: metres before ``previous`` the search starts.
        ahead: metres after ``previous`` it ends: a path that passes near itself is not jumped along.
    """
    first = max(int((previous - behind) / PATH_SPACING), 0)
    last = min(int((previous + ahead) / PATH_SPACING) + 2, len(points))
    window = points[first:last]
    if len(window) < 2:
        return previous
    start, segment = window[:-1], np.diff(window, axis=0)
    t = np.clip(((xy - start) * segment).sum(axis=1) / np.maximum((segment**2).sum(axis=1), 1e-12), 0.0, 1.0)
    distance = np.hypot(*(start + t[:, None] * segment - xy).T)
    i = int(np.argmin(distance))
    return (first + i + float(t[i])) * PATH_SPACING


class ReactiveTraffic:
    """The re-run simulation stepped on around the driven ego.

    Args:
        simulator: a :class:`ReactiveSimulator` at the episode's first step, its ego taken over.
        parked_colours: track -> the parked car's colour in the stored log (the world draws them after its run).
    """

    def __init__(self, simulator: ReactiveSimulator, parked_colours: Mapping[int, np.ndarray]) -> None:
        self.simulator, self.parked_colours = simulator, parked_colours

    def frame(self) -> AgentFrame:
        """The simulated road users now."""
        _, rows = self.simulator._snapshot()
        tracks = np.array(sorted(rows), dtype=np.int64)
        boxes = np.array([rows[t][0] for t in tracks], dtype=np.float64).reshape(-1, 9)
        types = np.array([rows[t][1] for t in tracks], dtype=np.int64)
        colours = [rows[t][2] if rows[t][2] is not None else self.parked_colours[t] for t in tracks]
        return AgentFrame(boxes, types, np.array(colours, dtype=np.uint8).reshape(-1, 3), tracks)

    def red_light(self) -> np.ndarray:
        """The world's answer to the ego's junction request of the last step."""
        return self.simulator.ego_red_light.copy()

    def advance(self, ego: np.ndarray) -> None:
        """Step the world by 0.1 s with the ego at ``ego``."""
        self.simulator.place_ego(ego)
        self.simulator.step()


ParkedColours = tuple[tuple[int, tuple[int, int, int]], ...]  # (track, RGB) per parked car


@functools.lru_cache(maxsize=256)
def kept_attempt(world: WorldConfig, seed: int, split: str, index: int) -> tuple[int, ParkedColours] | None:
    """The generation attempt of scene ``index`` that generation kept (the first whose expert drives cleanly) and
    its parked cars' colours (the world draws them after its run), or None when no attempt drives cleanly.

    Finding it re-runs whole scenes, the larger part of opening reactive traffic; it is cached per process, so
    the rows of a suite pay it once per scene.
    """
    for attempt in range(MAX_ATTEMPTS):
        road_map, simulator = scene_simulator(world, seed, split, index, attempt)
        log = simulator.run(log_steps(world))
        if expert_violations(log, road_map) == (0, 0):
            columns = {track: j for j, track in enumerate(simulator.tracks)}
            return attempt, tuple((track, tuple(int(c) for c in log.colours[columns[track]]))
                                  for track, _ in simulator.parked)
    return None


def reactive_traffic(world: WorldConfig, seed: int, split: str, index: int, step: int,
                     stored: Mapping[str, np.ndarray], where: str) -> ReactiveTraffic:
    """Re-run scene ``index`` of ``split`` to ``step`` and hand its ego over.

    The attempt that generation kept is found as generation found it (:func:`kept_attempt`), and the re-run must
    meet the stored log at ``step``.

    Raises:
        DatasetError: the re-run does not reproduce the stored log (a dataset of another version of the world).
    """
    kept = kept_attempt(world, seed, split, index)
    if kept is None:
        raise DatasetError(f"{where}: no attempt of this scene drives cleanly; the dataset is not this world's")
    attempt, colours = kept
    parked = {track: np.array(colour, dtype=np.uint8) for track, colour in colours}
    _, driven = scene_simulator(world, seed, split, index, attempt, ReactiveSimulator)
    driven.warm_up()
    for _ in range(step):
        driven.step()
    ego_row, _ = driven._snapshot()
    error = float(np.abs(ego_row[:4] - np.asarray(stored["ego"])[step, :4]).max())
    if error > REPRODUCTION_TOLERANCE:
        raise DatasetError(f"{where}: re-running the scene's traffic misses its stored log by {error:.3g} at step "
                           f"{step}; the dataset was generated by another version of the world (regenerate it)")
    driven.take_over()
    return ReactiveTraffic(driven, parked)
