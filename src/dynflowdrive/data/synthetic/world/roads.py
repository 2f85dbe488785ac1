"""The road network of one synthetic map: roads, lanes, junctions, crosswalks, parking, the ego route.

A map grows from the route: a chain of roads made of straight and circular pieces (radius 15-200 m),
joined at T-junctions and 4-way intersections where the route goes straight or turns; the arms the
route does not take become stub roads that leave the map. Traffic drives on the right. Every road has
the same number of lanes per direction (1 or 2, 3.5 m wide), a 2 m shoulder each side (drivable, parked
cars stand there) and a 2.5 m sidewalk beyond. Pieces that would overlap earlier ones are redrawn.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from dynflowdrive.geometry import planar as geo

LANE_WIDTH = 3.5
SHOULDER = 2.0
SIDEWALK = 2.5
CROSSWALK_SPAN = (1.0, 4.0)  # along the arm, metres from the junction boundary
SPEED_LIMITS = (8.3, 11.1, 13.9)  # 30, 40, 50 km/h


@dataclass
class Road:
    """A two-way road along a reference line; forward lanes lie right of it and run along it."""

    id: int
    reference: np.ndarray  # (n, 2)
    lanes_per_direction: int
    speed_limit: float
    start_junction: int = -1  # -1: the map boundary
    end_junction: int = -1
    parked: bool = False

    @property
    def half_width(self) -> float:
        """Lateral distance from the reference line to the road edge (shoulder included)."""
        return self.lanes_per_direction * LANE_WIDTH + SHOULDER

    def polygon(self) -> np.ndarray:
        """Drivable polygon of the road (shoulders included)."""
        return geo.strip_polygon(geo.offset(self.reference, self.half_width),
                                 geo.offset(self.reference, -self.half_width))


@dataclass
class Lane:
    """One lane (or a connector through a junction) with its centreline and successor links."""

    id: int
    centreline: np.ndarray  # (n, 2) in the travel direction
    speed_limit: float
    road: int = -1  # -1 for connectors
    junction: int = -1  # the junction a connector crosses
    index: int = 0  # 0 = next to the centre line, lanes_per_direction - 1 = outermost
    turn: str = "none"  # connectors: straight | left | right
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)

    def polygon(self) -> np.ndarray:
        """Polygon of the lane, LANE_WIDTH wide around the centreline."""
        return geo.strip_polygon(geo.offset(self.centreline, LANE_WIDTH / 2),
                                 geo.offset(self.centreline, -LANE_WIDTH / 2))


@dataclass
class Arm:
    """A road attached to a junction."""

    road: int
    at_end: bool  # True when the road ends at the junction (its forward lanes come in)
    heading: float  # direction from the junction centre outward


@dataclass
class Junction:
    """A square intersection area, aligned with the road that the route enters it by."""

    id: int
    centre: np.ndarray
    heading: float
    half_size: float
    arms: list[Arm] = field(default_factory=list)

    def polygon(self) -> np.ndarray:
        """The square, counter-clockwise."""
        h = self.half_size
        local = np.array([[h, -h], [h, h], [-h, h], [-h, -h]])
        return self.centre + local @ geo.rotation(self.heading).T


@dataclass
class Crosswalk:
    """A zebra crossing over a junction arm; pedestrians walk between its two ends."""

    id: int
    junction: int
    road: int
    polygon: np.ndarray  # (4, 2)
    ends: np.ndarray  # (2, 2) on the sidewalks at either side
    heading: float  # direction of the arm (outward from the junction)


@dataclass
class RoadMap:
    """Everything static of one map; the ego route is a chain of lane ids."""

    roads: list[Road]
    lanes: list[Lane]
    junctions: list[Junction]
    crosswalks: list[Crosswalk]
    parked: np.ndarray  # (Q, 6) parked cars: x, y, length, width, height, yaw
    route_lanes: list[int]

    def route(self) -> np.ndarray:
        """The ego route's centreline (n, 2), the route lanes' centrelines chained."""
        parts = [self.lanes[i].centreline for i in self.route_lanes]
        joined = [parts[0]] + [p[1:] for p in parts[1:]]
        return np.concatenate(joined, axis=0)

    def drivable_polygons(self) -> list[np.ndarray]:
        """Road and junction polygons; their union is the drivable area."""
        return [r.polygon() for r in self.roads] + [j.polygon() for j in self.junctions]

    def drivable_area(self) -> shapely.Geometry:
        """Union of the drivable polygons (shapely)."""
        return shapely.union_all([Polygon(p).buffer(0) for p in self.drivable_polygons()])

    def kerbs(self) -> np.ndarray:
        """Road edges as (S, 2, 2) line segments (the LiDAR sees them as low walls)."""
        segments = []
        for road in self.roads:
            for side in (1.0, -1.0):
                edge = geo.offset(road.reference, side * road.half_width)[::3]
                segments.append(np.stack([edge[:-1], edge[1:]], axis=1))
        return np.concatenate(segments, axis=0)

    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the drivable area."""
        points = np.concatenate(self.drivable_polygons(), axis=0)
        return (*points.min(axis=0), *points.max(axis=0))


# --------------------------------------------------------------------------------------------------
# Growing a map


class _Blocked(Exception):
    """No free space for the next piece."""


class _Builder:
    def __init__(self, rng: np.random.Generator, lanes: int):
        self.rng = rng
        self.lanes = lanes
        self.roads: list[Road] = []
        self.junctions: list[Junction] = []
        self.occupied: list[tuple[tuple, shapely.Geometry]] = []
        self.half_width = lanes * LANE_WIDTH + SHOULDER

    def free(self, points: np.ndarray, ignore: set, trim: float = 0.0) -> bool:
        if trim > 0:
            s = geo.arc_length(points)
            points = points[s >= trim]
            if len(points) < 2:
                return True
        test = LineString(points).buffer(self.half_width + 3.0, cap_style="flat")
        return not any(key not in ignore and test.intersects(geom) for key, geom in self.occupied)

    def occupy(self, key: tuple, points: np.ndarray) -> None:
        self.occupied.append((key, LineString(points).buffer(self.half_width + SIDEWALK, cap_style="flat")))

    def piece(self, start: np.ndarray, heading: float) -> np.ndarray:
        if self.rng.random() < 0.3:
            return geo.straight(start, heading, self.rng.uniform(20.0, 60.0))
        radius = float(np.exp(self.rng.uniform(np.log(15.0), np.log(200.0))))
        max_angle = min(np.pi / 2, 140.0 / radius)
        angle = self.rng.uniform(min(np.radians(20), max_angle), max_angle) * self.rng.choice([-1.0, 1.0])
        return geo.arc(start, heading, radius, angle)

    def grow_road(self, road: Road, pieces: int, first_ignore: set) -> None:
        """Append up to ``pieces`` free pieces to the road's reference line."""
        for p in range(pieces):
            start, heading = road.reference[-1], float(geo.headings(road.reference[-2:])[-1])
            ignore = first_ignore if p == 0 else {("road", road.id, p - 1)}
            trim = 8.0 if p == 0 and road.start_junction >= 0 else 0.0
            for _ in range(5):
                candidate = self.piece(start, heading)
                if self.free(candidate, ignore | {("road", road.id, p - 1)}, trim):
                    break
            else:
                if p == 0:
                    raise _Blocked
                return
            self.occupy(("road", road.id, p), candidate)
            road.reference = np.concatenate([road.reference, candidate[1:]], axis=0)

    def new_road(self, start: np.ndarray, heading: float, start_junction: int) -> Road:
        road = Road(len(self.roads), np.stack([start, start + 0.01 * np.array([np.cos(heading), np.sin(heading)])]),
                    self.lanes, float(self.rng.choice(SPEED_LIMITS)), start_junction=start_junction)
        self.roads.append(road)
        return road

    def junction(self, road: Road) -> tuple[Junction, list[float], list[float]]:
        """A junction at the end of ``road``: it, its outgoing arm headings and their turn angles."""
        heading = float(geo.headings(road.reference[-2:])[-1])
        half = self.half_width + 1.0
        centre = road.reference[-1] + half * np.array([np.cos(heading), np.sin(heading)])
        square = Polygon(centre + np.array([[1, -1], [1, 1], [-1, 1], [-1, -1]]) * (half + 2.0)
                         @ geo.rotation(heading).T)
        last_piece = max(k[2] for k, _ in self.occupied if k[0] == "road" and k[1] == road.id)
        if any(square.intersects(g) for k, g in self.occupied if k != ("road", road.id, last_piece)):
            raise _Blocked
        junction = Junction(len(self.junctions), centre, heading, half)
        junction.arms.append(Arm(road.id, True, geo.wrap_angle(heading + np.pi)))
        self.junctions.append(junction)
        self.occupied.append((("junction", junction.id), square))
        road.end_junction = junction.id
        relative = [0.0, np.pi / 2, -np.pi / 2]  # straight, left, right
        if self.rng.random() < 0.5:
            chosen = relative
        else:
            dropped = relative[int(self.rng.integers(3))]  # a T-junction: one of the three arms is missing
            chosen = [r for r in relative if r != dropped]
        return junction, [float(geo.wrap_angle(heading + r)) for r in chosen], chosen

    def attach(self, junction: Junction, heading: float, pieces: int, stub: bool) -> Road | None:
        start = junction.centre + junction.half_size * np.array([np.cos(heading), np.sin(heading)])
        road = self.new_road(start, heading, junction.id)
        road.reference = geo.straight(start, heading, 0.5)
        try:
            if stub:
                for length in (self.rng.uniform(45.0, 75.0), 25.0):
                    candidate = geo.straight(start, heading, length)
                    if self.free(candidate, {("junction", junction.id)}, trim=8.0):
                        self.occupy(("road", road.id, 0), candidate)
                        road.reference = candidate
                        break
                else:
                    raise _Blocked
            else:
                self.grow_road(road, pieces, {("junction", junction.id)})
        except _Blocked:
            self.roads.pop()
            return None
        junction.arms.append(Arm(road.id, False, heading))
        return road


def _turn(junction: Junction, arm_in: Arm, arm_out: Arm) -> str:
    relative = float(geo.wrap_angle(arm_out.heading - (arm_in.heading + np.pi)))
    if abs(relative) < 0.3:
        return "straight"
    return "left" if relative > 0 else "right"


def _road_lanes(road: Road, next_id: int) -> tuple[list[Lane], list[Lane]]:
    """Forward and backward lanes of a road (index 0 next to the centre line)."""
    forward, backward = [], []
    for i in range(road.lanes_per_direction):
        centre = geo.offset(road.reference, -(i + 0.5) * LANE_WIDTH)
        forward.append(Lane(next_id + len(forward), centre, road.speed_limit, road=road.id, index=i))
    for i in range(road.lanes_per_direction):
        centre = geo.offset(road.reference, (i + 0.5) * LANE_WIDTH)[::-1].copy()
        backward.append(Lane(next_id + len(forward) + i, centre, road.speed_limit, road=road.id, index=i))
    return forward, backward


def _build_lanes(builder: _Builder, route_roads: list[int], route_turns: list[str]) -> tuple[list[Lane], list[int]]:
    lanes: list[Lane] = []
    by_road: dict[int, tuple[list[Lane], list[Lane]]] = {}
    for road in builder.roads:
        forward, backward = _road_lanes(road, len(lanes))
        lanes += forward + backward
        by_road[road.id] = (forward, backward)
    connectors: dict[tuple[int, int], int] = {}  # (in lane, out lane) -> connector id
    n = builder.lanes
    for junction in builder.junctions:
        for arm_in in junction.arms:
            incoming = by_road[arm_in.road][0 if arm_in.at_end else 1]
            for arm_out in junction.arms:
                if arm_out is arm_in:
                    continue
                outgoing = by_road[arm_out.road][1 if arm_out.at_end else 0]
                turn = _turn(junction, arm_in, arm_out)
                if turn == "straight":
                    pairs = [(i, i) for i in range(n)]
                else:
                    src = n - 1 if turn == "right" else 0
                    pairs = [(src, j) for j in range(n)]
                for i, j in pairs:
                    a, b = incoming[i], outgoing[j]
                    h0 = float(geo.headings(a.centreline[-2:])[-1])
                    h3 = float(geo.headings(b.centreline[:2])[0])
                    points = geo.bezier(a.centreline[-1], h0, b.centreline[0], h3)
                    limit = min(a.speed_limit, b.speed_limit)
                    lane = Lane(len(lanes), points, limit, junction=junction.id, index=i, turn=turn,
                                successors=[b.id], predecessors=[a.id])
                    a.successors.append(lane.id)
                    b.predecessors.append(lane.id)
                    lanes.append(lane)
                    connectors[(a.id, b.id)] = lane.id
    # The ego's lane on each route road: the lane its next turn leaves from (no lane changes).
    rng = builder.rng
    choice = [0] * len(route_roads)
    choice[-1] = int(rng.integers(n))
    for k in range(len(route_roads) - 2, -1, -1):
        turn = route_turns[k]
        choice[k] = choice[k + 1] if turn == "straight" else (n - 1 if turn == "right" else 0)
    route_lanes: list[int] = []
    for k, road_id in enumerate(route_roads):
        lane = by_road[road_id][0][choice[k]]
        if route_lanes:
            route_lanes.append(connectors[(route_lanes[-1], lane.id)])
        route_lanes.append(lane.id)
    return lanes, route_lanes


def _crosswalks(builder: _Builder, rng: np.random.Generator, probability: float = 0.7) -> list[Crosswalk]:
    result = []
    hw = builder.half_width
    for junction in builder.junctions:
        for arm in junction.arms:
            if rng.random() > probability:
                continue
            d = np.array([np.cos(arm.heading), np.sin(arm.heading)])
            lateral = np.array([-d[1], d[0]])
            base = junction.centre + junction.half_size * d
            near, far = CROSSWALK_SPAN
            polygon = np.array([base + near * d - hw * lateral, base + far * d - hw * lateral,
                                base + far * d + hw * lateral, base + near * d + hw * lateral])
            middle = base + 0.5 * (near + far) * d
            ends = np.array([middle - (hw + 1.2) * lateral, middle + (hw + 1.2) * lateral])
            result.append(Crosswalk(len(result), junction.id, arm.road, polygon, ends, arm.heading))
    return result


def _parked_cars(builder: _Builder, rng: np.random.Generator, probability: float) -> np.ndarray:
    cars = []
    for road in builder.roads:
        if rng.random() > probability:
            continue
        road.parked = True
        s = geo.arc_length(road.reference)
        yaw = geo.headings(road.reference)
        for side in (-1.0, 1.0):
            position = 12.0 + rng.exponential(6.0)
            while position < s[-1] - 12.0:
                length = rng.uniform(4.2, 4.9)
                i = int(np.searchsorted(s, position))
                lateral = side * (road.lanes_per_direction * LANE_WIDTH + 1.0)
                centre = road.reference[i] + lateral * np.array([-np.sin(yaw[i]), np.cos(yaw[i])])
                heading = yaw[i] if side < 0 else geo.wrap_angle(yaw[i] + np.pi)
                cars.append([*centre, length, rng.uniform(1.8, 1.95), rng.uniform(1.45, 1.7), heading])
                position += length + 1.5 + rng.exponential(8.0)
    return np.array(cars, dtype=np.float64).reshape(-1, 6)


def generate_map(rng: np.random.Generator, route_length: float, lanes_choices: tuple[int, ...] = (1, 2),
                 parked_probability: float = 0.35) -> RoadMap:
    """Grow a random map whose ego route is at least ``route_length`` metres long.

    Args:
        rng: the scene's random generator (the map is a pure function of its state).
        route_length: metres of route the ego needs.
        lanes_choices: lanes per direction to draw from.
        parked_probability: chance that a road has parked cars on its shoulders.
    Returns:
        The map with lanes, connectors, junctions, crosswalks, parked cars and the route's lane chain.
    """
    for _ in range(50):
        builder = _Builder(rng, int(rng.choice(lanes_choices)))
        try:
            route_roads, route_turns = _grow_route(builder, route_length)
        except _Blocked:
            continue
        lanes, route_lanes = _build_lanes(builder, route_roads, route_turns)
        crosswalks = _crosswalks(builder, rng)
        parked = _parked_cars(builder, rng, parked_probability)
        return RoadMap(builder.roads, lanes, builder.junctions, crosswalks, parked, route_lanes)
    raise RuntimeError("could not grow a map without overlaps in 50 attempts")


def _grow_route(builder: _Builder, route_length: float) -> tuple[list[int], list[str]]:
    rng = builder.rng
    heading = float(rng.uniform(-np.pi, np.pi))
    road = builder.new_road(np.zeros(2), heading, -1)
    road.reference = geo.straight(np.zeros(2), heading, 30.0)
    builder.occupy(("road", road.id, -1), road.reference)
    builder.grow_road(road, int(rng.integers(1, 3)), {("road", road.id, -1)})
    route_roads, route_turns = [road.id], []
    length = geo.arc_length(road.reference)[-1]
    while length < route_length:
        junction, headings, turns = builder.junction(road)
        # the route prefers to turn, so that left and right commands are common
        weights = np.array([0.15 if t == 0.0 else 0.425 for t in turns])
        order = rng.choice(len(headings), len(headings), replace=False, p=weights / weights.sum())
        exit_road = None
        for k in order:  # the route takes the first arm that has room
            exit_road = builder.attach(junction, headings[k], int(rng.integers(1, 3)), stub=False)
            if exit_road is not None:
                exit_heading = headings[k]
                break
        if exit_road is None:
            raise _Blocked
        for h in headings:
            if h != exit_heading:
                builder.attach(junction, h, 1, stub=True)
        if len(junction.arms) < 3:
            raise _Blocked
        route_turns.append(_turn(junction, junction.arms[0], junction.arms[1]))
        route_roads.append(exit_road.id)
        road = exit_road
        length += 2 * junction.half_size + geo.arc_length(road.reference)[-1]
    for r in builder.roads:
        r.reference = geo.resample(r.reference, 1.0)
    return route_roads, route_turns


# --------------------------------------------------------------------------------------------------
# Plain-data form (the map.json of a stored scene)


def _round(points: np.ndarray) -> list:
    return np.round(points, 3).tolist()


def map_to_dict(road_map: RoadMap) -> dict:
    """The map as JSON-ready data (coordinates rounded to millimetres)."""
    return {
        "roads": [{"id": r.id, "reference": _round(r.reference), "lanes_per_direction": r.lanes_per_direction,
                   "speed_limit": r.speed_limit, "start_junction": r.start_junction,
                   "end_junction": r.end_junction, "parked": r.parked} for r in road_map.roads],
        "lanes": [{"id": ln.id, "centreline": _round(ln.centreline), "speed_limit": ln.speed_limit,
                   "road": ln.road, "junction": ln.junction, "index": ln.index, "turn": ln.turn,
                   "successors": ln.successors, "predecessors": ln.predecessors,
                   "polygon": _round(ln.polygon())} for ln in road_map.lanes],
        "junctions": [{"id": j.id, "centre": _round(j.centre), "heading": j.heading, "half_size": j.half_size,
                       "arms": [[a.road, a.at_end, a.heading] for a in j.arms], "polygon": _round(j.polygon())}
                      for j in road_map.junctions],
        "crosswalks": [{"id": c.id, "junction": c.junction, "road": c.road, "polygon": _round(c.polygon),
                        "ends": _round(c.ends), "heading": c.heading} for c in road_map.crosswalks],
        "parked": _round(road_map.parked),
        "route_lanes": road_map.route_lanes,
        "route": _round(road_map.route()),
        "drivable_area": [_round(p) for p in road_map.drivable_polygons()],
    }


def map_from_dict(data: dict) -> RoadMap:
    """Rebuild a RoadMap from ``map_to_dict`` data."""
    arr = np.asarray
    roads = [Road(r["id"], arr(r["reference"]), r["lanes_per_direction"], r["speed_limit"], r["start_junction"],
                  r["end_junction"], r["parked"]) for r in data["roads"]]
    lanes = [Lane(ln["id"], arr(ln["centreline"]), ln["speed_limit"], ln["road"], ln["junction"], ln["index"],
                  ln["turn"], list(ln["successors"]), list(ln["predecessors"])) for ln in data["lanes"]]
    junctions = [Junction(j["id"], arr(j["centre"]), j["heading"], j["half_size"],
                          [Arm(a[0], a[1], a[2]) for a in j["arms"]]) for j in data["junctions"]]
    crosswalks = [Crosswalk(c["id"], c["junction"], c["road"], arr(c["polygon"]), arr(c["ends"]), c["heading"])
                  for c in data["crosswalks"]]
    return RoadMap(roads, lanes, junctions, crosswalks, arr(data["parked"]).reshape(-1, 6),
                   list(data["route_lanes"]))
