"""Simulate one scene's traffic at 10 Hz and log every road user (see traffic.py for the behaviour)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapely.geometry import Polygon

from dynflowdrive.data.sample import PARKED, PEDESTRIAN, VEHICLE
from dynflowdrive.data.synthetic.world.roads import SIDEWALK, RoadMap
from dynflowdrive.data.synthetic.world.traffic import (
    EGO_ACCEL,
    EGO_HEIGHT,
    EGO_JERK,
    EGO_LENGTH,
    EGO_WIDTH,
    LATERAL_ACCEL,
    PATH_SPACING,
    Path,
    Pedestrian,
    Vehicle,
    _idm,
    make_path,
)
from dynflowdrive.geometry import planar as geo

WARMUP_SECONDS = 5.0
EGO_START_S = 30.0
WINDOW_POINTS = 80  # path points (metres) each vehicle looks at, from its rear bumper on
BOX_FIELDS = ("x", "y", "z", "length", "width", "height", "yaw", "vx", "vy")


@dataclass
class SceneLog:
    """Every road user of a scene at every simulation step (S steps, M tracks).

    Attributes:
        ego: (S, 7) rear-axle x, y, yaw, speed, acceleration, yaw rate, curvature (world frame).
        ego_s: (S,) arc length of the rear axle along the route path.
        boxes: (S, M, 9) see BOX_FIELDS; z is the box bottom.
        present: (S, M) whether the track exists at that step.
        types: (M,) index into AGENT_TYPES.
        colours: (M, 3) uint8 base colour.
        route: (n, 2) the ego's path centreline.
        ego_red_light: (S, 2) where the ego's stop line lies while its junction entry is not granted
            (the junction's "red light" for the ego), NaN while it is free to go.
    """

    ego: np.ndarray
    ego_s: np.ndarray
    boxes: np.ndarray
    present: np.ndarray
    types: np.ndarray
    colours: np.ndarray
    route: np.ndarray
    ego_red_light: np.ndarray


def _random_colour(rng: np.random.Generator) -> np.ndarray:
    palette = np.array([[200, 200, 205], [40, 40, 45], [160, 30, 30], [30, 60, 150], [230, 230, 230],
                        [120, 120, 125], [200, 160, 40], [40, 110, 60], [90, 50, 30], [150, 170, 190]])
    return np.clip(palette[rng.integers(len(palette))] + rng.integers(-15, 16, 3), 0, 255).astype(np.uint8)


class Simulator:
    """Steps the scene; ``run`` returns the log of the recorded span."""

    def __init__(self, rng: np.random.Generator, road_map: RoadMap, dt: float, density: float,
                 peds_per_crosswalk: float):
        self.rng, self.map, self.dt, self.density = rng, road_map, dt, density
        self.time = 0.0
        self.next_track = 0
        self.cw_polygons = [Polygon(c.polygon) for c in road_map.crosswalks]
        self.crossing: list[list[Pedestrian]] = [[] for _ in road_map.crosswalks]
        # junction -> {track: connector lane} of vehicles allowed through, and {track: (since, connector)}
        self.grants: dict[int, dict[int, int]] = {}
        self.ego_red_light = np.full(2, np.nan)  # the ego's stop line while its junction entry is refused
        self.waiting: dict[int, dict[int, tuple[float, int]]] = {}
        self._conflicts: dict[tuple[int, int], bool] = {}
        self.vehicles: list[Vehicle] = []
        self.pedestrians: list[Pedestrian] = []
        self.active_lanes = self._lanes_near_route(road_map, radius=90.0)
        self.entry_lanes = [i for i in self.active_lanes
                            if road_map.lanes[i].junction < 0 and not road_map.lanes[i].predecessors]
        self._path_cache: dict[tuple, Path] = {}
        route_path = make_path(road_map, road_map.route_lanes, self.cw_polygons)
        limit = float(road_map.lanes[road_map.route_lanes[0]].speed_limit)
        self.ego = Vehicle(self._track(), route_path, EGO_START_S, limit * rng.uniform(0.3, 0.9),
                           EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT, np.array([255, 255, 255], np.uint8), is_ego=True,
                           headway=1.6)
        self.vehicles.append(self.ego)
        self.parked = [(self._track(), p) for p in road_map.parked]
        self._place_initial_traffic()
        self._place_pedestrians(peds_per_crosswalk)

    # ---------------------------------------------------------------- spawning
    @staticmethod
    def _lanes_near_route(road_map: RoadMap, radius: float) -> list[int]:
        """Lanes that come within ``radius`` of the ego route: traffic farther away is never seen."""
        route = road_map.route()[::4]
        near = []
        for lane in road_map.lanes:
            d2 = ((lane.centreline[::4, None, :] - route[None]) ** 2).sum(-1)
            if d2.min() < radius**2:
                near.append(lane.id)
        return near

    def _track(self) -> int:
        self.next_track += 1
        return self.next_track - 1

    def _random_path(self, lane_id: int) -> Path:
        chain = [lane_id]
        while self.map.lanes[chain[-1]].successors:
            options = self.map.lanes[chain[-1]].successors
            chain.append(options[self.rng.integers(len(options))])
        key = tuple(chain)
        if key not in self._path_cache:
            self._path_cache[key] = make_path(self.map, chain, self.cw_polygons)
        return self._path_cache[key]

    def _new_vehicle(self, lane_id: int, s: float, v: float) -> Vehicle:
        rng = self.rng
        length = rng.uniform(4.0, 5.2) if rng.random() < 0.85 else rng.uniform(6.0, 9.0)
        width = rng.uniform(1.75, 2.0) if length < 5.5 else rng.uniform(2.2, 2.5)
        height = rng.uniform(1.4, 1.8) if length < 5.5 else rng.uniform(2.4, 3.2)
        return Vehicle(self._track(), self._random_path(lane_id), s, v, length, width, height,
                       _random_colour(rng), speed_factor=rng.uniform(0.8, 1.05), headway=rng.uniform(1.0, 1.8))

    def _clear(self, point: np.ndarray, radius: float) -> bool:
        return all(np.hypot(*(vh.box()[:2] - point)) > radius for vh in self.vehicles)

    def _place_initial_traffic(self) -> None:
        mean_gap = 30.0 / max(self.density, 1e-6)
        for lane in (self.map.lanes[i] for i in self.active_lanes):
            if lane.junction >= 0 or self.density <= 0:
                continue
            length = geo.arc_length(lane.centreline)[-1]
            position = self.rng.uniform(3.0, mean_gap)
            while position < length - 3.0:
                pose_index = int(position)
                point = lane.centreline[min(pose_index, len(lane.centreline) - 1)]
                if self._clear(point, 12.0):
                    vehicle = self._new_vehicle(lane.id, position, lane.speed_limit * self.rng.uniform(0.4, 0.8))
                    self.vehicles.append(vehicle)
                position += 9.0 + self.rng.exponential(mean_gap)

    def _spawn(self) -> None:
        rate = 0.08 * self.density
        for lane_id in self.entry_lanes:
            if self.rng.random() > rate * self.dt:
                continue
            start = self.map.lanes[lane_id].centreline[0]
            if self._clear(start, 18.0):
                limit = self.map.lanes[lane_id].speed_limit
                self.vehicles.append(self._new_vehicle(lane_id, 3.0, min(0.7 * limit, 8.0)))

    def _place_pedestrians(self, per_crosswalk: float) -> None:
        rng = self.rng
        for cw in self.map.crosswalks:
            for _ in range(rng.poisson(per_crosswalk)):
                start = int(rng.integers(2))
                position = cw.ends[start] + rng.uniform(-0.8, 0.8, 2)
                self.pedestrians.append(Pedestrian(
                    self._track(), position, rng.uniform(1.0, 1.6), self._ped_size(), _random_colour(rng),
                    crosswalk=cw.id, target=1 - start, wait_until=rng.uniform(0.0, 12.0)))
        for road in self.map.roads:
            if rng.random() > 0.5:
                continue
            side = rng.choice([-1.0, 1.0])
            walk = geo.offset(road.reference, side * (road.half_width + SIDEWALK / 2))
            length = geo.arc_length(walk)[-1]
            self.pedestrians.append(Pedestrian(
                self._track(), walk[0].copy(), rng.uniform(0.9, 1.5), self._ped_size(), _random_colour(rng),
                state="walk", sidewalk=walk, sidewalk_s=rng.uniform(0, length), direction=rng.choice([-1.0, 1.0])))

    def _ped_size(self) -> np.ndarray:
        return np.array([self.rng.uniform(0.45, 0.7), self.rng.uniform(0.45, 0.7), self.rng.uniform(1.55, 1.9)])

    # ---------------------------------------------------------------- one step
    def _obstacles(self, centres: np.ndarray) -> np.ndarray:
        """(O, 7) road users that can block a lane: x, y, yaw, speed, length, width, track."""
        rows = [np.column_stack([centres, [vh.v for vh in self.vehicles], [vh.length for vh in self.vehicles],
                                 [vh.width for vh in self.vehicles], [vh.track for vh in self.vehicles]])]
        # parked cars stand on the shoulders and walkers on the sidewalks: outside every lane corridor
        peds = [ped for ped in self.pedestrians if ped.state != "walk"]
        if peds:
            rows.append(np.array([[*ped.position, ped.yaw, np.hypot(*ped.velocity), ped.size[0], ped.size[1],
                                   ped.track] for ped in peds]))
        return np.concatenate(rows, axis=0)

    def _leaders(self, obstacles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For every vehicle at once: gap to the nearest road user in its path corridor, that user's
        speed along the path, and the speed its path ahead allows (limits and curves).

        Returns:
            gap (Nv,) metres bumper to bumper (inf if none), lead speed (Nv,), desired speed (Nv,).
        """
        vs = self.vehicles
        window = WINDOW_POINTS
        sizes = np.array([len(vh.path.s) for vh in vs])
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        points = np.concatenate([vh.path.points for vh in vs])
        yaw_all = np.concatenate([vh.path.yaw for vh in vs])
        kappa_all = np.concatenate([vh.path.kappa for vh in vs])
        limit_all = np.concatenate([vh.path.limit for vh in vs])
        rear_axle = np.array([vh.s for vh in vs])
        centre = rear_axle + np.array([vh.centre_ahead for vh in vs])
        length = np.array([vh.length for vh in vs])
        width = np.array([vh.width for vh in vs])
        speed = np.array([vh.v for vh in vs])
        factor = np.array([vh.speed_factor for vh in vs])
        start = np.floor(np.maximum(centre - length / 2, 0.0) / PATH_SPACING).astype(np.int64)
        local = start[:, None] + np.arange(window)[None, :]  # (Nv, W)
        inside = local < sizes[:, None]
        local = np.minimum(local, sizes[:, None] - 1)
        index = offsets[:, None] + local
        s_win = local * PATH_SPACING
        look = np.maximum(35.0, speed * 4.0 + 15.0)
        usable = inside & (s_win <= (centre + look)[:, None])
        pts = np.where(usable[..., None], points[index], 1e6).astype(np.float32)  # (Nv, W, 2)
        # only pairs of a vehicle and a road user that can be in reach of its window
        reach = np.abs(obstacles[None, :, :2] - points[offsets + local[:, window // 2]][:, None]).max(-1)
        vi, oi = np.nonzero((reach < (look + 45.0)[:, None])
                            & (obstacles[None, :, 6] != np.array([vh.track for vh in vs])[:, None]))
        gap = np.full(len(vs), np.inf)
        lead = np.zeros(len(vs))
        if len(vi):
            d2 = ((pts[vi] - obstacles[oi, None, :2].astype(np.float32)) ** 2).sum(-1)  # (pairs, W)
            nearest = d2.argmin(axis=1)
            lateral = np.sqrt(d2[np.arange(len(vi)), nearest])
            s_obs = s_win[vi, nearest]
            dyaw = obstacles[oi, 2] - yaw_all[index[vi, nearest]]
            half_l, half_w = obstacles[oi, 4] / 2, obstacles[oi, 5] / 2
            across = np.abs(half_l * np.sin(dyaw)) + np.abs(half_w * np.cos(dyaw))
            along = np.abs(half_l * np.cos(dyaw)) + np.abs(half_w * np.sin(dyaw))
            mask = (lateral < width[vi] / 2 + across + 0.5) & (s_obs > centre[vi] - 0.2)
            gaps = np.where(mask, s_obs - centre[vi] - length[vi] / 2 - along, np.inf)
            order = np.lexsort((gaps, vi))  # per vehicle, smallest gap first
            first = order[np.concatenate([[True], vi[order][1:] != vi[order][:-1]])]
            gap[vi[first]] = gaps[first]
            lead[vi[first]] = np.maximum(0.0, obstacles[oi[first], 3] * np.cos(dyaw[first]))
        # desired speed: the slowest of limits and curve speeds ahead, discounted by the distance to brake
        ahead = usable & (s_win >= rear_axle[:, None]) & (s_win <= rear_axle[:, None] + np.maximum(
            20.0, speed**2 / 3.0 + 10.0)[:, None])
        v_curve = np.sqrt(LATERAL_ACCEL / np.maximum(np.abs(kappa_all[index]), 1e-3))
        v_here = np.minimum(v_curve, limit_all[index] * factor[:, None])
        v_reach = np.sqrt(v_here**2 + 2.0 * 1.5 * np.maximum(s_win - rear_axle[:, None], 0.0))
        desired = np.where(ahead, v_reach, np.inf).min(axis=1)
        desired = np.where(np.isfinite(desired), desired, limit_all[offsets + np.minimum(start, sizes - 1)])
        return gap, lead, desired

    def _stop_lines(self, vh: Vehicle) -> float:
        """Distance from the front bumper to the nearest stop line that applies now (inf if none)."""
        front = vh.s + vh.centre_ahead + vh.length / 2
        stop = np.inf
        for junction, connector, s_enter, s_exit in vh.path.junctions:
            holders, waiting = self.grants.setdefault(junction, {}), self.waiting.setdefault(junction, {})
            if s_exit < front - vh.length:
                holders.pop(vh.track, None)
                continue
            if vh.track in holders or s_enter - front > vh.v**2 / 4.0 + 12.0:
                continue
            since = waiting.setdefault(vh.track, (self.time, connector))[0]
            blocked = any(self._conflict(connector, c) for t, c in holders.items() if t != vh.track)
            # whoever has waited longest (over 8 s) goes first among conflicting movements
            blocked = blocked or any(w_since < since and self.time - w_since > 8.0 and self._conflict(connector, c)
                                     for t, (w_since, c) in waiting.items() if t != vh.track)
            if not blocked:
                holders[vh.track] = connector
                waiting.pop(vh.track)
                continue
            margin = 5.0 if any(s_enter - 6.0 < c[1] < s_enter for c in vh.path.crosswalks) else 1.0
            stop = min(stop, s_enter - margin - front)
            if vh.is_ego:
                self.ego_red_light = vh.path.pose(s_enter - margin)[:2]
            break
        for cw, s_enter, _s_exit, middle in vh.path.crosswalks:
            if s_enter - front > -0.5 and self.crossing[cw] and self._pedestrian_crossing(cw, middle):
                stop = min(stop, s_enter - 1.5 - front)
        return stop

    def _in_junction(self, vh: Vehicle) -> bool:
        return any(vh.track in self.grants.get(j, {}) for j, *_ in vh.path.junctions)

    def _conflict(self, a: int, b: int) -> bool:
        """Whether two connectors' paths cross or merge (within 3 m); lanes from one lane follow by IDM."""
        key = (min(a, b), max(a, b))
        if key not in self._conflicts:
            la, lb = self.map.lanes[a], self.map.lanes[b]
            if la.predecessors == lb.predecessors:
                self._conflicts[key] = False
            else:
                d2 = ((la.centreline[::2, None, :] - lb.centreline[None, ::2, :]) ** 2).sum(-1)
                self._conflicts[key] = bool(d2.min() < 3.0**2)
        return self._conflicts[key]

    def _pedestrian_crossing(self, cw: int, point: np.ndarray) -> bool:
        """Whether a pedestrian on crosswalk ``cw`` is near ``point`` or walking towards it from close by."""
        for ped in self.crossing[cw]:
            to_point = point[:2] - ped.position
            distance = float(np.hypot(*to_point))
            if distance < 3.5 or (distance < 10.0 and float(to_point @ ped.velocity) > 0.0):
                return True
        return False

    def _drive(self, vh: Vehicle, gap: float, lead_v: float, v0: float) -> None:
        if vh.is_ego:
            self.ego_red_light = np.full(2, np.nan)
        stop = self._stop_lines(vh)
        if stop < gap:
            gap, lead_v = stop, 0.0
        if self.time < vh.hesitate_until:
            v0 = 0.0
        if vh.is_ego:
            a = _idm(vh.v, v0, gap, vh.v - lead_v, EGO_ACCEL[1], 2.5, vh.headway, 3.5)
            a = float(np.clip(a, *EGO_ACCEL))
            a = float(np.clip(a, vh.accel - EGO_JERK * self.dt, vh.accel + EGO_JERK * self.dt))
        else:
            a = float(np.clip(_idm(vh.v, v0, gap, vh.v - lead_v, 1.8, 2.5, vh.headway, 2.5), -8.0, 2.0))
            if not self._in_junction(vh) and self.rng.random() < self.dt / 60.0:
                vh.hesitate_until = self.time + self.rng.uniform(2.0, 6.0)
        v_new = max(0.0, vh.v + a * self.dt)
        vh.accel = (v_new - vh.v) / self.dt
        vh.s += 0.5 * (vh.v + v_new) * self.dt
        vh.v = v_new

    def _safe_to_cross(self, cw: int) -> bool:
        for vh in self.vehicles:
            for c, s_enter, s_exit, _middle in vh.path.crosswalks:
                if c != cw:
                    continue
                front = vh.s + vh.centre_ahead + vh.length / 2
                rear = front - vh.length
                if front >= s_enter - 0.5 and rear <= s_exit + 0.5:
                    return False
                if front < s_enter and s_enter - front < vh.v**2 / (2 * 2.0) + 4.0 and vh.v > 0.3:
                    return False
        return True

    def _walk(self, ped: Pedestrian) -> None:
        if ped.state == "walk":
            s = geo.arc_length(ped.sidewalk)
            ped.sidewalk_s += ped.direction * ped.speed * self.dt
            if not 0.0 <= ped.sidewalk_s <= s[-1]:
                ped.direction *= -1.0
                ped.sidewalk_s = float(np.clip(ped.sidewalk_s, 0.0, s[-1]))
            new = np.array([np.interp(ped.sidewalk_s, s, ped.sidewalk[:, 0]),
                            np.interp(ped.sidewalk_s, s, ped.sidewalk[:, 1])])
        elif ped.state == "wait":
            new = ped.position
            if self.time >= ped.wait_until and self._safe_to_cross(ped.crosswalk):
                ped.state = "cross"
        else:
            target = self.map.crosswalks[ped.crosswalk].ends[ped.target]
            step = target - ped.position
            dist = float(np.linalg.norm(step))
            if dist <= ped.speed * self.dt:
                new = target.copy()
                ped.state, ped.target = "wait", 1 - ped.target
                ped.wait_until = self.time + self.rng.uniform(8.0, 30.0)
            else:
                new = ped.position + step / dist * ped.speed * self.dt
        ped.velocity = (new - ped.position) / self.dt
        if np.linalg.norm(ped.velocity) > 0.1:
            ped.yaw = float(np.arctan2(ped.velocity[1], ped.velocity[0]))
        ped.position = new

    def step(self) -> None:
        """Advance every road user by dt."""
        self.crossing = [[] for _ in self.map.crosswalks]
        for ped in self.pedestrians:
            if ped.state == "cross":
                self.crossing[ped.crosswalk].append(ped)
        centres = np.array([vh.box() for vh in self.vehicles])
        gap, lead, desired = self._leaders(self._obstacles(centres))
        for i, vh in enumerate(self.vehicles):
            self._drive(vh, float(gap[i]), float(lead[i]), float(desired[i]))
        for ped in self.pedestrians:
            self._walk(ped)
        self.vehicles = [vh for vh in self.vehicles if vh.is_ego or vh.s < vh.path.length - 1.0]
        alive = {vh.track for vh in self.vehicles}
        for table in (*self.grants.values(), *self.waiting.values()):
            for track in [t for t in table if t not in alive]:
                del table[track]
        self._spawn()
        self.time += self.dt

    # ---------------------------------------------------------------- logging
    def _snapshot(self) -> tuple[np.ndarray, dict[int, tuple]]:
        ego = self.ego
        pose = ego.path.pose(ego.s)
        i = min(int(np.searchsorted(ego.path.s, ego.s)), len(ego.path.s) - 1)
        kappa = float(ego.path.kappa[i])
        ego_row = np.array([*pose, ego.v, ego.accel, ego.v * kappa, kappa])
        rows = {}
        for vh in self.vehicles:
            if vh.is_ego:
                continue
            x, y, yaw = vh.box()
            rows[vh.track] = ([x, y, 0.0, vh.length, vh.width, vh.height, yaw,
                               vh.v * np.cos(yaw), vh.v * np.sin(yaw)], VEHICLE, vh.colour)
        for track, p in self.parked:
            rows[track] = ([p[0], p[1], 0.0, p[2], p[3], p[4], p[5], 0.0, 0.0], PARKED, None)
        for ped in self.pedestrians:
            rows[ped.track] = ([*ped.position, 0.0, *ped.size, ped.yaw, *ped.velocity], PEDESTRIAN, ped.colour)
        return ego_row, rows

    def warm_up(self) -> None:
        """The steps before the log's first one (WARMUP_SECONDS), so that traffic has settled."""
        for _ in range(int(round(WARMUP_SECONDS / self.dt))):
            self.step()

    def run(self, steps: int) -> SceneLog:
        """Warm up, then record ``steps`` steps (the first one at the end of the warm-up); ``tracks`` then holds
        the track id of every column of the log."""
        self.warm_up()
        ego_rows, ego_s, red_lights, snapshots = [], [], [], []
        for k in range(steps):
            if k:
                self.step()
            ego_row, rows = self._snapshot()
            ego_rows.append(ego_row)
            ego_s.append(self.ego.s)
            red_lights.append(self.ego_red_light.copy())
            snapshots.append(rows)
        tracks = sorted({t for rows in snapshots for t in rows})
        self.tracks = tracks
        column = {t: j for j, t in enumerate(tracks)}
        boxes = np.zeros((steps, len(tracks), len(BOX_FIELDS)), np.float32)
        present = np.zeros((steps, len(tracks)), bool)
        types = np.zeros(len(tracks), np.int64)
        colours = np.zeros((len(tracks), 3), np.uint8)
        for k, rows in enumerate(snapshots):
            for track, (values, kind, colour) in rows.items():
                j = column[track]
                boxes[k, j] = values
                present[k, j] = True
                types[j] = kind
                colours[j] = colour if colour is not None else (90, 90, 95)
        parked_tracks = [column[t] for t, _ in self.parked]
        rng = np.random.default_rng(self.rng.integers(2**31))
        for j in parked_tracks:
            colours[j] = _random_colour(rng)
        return SceneLog(np.array(ego_rows), np.array(ego_s), boxes, present, types, colours,
                        self.ego.path.points.copy(), np.array(red_lights))
