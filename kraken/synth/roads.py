"""Synthetic road networks: one or two intersections with multi-lane arms, mapped as WOMD maps are.

All geometry here is in a local planar frame (metres, centred on the map); `kraken.synth.scenario`
lifts it into a global frame with a large offset and a z slope. A single intersection sits at
the origin. A second one, when there is one, sits down one arm of the first (the corridor) and
the origin is half way between them: the first's corridor arm ends there and the second's arm
back towards the first carries on with the same cross-section, its lanes linked to the first's.
Every arm ends about MAP_RADIUS from the origin.

An arm is a straight road leaving the intersection at `angle`. Seen from the intersection,
its outgoing lanes (driving away, along +u) lie on the right (-n side) and incoming lanes on
the left (+n side), as in right-hand traffic. Lane k = 0 is the innermost (a driver's left).
Across one side, from the centre line outwards: half the median, the lanes, an optional bike
lane, an optional parking strip, the curb (road edge), then the sidewalk.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from kraken.geometry import wrap_angle
from kraken.scene.codes import LaneType, MapFeatureKind, RoadEdgeType, RoadLineType

__all__ = [
    "SPACING",
    "ArmSpec",
    "Feature",
    "Route",
    "RoadNetwork",
    "resample_polyline",
    "sample_arms",
    "sample_second_arms",
    "build_network",
    "join_networks",
    "shift_network",
    "sample_network",
]

SPACING = 0.5  # metres between polyline points, as WOMD samples its maps
CROSSWALK_WIDTH = 4.0
BIKE_WIDTH = 1.6
PARKING_WIDTH = 2.4
SIDEWALK_OFFSET = 2.0  # sidewalk centre beyond the curb
CORNER_RADIUS = (5.0, 9.0)
SPUR_HALF = 16  # lane points from a side street's centre line to its turn connectors
MAP_RADIUS = 124.0  # arms end 110-124 m from the map origin

STRAIGHT, LEFT, RIGHT = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class ArmSpec:
    """One arm of the intersection.

    Attributes:
      angle: direction of the arm away from the centre, radians.
      n_out, n_in: lanes driving away from / towards the intersection.
      lane_width: metres.
      median: median width in metres; 0 means a double yellow line on the centre.
      bike: whether both sides carry a bike lane outside the vehicle lanes.
      parking: whether both sides carry a parking strip before the curb.
      speed_mph: lane speed limit.
      length: distance from the centre to the arm's far end, metres.
      group: signal phase group (0 or 1): arms of one road share it.
      stop_sign: whether the incoming lanes stop at a stop sign.
      crosswalk: whether a crosswalk spans the arm at the intersection.
    """

    angle: float
    n_out: int
    n_in: int
    lane_width: float
    median: float
    bike: bool
    parking: bool
    speed_mph: float
    length: float
    group: int
    stop_sign: bool
    crosswalk: bool

    @property
    def u(self) -> np.ndarray:
        # math.cos/sin, not np.cos/sin: numpy's SIMD kernels differ in the last bit between
        # numpy versions, and the output bytes should not depend on the numpy version.
        return np.array([math.cos(self.angle), math.sin(self.angle)])

    @property
    def n(self) -> np.ndarray:
        return np.array([-math.sin(self.angle), math.cos(self.angle)])

    def lanes_edge(self) -> float:
        """Lateral offset of the outer edge of the wider side's vehicle lanes."""
        return self.median / 2 + max(self.n_in, self.n_out) * self.lane_width

    def side_curb(self, n_lanes: int) -> float:
        extra = (BIKE_WIDTH if self.bike else 0.0) + (PARKING_WIDTH if self.parking else 0.0)
        return self.median / 2 + n_lanes * self.lane_width + extra

    @property
    def curb_in(self) -> float:
        """Offset of the curb on the incoming (+n) side."""
        return self.side_curb(self.n_in)

    @property
    def curb_out(self) -> float:
        """Offset of the curb on the outgoing (-n) side (a positive distance)."""
        return self.side_curb(self.n_out)


@dataclasses.dataclass
class Feature:
    """A map feature under construction, in the local frame (points (n, 2))."""

    id: int
    kind: int
    type: int
    points: np.ndarray
    speed_limit_mph: float = 0.0
    entry_lanes: list = dataclasses.field(default_factory=list)
    exit_lanes: list = dataclasses.field(default_factory=list)
    stop_sign_lanes: list = dataclasses.field(default_factory=list)
    left_neighbors: list = dataclasses.field(default_factory=list)
    right_neighbors: list = dataclasses.field(default_factory=list)
    left_boundaries: list = dataclasses.field(default_factory=list)
    right_boundaries: list = dataclasses.field(default_factory=list)


@dataclasses.dataclass(frozen=True)
class Route:
    """A drivable path through the intersection: incoming lane, connector, outgoing lane.

    Attributes:
      points: float64 (n, 2) the path, about SPACING apart.
      arc: float64 (n,) arc length at each point.
      s_stop: arc length of the stop line (end of the incoming lane).
      s_exit: arc length where the outgoing lane starts.
      in_key, out_key: ids of the incoming and outgoing lanes (arm, side, lane) as ints.
      connector_id: map feature id of the connector lane (the signal-controlled lane).
      turn: STRAIGHT, LEFT or RIGHT.
      arm_in, arm_out: arm indices.
      bike: whether this is a bike route.
      speed_mph: speed limit on the incoming lane.
      stop_sign: whether the incoming lane stops at a stop sign.
      spur: whether the route enters or leaves a side street (vehicles are not placed on its
        outgoing part, which belongs to a main lane that gets its own vehicles).
      junction: which intersection the route passes (0 or 1).
      next_key: in_key of the routes that carry on where this one ends (the other
        intersection's along the corridor, or the main road's after a side street), or -1.
      next_offset: arc length on those routes where this one ends.
      out_offset: how far along its outgoing lane this route joins it (a side street's exit).
    """

    points: np.ndarray
    arc: np.ndarray
    s_stop: float
    s_exit: float
    in_key: int
    out_key: int
    connector_id: int
    turn: int
    arm_in: int
    arm_out: int
    bike: bool
    speed_mph: float = 0.0
    stop_sign: bool = False
    spur: bool = False
    junction: int = 0
    next_key: int = -1
    next_offset: float = 0.0
    out_offset: float = 0.0

    @property
    def length(self) -> float:
        return float(self.arc[-1])


@dataclasses.dataclass(frozen=True)
class RoadNetwork:
    """A road network with everything the agent simulation needs to place agents on it.

    Attributes:
      arms: the arm specs.
      features: map features in build order.
      routes: vehicle and bike routes.
      setbacks: (num_arms,) distance from the centre to each arm's stop line.
      parking_spots: float64 (m, 3) x, y, heading of parking slots.
      sidewalks: float64 (k, 2, 2) walking segments along the arms.
      crossings: float64 (c, 2, 2) walking segments across the crosswalks.
      signalized: (num_junctions,) whether each intersection has traffic lights.
      lane_segments: (arm, side, lane) -> [(feature id, first, last grid index)] of arm lanes.
    """

    arms: tuple
    features: list
    routes: list
    setbacks: np.ndarray
    parking_spots: np.ndarray
    sidewalks: np.ndarray
    crossings: np.ndarray
    signalized: tuple
    lane_segments: dict


class _Ids:
    """Hands out unique, increasing, non-contiguous map feature ids (WOMD ids have gaps)."""

    def __init__(self, rng: np.random.Generator):
        self._next = int(rng.integers(1, 400))
        self._steps = rng.integers(1, 4, size=4096)
        self._i = 0

    def __call__(self) -> int:
        value = self._next
        self._next += int(self._steps[self._i % len(self._steps)])
        self._i += 1
        return value


def resample_polyline(points: np.ndarray, spacing: float = SPACING) -> np.ndarray:
    """Resamples a polyline at equal arc-length steps of at most `spacing`, keeping its ends.

    Args:
      points: float64 (n, 2), n >= 2.
      spacing: the largest step, metres.

    Returns:
      float64 (m, 2) with m >= 2.
    """
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    steps = max(int(np.ceil(arc[-1] / spacing - 1e-9)), 1)
    at = np.linspace(0.0, arc[-1], steps + 1)
    return np.stack([np.interp(at, arc, points[:, 0]), np.interp(at, arc, points[:, 1])], axis=1)


def _bezier(p0, p1, p2, p3, samples: int = 64) -> np.ndarray:
    t = np.linspace(0.0, 1.0, samples)[:, None]
    s = 1 - t  # products, not powers: `**` on arrays differs in the last bit across numpy versions
    return s * s * s * p0 + 3 * s * s * t * p1 + 3 * s * t * t * p2 + t * t * t * p3


def _hermite_path(start, start_dir, end, end_dir) -> np.ndarray:
    """A smooth curve leaving `start` along `start_dir` and reaching `end` along `end_dir`."""
    reach = 0.38 * math.hypot(*(end - start))
    return resample_polyline(_bezier(start, start + reach * start_dir, end - reach * end_dir, end))


def _road(rng: np.random.Generator, major: bool, signalized: bool, zero_speed: bool) -> dict:
    """Cross-section and speed of one road through an intersection."""
    if signalized:
        n = int(rng.choice([1, 2, 3], p=[0.1, 0.45, 0.45] if major else [0.3, 0.5, 0.2]))
    else:
        n = int(rng.choice([1, 2], p=[0.3, 0.7] if major else [0.6, 0.4]))
    return dict(
        n=n,
        lane_width=rng.uniform(3.3, 3.8),
        median=rng.uniform(2.0, 5.0) if (major and n >= 2 and rng.random() < 0.3) else 0.0,
        bike=bool(rng.random() < (0.45 if major else 0.2)),
        parking=bool(rng.random() < 0.7),
        speed=0.0 if zero_speed else float(rng.choice([35, 40, 45] if major else [25, 30, 35])),
    )


def _arm(rng, road: dict, angle: float, length: float, group: int, stop: bool, crosswalk_p: float) -> ArmSpec:
    n_out = n_in = road["n"]
    if n_out >= 2 and rng.random() < 0.35:
        n_in = n_out + 1 if rng.random() < 0.5 else n_out - 1  # a lane added or dropped
    return ArmSpec(
        angle=float(angle),
        n_out=n_out,
        n_in=min(n_in, 3),
        lane_width=road["lane_width"],
        median=road["median"],
        bike=road["bike"],
        parking=road["parking"] and rng.random() < 0.85,
        speed_mph=road["speed"],
        length=float(length),
        group=group,
        stop_sign=bool(stop),
        crosswalk=bool(rng.random() < crosswalk_p),
    )


def sample_arms(rng: np.random.Generator) -> tuple[tuple[ArmSpec, ...], bool]:
    """Draws an intersection layout: a 4-way or T, signalized or stop-controlled.

    Returns:
      (arms sorted by angle, signalized).
    """
    layout = rng.choice(4, p=[0.5, 0.2, 0.1, 0.2])  # signal-4, all-way-stop-4, signal-T, stop-T
    four_way = layout in (0, 1)
    signalized = layout in (0, 2)
    zero_speed = rng.random() < 0.15
    roads = [_road(rng, True, signalized, zero_speed), _road(rng, False, signalized, zero_speed)]
    base = rng.uniform(0, 2 * np.pi)
    slots = [0, 1, 2, 3]
    if not four_way:
        slots.remove(int(rng.choice([1, 3])))  # the T's stem stays on the minor road
    crosswalk_p = 0.85 if signalized or layout == 1 else 0.4
    arms = []
    for slot in slots:
        stop = (layout == 1) or (layout == 3 and slot % 2 == 1)
        angle = base + slot * np.pi / 2 + rng.uniform(-0.14, 0.14)
        arms.append(_arm(rng, roads[slot % 2], angle, rng.uniform(110.0, 124.0), slot % 2, stop, crosswalk_p))
    return tuple(arms), bool(signalized)


def _reach(centre: np.ndarray, angle: float, radius: float) -> float:
    """How far a ray from `centre` along `angle` runs before leaving the disc of `radius` at 0."""
    x, y = float(centre[0]), float(centre[1])
    along = x * math.cos(angle) + y * math.sin(angle)
    return -along + math.sqrt(max(along * along - (x * x + y * y) + radius * radius, 0.0))


def sample_second_arms(
    rng: np.random.Generator, corridor: ArmSpec, centre: np.ndarray
) -> tuple[tuple[ArmSpec, ...], bool, int]:
    """Draws the intersection at `centre`, the far end of the first intersection's arm `corridor`.

    Its arm back towards the first (ending at the origin) has the corridor's cross-section,
    lanes mirrored; a cross road goes off both sides and usually the corridor road carries on
    beyond. Arms end about MAP_RADIUS from the origin.

    Returns:
      (arms sorted by angle, signalized, index of the arm back towards the first).
    """
    signalized = bool(rng.random() < 0.5)
    cross = _road(rng, False, signalized, corridor.speed_mph == 0)
    stop_main = not signalized and rng.random() < 0.4  # all-way stop; else only the cross road stops
    crosswalk_p = 0.85 if signalized else 0.4
    back = dataclasses.replace(
        corridor,
        angle=corridor.angle + math.pi,
        n_out=corridor.n_in,
        n_in=corridor.n_out,
        length=float(np.hypot(centre[0], centre[1])),
        group=0,
        stop_sign=bool(stop_main),
        crosswalk=bool(rng.random() < crosswalk_p),
    )
    arms = [back]
    for turn in (0.5, -0.5):
        angle = corridor.angle + turn * math.pi + rng.uniform(-0.12, 0.12)
        length = _reach(centre, angle, rng.uniform(110.0, 124.0))
        arms.append(_arm(rng, cross, angle, length, 1, not signalized, crosswalk_p))
    if rng.random() < 0.7:
        road = dict(
            n=corridor.n_out,
            lane_width=corridor.lane_width,
            median=corridor.median,
            bike=corridor.bike,
            parking=corridor.parking,
            speed=corridor.speed_mph,
        )
        angle = corridor.angle + rng.uniform(-0.08, 0.08)
        arms.append(_arm(rng, road, angle, _reach(centre, angle, rng.uniform(110.0, 124.0)), 0, stop_main, crosswalk_p))
    order = sorted(range(len(arms)), key=lambda k: arms[k].angle % (2 * math.pi))
    return tuple(arms[k] for k in order), signalized, order.index(0)


def _curb_meet(arm_a: ArmSpec, arm_b: ArmSpec) -> tuple[float, float] | None:
    """Where arm_a's incoming-side curb meets arm_b's outgoing-side curb (arm_b is the next arm
    counter-clockwise): (distance along arm_a, distance along arm_b). None when (nearly) parallel.
    """
    # a * u_a + curb_in_a * n_a == b * u_b - curb_out_b * n_b, solved for (a, b) by Cramer's
    # rule (plain arithmetic, so the same bits under every numpy and BLAS).
    (ax, ay), (bx, by) = arm_a.u, -arm_b.u
    det = ax * by - bx * ay
    if abs(det) < 0.35:
        return None
    rx, ry = -arm_b.curb_out * arm_b.n - arm_a.curb_in * arm_a.n
    return float((rx * by - bx * ry) / det), float((ax * ry - rx * ay) / det)


def _split_counts(total_points: int, rng: np.random.Generator, low: int, high: int) -> np.ndarray:
    """Cut indices splitting a polyline of `total_points` into pieces of low..high points."""
    cuts = [0]
    while total_points - 1 - cuts[-1] > high:
        cuts.append(cuts[-1] + int(rng.integers(low, high)))
    cuts.append(total_points - 1)
    return np.array(cuts)


def _overlaps(cuts_a: np.ndarray, lo: int, hi: int) -> list[tuple[int, int, int]]:
    """Pieces of a cut list overlapping index range [lo, hi]: (piece, start, end) clipped."""
    out = []
    for piece in range(len(cuts_a) - 1):
        start, end = max(lo, cuts_a[piece]), min(hi, cuts_a[piece + 1])
        if end > start:
            out.append((piece, int(start), int(end)))
    return out


def _corner_stations(arms: tuple[ArmSpec, ...], radius: float):
    """Where each arm's straight curbs end: the corner arcs start `radius` beyond the meeting point.

    Returns:
      (corner_start_in, corner_start_out, corner, setbacks), float (num_arms,) each: stations on
      arm i's +n side (corner with arm i+1) and -n side (corner with arm i-1), the larger of
      the two, and where the lanes start (beyond the crosswalk).
    """
    num_arms = len(arms)
    corner_start_in = np.zeros(num_arms)  # on arm i's +n side (corner with arm i+1)
    corner_start_out = np.zeros(num_arms)  # on arm i's -n side (corner with arm i-1)
    for i in range(num_arms):
        j = (i + 1) % num_arms
        meet = _curb_meet(arms[i], arms[j])
        meet_i, meet_j = (None, None) if meet is None else meet
        corner_start_in[i] = np.nan if meet_i is None else meet_i + radius
        corner_start_out[j] = np.nan if meet_j is None else meet_j + radius
    corner = np.fmax(corner_start_in, corner_start_out)
    corner = np.where(np.isnan(corner), [a.lanes_edge() + 4.0 for a in arms], corner)
    corner_start_in = np.where(np.isnan(corner_start_in), corner, corner_start_in)
    corner_start_out = np.where(np.isnan(corner_start_out), corner, corner_start_out)
    setbacks = corner + CROSSWALK_WIDTH + 1.5
    return corner_start_in, corner_start_out, corner, setbacks


def _side_line(grid: np.ndarray, arm: ArmSpec, offset: float, inward: bool) -> np.ndarray:
    """The polyline at `offset` metres along arm.n over the arm's stations, inward or outward."""
    g = grid[::-1] if inward else grid
    return g[:, None] * arm.u + offset * arm.n


def _side_road_lines(
    features,
    ids,
    rng,
    arm: ArmSpec,
    side: str,
    count: int,
    sign: float,
    grid: np.ndarray,
    cuts: np.ndarray,
    center_line,
) -> dict:
    """Lines delimiting each lane of one side: index k is the line left of lane k; k = count its right.

    Returns:
      {k: (pieces [(id, g0, g1)], cuts)}; without a median, key 0 is the double yellow centre
      line, drawn once with the "in" side and passed back in as `center_line` for "out".
    """
    inward = side == "in"

    def add_line(offset, line_type, kind=MapFeatureKind.ROAD_LINE):
        pts = _side_line(grid, arm, sign * offset, inward)
        pieces = [
            (_add(features, ids, kind, line_type, pts[cuts[p] : cuts[p + 1] + 1]), cuts[p], cuts[p + 1])
            for p in range(len(cuts) - 1)
        ]
        return pieces, cuts

    lines = {}
    if arm.median == 0.0:
        if side == "in":  # one double yellow serves both directions; drawn once
            lines[0] = add_line(0.0, RoadLineType.SOLID_DOUBLE_YELLOW)
        else:
            lines[0] = center_line
    else:
        median_edge = _side_line(grid, arm, sign * arm.median / 2, inward)
        _add_pieces(features, ids, MapFeatureKind.ROAD_EDGE, RoadEdgeType.MEDIAN, median_edge, rng)
    for k in range(1, count):
        lines[k] = add_line(arm.median / 2 + k * arm.lane_width, RoadLineType.BROKEN_SINGLE_WHITE)
    lanes_outer = arm.median / 2 + count * arm.lane_width
    if arm.bike or arm.parking or rng.random() < 0.5:
        lines[count] = add_line(lanes_outer, RoadLineType.SOLID_SINGLE_WHITE)
    if arm.bike and arm.parking:
        add_line(lanes_outer + BIKE_WIDTH, RoadLineType.SOLID_SINGLE_WHITE)
    return lines


def _side_lanes(
    features,
    ids,
    arm: ArmSpec,
    i: int,
    side: str,
    count: int,
    sign: float,
    grid: np.ndarray,
    lane_cuts: np.ndarray,
    lane_segments: dict,
    lane_grid: dict,
) -> list[list[tuple[int, int, int]]]:
    """The lane features of one side (vehicle lanes, then a bike lane), cut at `lane_cuts`.

    Returns:
      per lane, its segments [(id, g0, g1)]; also recorded in lane_segments / lane_grid.
    """
    lane_ids = []
    lanes_outer = arm.median / 2 + count * arm.lane_width
    lane_offsets = [arm.median / 2 + (k + 0.5) * arm.lane_width for k in range(count)]
    lane_types = [LaneType.SURFACE_STREET] * count
    if arm.bike:
        lane_offsets.append(lanes_outer + BIKE_WIDTH / 2)
        lane_types.append(LaneType.BIKE_LANE)
    for k, (offset, lane_type) in enumerate(zip(lane_offsets, lane_types)):
        pts = _side_line(grid, arm, sign * offset, side == "in")
        segs = []
        for p in range(len(lane_cuts) - 1):
            g0, g1 = lane_cuts[p], lane_cuts[p + 1]
            speed = arm.speed_mph if lane_type == LaneType.SURFACE_STREET else 0.0
            fid = _add(features, ids, MapFeatureKind.LANE, lane_type, pts[g0 : g1 + 1], speed)
            segs.append((fid, int(g0), int(g1)))
        lane_segments[(i, side, k)] = segs
        lane_grid[(i, side, k)] = pts
        lane_ids.append(segs)
    return lane_ids


def _link_side_lanes(features, arm: ArmSpec, side: str, count: int, lane_ids, lines: dict, points_along: int) -> None:
    """Segment chains, neighbours and boundaries of one side's lanes."""
    for k, segs in enumerate(lane_ids):
        for p, (fid, g0, g1) in enumerate(segs):
            feat = _feature(features, fid)
            if p + 1 < len(segs):
                feat.exit_lanes.append(segs[p + 1][0])
                _feature(features, segs[p + 1][0]).entry_lanes.append(fid)
            last = g1 - g0
            vehicle = k < count
            if vehicle and k > 0:
                feat.left_neighbors.append((lane_ids[k - 1][p][0], 0, last, 0, last))
            if vehicle and k + 1 < count:
                feat.right_neighbors.append((lane_ids[k + 1][p][0], 0, last, 0, last))
            if not vehicle:
                continue
            for target, key in ((feat.left_boundaries, k), (feat.right_boundaries, k + 1)):
                if key not in lines:
                    continue
                (line_ids, cuts) = lines[key]
                line_type = _feature(features, line_ids[0][0]).type
                # The centre line is drawn inward (the incoming lanes' direction).
                flip = key == 0 and side == "out" and arm.median == 0.0
                lo, hi = (points_along - 1 - g1, points_along - 1 - g0) if flip else (g0, g1)
                for piece, start, end in _overlaps(cuts, lo, hi):
                    a, b = (hi - end, hi - start) if flip else (start - lo, end - lo)
                    target.append((a, b, line_ids[piece][0], line_type))


def _side_curb(
    features,
    ids,
    rng,
    arm: ArmSpec,
    side: str,
    count: int,
    sign: float,
    setback: float,
    corner_start: float,
    has_spur: bool,
    parking: list,
    sidewalks: list,
) -> None:
    """What lies at and beyond one side's curb: parking spots, a parking lot, the sidewalk, a driveway."""
    inward = side == "in"
    u, n = arm.u, arm.n
    curb = arm.side_curb(count)
    bike_parking = arm.median / 2 + count * arm.lane_width + (BIKE_WIDTH if arm.bike else 0.0)
    if arm.parking:
        spacing = rng.uniform(6.3, 7.5)
        stations = np.arange(setback + 6.0, arm.length - 3.0, spacing)
        heading = arm.angle + (np.pi if inward else 0.0)
        spot_xy = stations[:, None] * u + sign * (bike_parking + PARKING_WIDTH / 2) * n
        parking.append(np.column_stack([spot_xy, np.full(len(stations), heading)]))
    lot_start, lot_end = setback + 15.0, min(arm.length - 5.0, setback + rng.uniform(40.0, 75.0))
    if not has_spur and lot_end - lot_start > 12.0 and rng.random() < 0.35:
        # An off-street parking lot behind the sidewalk: rows of stalls facing the road
        # or away from it, with a driveway across the sidewalk.
        stations = np.arange(lot_start, lot_end, rng.uniform(2.6, 2.9))
        for row in range(int(rng.integers(1, 4))):
            offset = curb + SIDEWALK_OFFSET + 5.0 + row * 5.5
            heading = arm.angle + sign * (math.pi / 2 if row % 2 else -math.pi / 2)
            spot_xy = stations[:, None] * u + sign * offset * n
            parking.append(np.column_stack([spot_xy, np.full(len(stations), heading)]))
        gate = [(lot_start - 6.0, curb), (lot_start, curb), (lot_start, curb + 4.5), (lot_start - 6.0, curb + 4.5)]
        _add(features, ids, MapFeatureKind.DRIVEWAY, 0, np.array([a * u + sign * c * n for a, c in gate]))
    walk0 = corner_start * u + sign * (curb + SIDEWALK_OFFSET) * n
    walk1 = arm.length * u + sign * (curb + SIDEWALK_OFFSET) * n
    sidewalks.append(np.stack([walk0, walk1]))
    if rng.random() < 0.35 and arm.length - setback > 25.0:  # a driveway crossing the sidewalk
        station = rng.uniform(setback + 10.0, arm.length - 8.0)
        width = rng.uniform(4.0, 7.0)
        corners = [(station, curb), (station + width, curb), (station + width, curb + 4.5), (station, curb + 4.5)]
        poly = np.array([a * u + sign * c * n for a, c in corners])
        _add(features, ids, MapFeatureKind.DRIVEWAY, 0, poly)


def _add_crosswalk(features, ids, arm: ArmSpec, corner: float) -> np.ndarray:
    """The arm's crosswalk polygon; returns the pedestrians' crossing line (2, 2) along its middle."""
    u, n = arm.u, arm.n
    near = corner + 0.5
    far = near + CROSSWALK_WIDTH
    corners = [(near, -arm.curb_out), (near, arm.curb_in), (far, arm.curb_in), (far, -arm.curb_out)]
    _add(features, ids, MapFeatureKind.CROSSWALK, 0, np.array([a * u + c * n for a, c in corners]))
    mid = (near + far) / 2
    return np.stack([mid * u - (arm.curb_out + 1.0) * n, mid * u + (arm.curb_in + 1.0) * n])


def _add_corner_curbs(features, ids, rng, arms, corner_start_in, corner_start_out) -> None:
    """Corner curbs: arm i's incoming-side curb inwards, around the corner, out along arm i+1."""
    num_arms = len(arms)
    for i in range(num_arms):
        j = (i + 1) % num_arms
        a, b = arms[i], arms[j]
        start = corner_start_in[i] * a.u + a.curb_in * a.n
        end = corner_start_out[j] * b.u - b.curb_out * b.n
        arc = _hermite_path(start, -a.u, end, b.u)
        straight_in = np.linspace(a.length, corner_start_in[i], 2)[:, None] * a.u + a.curb_in * a.n
        straight_out = np.linspace(corner_start_out[j], b.length, 2)[:, None] * b.u - b.curb_out * b.n
        edge = np.concatenate([resample_polyline(straight_in)[:-1], arc, resample_polyline(straight_out)[1:]])
        _add_pieces(features, ids, MapFeatureKind.ROAD_EDGE, RoadEdgeType.BOUNDARY, edge, rng)


def _add_stop_signs(features, ids, arms, setbacks, lane_segments) -> None:
    """A stop sign at the entry of each stop-controlled arm, controlling its incoming lanes."""
    for i, arm in enumerate(arms):
        if arm.stop_sign:
            station = setbacks[i] + 1.0
            position = station * arm.u + (arm.curb_in - 0.3) * arm.n
            controlled = [lane_segments[(i, "in", k)][-1][0] for k in range(arm.n_in)]
            _add(features, ids, MapFeatureKind.STOP_SIGN, 0, position[None, :], stop_sign_lanes=controlled)


def _add_speed_bumps(features, ids, rng, arms, setbacks) -> None:
    """Zero to three speed bumps across one direction of the longer arms."""
    long_arms = [i for i, arm in enumerate(arms) if arm.length - setbacks[i] > 35.0]
    for _ in range(int(rng.choice([0, 1, 2, 3], p=[0.35, 0.3, 0.2, 0.15])) if long_arms else 0):
        i = long_arms[int(rng.integers(len(long_arms)))]
        arm = arms[i]
        station = rng.uniform(setbacks[i] + 20.0, arm.length - 10.0)
        depth = rng.uniform(1.0, 3.5)
        side_in = rng.random() < 0.5
        inner, outer = (
            (arm.median / 2, arm.median / 2 + arm.n_in * arm.lane_width)
            if side_in
            else (
                -arm.median / 2 - arm.n_out * arm.lane_width,
                -arm.median / 2,
            )
        )
        corners = [(station, inner), (station, outer), (station + depth, outer), (station + depth, inner)]
        _add(features, ids, MapFeatureKind.SPEED_BUMP, 0, np.array([s * arm.u + c * arm.n for s, c in corners]))


def build_network(
    arms: tuple[ArmSpec, ...], signalized: bool, rng: np.random.Generator, ids=None, origin=(0.0, 0.0)
) -> RoadNetwork:
    """Builds every map feature and route of the intersection described by `arms`.

    The parts draw from `rng` in a fixed order (a scene's bytes depend on it): corner stations,
    then per arm and side (in, out) the lane cuts (and a side street), the line cuts, road lines,
    lanes and what lies at the curb, then the arm's crosswalk; corner curbs; connectors; side
    streets; stop signs; speed bumps.

    Args:
      arms: arm specs sorted counter-clockwise.
      signalized: whether connectors are signal-controlled (for the returned network only).
      rng: the scene's random generator.
      ids: the feature id source to share with another intersection (default: a new one).
      origin: where this intersection's centre will sit in the map frame (side streets keep
        within MAP_RADIUS of the map's origin); the network itself is built around (0, 0).

    Returns:
      The RoadNetwork.
    """
    ids = ids or _Ids(rng)
    origin = np.asarray(origin, np.float64)
    features: list[Feature] = []
    radius = rng.uniform(*CORNER_RADIUS)
    corner_start_in, corner_start_out, corner, setbacks = _corner_stations(arms, radius)

    lane_segments: dict[tuple, list[tuple[int, int, int]]] = {}  # (arm, side, lane) -> [(id, g0, g1)]
    lane_grid: dict[tuple, np.ndarray] = {}
    parking, sidewalks, crossings = [], [], []
    spurs: list[tuple] = []

    for i, arm in enumerate(arms):
        end = max(arm.length, setbacks[i] + 2.0)  # a short corridor arm keeps a stub of lane
        points_along = max(int(np.ceil((end - setbacks[i]) / SPACING)), 4) + 1
        grid = np.linspace(setbacks[i], end, points_along)  # along-arm stations, inward first
        center_line = None
        for side, count, sign in (("in", arm.n_in, 1.0), ("out", arm.n_out, -1.0)):
            lane_cuts = _split_counts(points_along, rng, 10, 50)
            if count >= 1 and points_along > 130 and rng.random() < 0.6:
                # A side street branches off to the right of this side's traffic here.
                centre = int(rng.integers(60, points_along - 60))
                forced = np.array([centre - SPUR_HALF, centre + SPUR_HALF])
                far = np.min(np.abs(lane_cuts[:, None] - forced[None, :]), axis=1) > 6
                far[[0, -1]] = True
                lane_cuts = np.unique(np.concatenate([lane_cuts[far], forced]))
                spurs.append((i, side, centre, count))
            line_cuts = _split_counts(points_along, rng, 25, 120)
            lines = _side_road_lines(features, ids, rng, arm, side, count, sign, grid, line_cuts, center_line)
            if side == "in" and arm.median == 0.0:
                center_line = lines[0]
            lane_ids = _side_lanes(features, ids, arm, i, side, count, sign, grid, lane_cuts, lane_segments, lane_grid)
            _link_side_lanes(features, arm, side, count, lane_ids, lines, points_along)
            has_spur = bool(spurs) and spurs[-1][:2] == (i, side)
            _side_curb(
                features,
                ids,
                rng,
                arm,
                side,
                count,
                sign,
                setbacks[i],
                corner_start_in[i] if side == "in" else corner_start_out[i],
                has_spur,
                parking,
                sidewalks,
            )
        if arm.crosswalk:
            crossings.append(_add_crosswalk(features, ids, arm, corner[i]))

    _add_corner_curbs(features, ids, rng, arms, corner_start_in, corner_start_out)
    routes = _build_connectors(arms, features, ids, lane_segments, lane_grid, setbacks, rng)
    for number, (i, side, centre, count) in enumerate(spurs):
        routes += _build_spur(
            number,
            arms[i],
            i,
            side,
            centre,
            count,
            features,
            ids,
            lane_segments,
            lane_grid,
            rng,
            parking,
            sidewalks,
            origin,
        )
    _add_stop_signs(features, ids, arms, setbacks, lane_segments)
    _add_speed_bumps(features, ids, rng, arms, setbacks)

    return RoadNetwork(
        arms=arms,
        features=features,
        routes=routes,
        setbacks=setbacks,
        parking_spots=np.concatenate(parking) if parking else np.zeros((0, 3)),
        sidewalks=np.stack(sidewalks),
        crossings=np.stack(crossings) if crossings else np.zeros((0, 2, 2)),
        signalized=(bool(signalized),),
        lane_segments=lane_segments,
    )


SECOND_KEYS = 100_000  # added to the second intersection's lane keys to keep them apart


def sample_network(rng: np.random.Generator, two_junctions_p: float = 0.9) -> RoadNetwork:
    """Draws and builds a road network: one intersection, often with a second down one arm.

    Args:
      rng: the scene's generator.
      two_junctions_p: chance of a second intersection, 76-96 m from the first.

    Returns:
      The RoadNetwork.
    """
    arms, signalized = sample_arms(rng)
    if rng.random() >= two_junctions_p:
        return build_network(arms, signalized, rng)
    c = int(rng.integers(len(arms)))
    half = rng.uniform(38.0, 48.0)
    centre = -half * arms[c].u  # the first intersection's; the second is at +half * u
    arms = tuple(
        dataclasses.replace(arm, length=half if i == c else _reach(centre, arm.angle, arm.length))
        for i, arm in enumerate(arms)
    )
    arms_b, signalized_b, back = sample_second_arms(rng, arms[c], -centre)
    ids = _Ids(rng)
    first = shift_network(build_network(arms, signalized, rng, ids, origin=centre), centre)
    second = shift_network(build_network(arms_b, signalized_b, rng, ids, origin=-centre), -centre)
    return join_networks(first, second, c, back)


def shift_network(net: RoadNetwork, offset: np.ndarray) -> RoadNetwork:
    """The network moved by `offset` (2,); its features move in place."""
    spots = net.parking_spots.copy()
    spots[:, :2] += offset
    for f in net.features:  # features are still under construction (mutable)
        f.points = f.points + offset
    return dataclasses.replace(
        net,
        routes=[dataclasses.replace(r, points=r.points + offset) for r in net.routes],
        parking_spots=spots,
        sidewalks=net.sidewalks + offset,
        crossings=net.crossings + offset,
    )


def join_networks(first: RoadNetwork, second: RoadNetwork, arm_a: int, arm_b: int) -> RoadNetwork:
    """Joins two intersections (in one frame) whose arms `arm_a` and `arm_b` meet end to end.

    The second's arm indices and lane keys are shifted past the first's. The corridor lanes are
    linked (exit/entry lanes), and routes ending on the corridor name the other intersection's
    routes that carry on (`next_key`).
    """
    by_id = {f.id: f for f in first.features + second.features}
    corridor = first.arms[arm_a]
    bike = 1 if corridor.bike else 0
    for count, out_net, out_arm, in_net, in_arm in (
        (corridor.n_out + bike, first, arm_a, second, arm_b),
        (corridor.n_in + bike, second, arm_b, first, arm_a),
    ):
        for k in range(count):
            last = out_net.lane_segments[(out_arm, "out", k)][-1][0]
            head = in_net.lane_segments[(in_arm, "in", k)][0][0]
            by_id[last].exit_lanes.append(head)
            by_id[head].entry_lanes.append(last)
    shift = len(first.arms)

    def onward(r: Route, out_arm: int, in_arm: int, in_offset: int, own_offset: int) -> int:
        arm, side, lane = r.out_key // 100, (r.out_key // 10) % 10, r.out_key % 10
        if r.out_key < 10_000 and arm == out_arm and side == 1 and not r.spur:
            return _lane_key(in_arm, 0, lane) + in_offset  # down the corridor
        return r.next_key + own_offset if r.next_key >= 0 else -1

    routes = [dataclasses.replace(r, next_key=onward(r, arm_a, arm_b, SECOND_KEYS, 0)) for r in first.routes]
    for r in second.routes:
        routes.append(
            dataclasses.replace(
                r,
                arm_in=r.arm_in + shift,
                arm_out=r.arm_out + shift,
                in_key=r.in_key + SECOND_KEYS,
                out_key=r.out_key + SECOND_KEYS,
                junction=1,
                next_key=onward(r, arm_b, arm_a, 0, SECOND_KEYS),
            )
        )
    return RoadNetwork(
        arms=first.arms + second.arms,
        features=first.features + second.features,
        routes=routes,
        setbacks=np.concatenate([first.setbacks, second.setbacks]),
        parking_spots=np.concatenate([first.parking_spots, second.parking_spots]),
        sidewalks=np.concatenate([first.sidewalks, second.sidewalks]),
        crossings=np.concatenate([first.crossings, second.crossings]),
        signalized=first.signalized + second.signalized,
        lane_segments={
            **first.lane_segments,
            **{(a + shift, side, k): v for (a, side, k), v in second.lane_segments.items()},
        },
    )


def _add(features, ids, kind, type_, points, speed=0.0, stop_sign_lanes=()) -> int:
    fid = ids()
    features.append(
        Feature(
            fid,
            int(kind),
            int(type_),
            np.asarray(points, np.float64),
            float(speed),
            stop_sign_lanes=list(stop_sign_lanes),
        )
    )
    return fid


def _feature(features: list[Feature], fid: int) -> Feature:
    # Ids increase in build order, so a binary search over the list finds any feature.
    lo, hi = 0, len(features) - 1
    while lo <= hi:
        mid = (lo + hi) // 2
        if features[mid].id < fid:
            lo = mid + 1
        elif features[mid].id > fid:
            hi = mid - 1
        else:
            return features[mid]
    raise KeyError(fid)


def _turn_kind(arm_in: ArmSpec, arm_out: ArmSpec) -> int | None:
    """STRAIGHT, LEFT or RIGHT for driving in along `arm_in` and out along `arm_out` (None: U-turn)."""
    delta = wrap_angle(arm_out.angle - arm_in.angle - math.pi)
    if abs(delta) < math.radians(35):
        return STRAIGHT
    if abs(delta) > math.radians(150):
        return None
    return LEFT if delta > 0 else RIGHT


def _build_connectors(arms, features, ids, lane_segments, lane_grid, setbacks, rng) -> list[Route]:
    """Adds the connector lanes through the intersection and returns the routes they make."""
    routes = []
    for i, arm_in in enumerate(arms):
        for j, arm_out in enumerate(arms):
            if i == j:
                continue
            turn = _turn_kind(arm_in, arm_out)
            if turn is None:
                continue
            pairs = []
            if turn == STRAIGHT:
                pairs = [(k, min(k, arm_out.n_out - 1)) for k in range(arm_in.n_in)]
                if arm_in.bike and arm_out.bike:
                    pairs.append((arm_in.n_in, arm_out.n_out))  # bike lanes are the last index
            elif turn == LEFT:
                pairs = [(0, 0)]
                if arm_in.n_in >= 3 and arm_out.n_out >= 2:
                    pairs.append((1, 1))  # a double left turn on wide roads
            else:
                pairs = [(arm_in.n_in - 1, arm_out.n_out - 1)]
            for k_in, k_out in pairs:
                bike = k_in == arm_in.n_in
                in_segs = lane_segments[(i, "in", k_in)]
                out_segs = lane_segments[(j, "out", k_out)]
                in_pts = lane_grid[(i, "in", k_in)]
                out_pts = lane_grid[(j, "out", k_out)]
                path = _hermite_path(in_pts[-1], -arm_in.u, out_pts[0], arm_out.u)
                speed = 0.0 if bike else min(arm_in.speed_mph, arm_out.speed_mph)
                lane_type = LaneType.BIKE_LANE if bike else LaneType.SURFACE_STREET
                cid = _add(features, ids, MapFeatureKind.LANE, lane_type, path, speed)
                connector = features[-1]
                connector.entry_lanes.append(in_segs[-1][0])
                connector.exit_lanes.append(out_segs[0][0])
                _feature(features, in_segs[-1][0]).exit_lanes.append(cid)
                _feature(features, out_segs[0][0]).entry_lanes.append(cid)
                points = np.concatenate([in_pts, path[1:], out_pts[1:]])
                arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
                s_stop = float(arc[len(in_pts) - 1])
                s_exit = float(arc[len(in_pts) + len(path) - 2])
                routes.append(
                    Route(
                        points=points,
                        arc=arc,
                        s_stop=s_stop,
                        s_exit=s_exit,
                        in_key=_lane_key(i, 0, k_in),
                        out_key=_lane_key(j, 1, k_out),
                        connector_id=cid,
                        turn=turn,
                        arm_in=i,
                        arm_out=j,
                        bike=bike,
                        speed_mph=arm_in.speed_mph,
                        stop_sign=arm_in.stop_sign,
                    )
                )
    return routes


def _lane_key(arm: int, side: int, lane: int) -> int:
    return arm * 100 + side * 10 + lane


def _add_pieces(features, ids, kind, type_, points, rng, low: int = 40, high: int = 200) -> list[int]:
    """Adds a long polyline as several features sharing end points (WOMD splits its edges)."""
    cuts = _split_counts(len(points), rng, low, high)
    return [_add(features, ids, kind, type_, points[a : b + 1]) for a, b in zip(cuts[:-1], cuts[1:])]


def _chain_lane(features, ids, points, speed, rng) -> list[int]:
    """Adds a lane as a chain of short segments linked by entry/exit ids."""
    cuts = _split_counts(len(points), rng, 10, 60)
    segs = [
        _add(features, ids, MapFeatureKind.LANE, LaneType.SURFACE_STREET, points[a : b + 1], speed)
        for a, b in zip(cuts[:-1], cuts[1:])
    ]
    for a, b in zip(segs[:-1], segs[1:]):
        _feature(features, a).exit_lanes.append(b)
        _feature(features, b).entry_lanes.append(a)
    return segs


def _build_spur(
    number, arm, i, side, centre, count, features, ids, lane_segments, lane_grid, rng, parking, sidewalks, origin
) -> list[Route]:
    """A two-lane side street off the outer lane of one side of an arm, with right turns in and out.

    Its incoming lane stops at a stop sign. Returns the routes that leave the side street (and,
    on incoming sides, those that turn into it).
    """
    main = lane_grid[(i, side, count - 1)]
    segs = lane_segments[(i, side, count - 1)]
    travel = main[1] - main[0]
    travel = travel / math.hypot(*travel)
    away = np.array([travel[1], -travel[0]])  # right of the main traffic
    lane_offset = arm.median / 2 + (count - 0.5) * arm.lane_width
    base = main[centre] + away * (arm.side_curb(count) - lane_offset)
    width = rng.uniform(3.0, 3.5)
    park = bool(rng.random() < 0.5)
    curb = width + (PARKING_WIDTH if park else 0.0)
    length = rng.uniform(30.0, 55.0)  # short enough not to reach a neighbouring road
    while length > 20.0 and math.hypot(*(origin + base + length * away)) > MAP_RADIUS:
        length -= 5.0
    if length <= 20.0:
        return []
    start = 3.0
    along = np.linspace(start, length, int(np.ceil((length - start) / SPACING)) + 1)
    out_pts = base + along[:, None] * away - (width / 2) * travel
    in_pts = base + along[::-1, None] * away + (width / 2) * travel
    speed = 0.0 if arm.speed_mph == 0 else 25.0
    out_segs = _chain_lane(features, ids, out_pts, speed, rng)
    in_segs = _chain_lane(features, ids, in_pts, speed, rng)
    if rng.random() < 0.5:
        _add_pieces(
            features,
            ids,
            MapFeatureKind.ROAD_LINE,
            RoadLineType.SOLID_DOUBLE_YELLOW,
            base + along[:, None] * away,
            rng,
            30,
            150,
        )
    for sign in (-1.0, 1.0):
        edge = resample_polyline(np.stack([base + sign * curb * travel, base + length * away + sign * curb * travel]))
        _add_pieces(features, ids, MapFeatureKind.ROAD_EDGE, RoadEdgeType.BOUNDARY, edge, rng)
        walk = [
            base + 2.0 * away + sign * (curb + SIDEWALK_OFFSET) * travel,
            base + length * away + sign * (curb + SIDEWALK_OFFSET) * travel,
        ]
        sidewalks.append(np.stack(walk))
        if park:
            stations = np.arange(8.0, length - 3.0, rng.uniform(6.3, 7.5))
            heading = math.atan2(away[1], away[0]) + (math.pi if sign > 0 else 0.0)
            xy = base + stations[:, None] * away + sign * (width + PARKING_WIDTH / 2) * travel
            parking.append(np.column_stack([xy, np.full(len(stations), heading)]))
    stop_at = base + start * away + (curb - 0.3) * travel
    _add(features, ids, MapFeatureKind.STOP_SIGN, 0, stop_at[None, :], stop_sign_lanes=[in_segs[-1]])

    seg_before = next(fid for fid, g0, g1 in segs if g1 == centre - SPUR_HALF)
    seg_after = next(fid for fid, g0, g1 in segs if g0 == centre + SPUR_HALF)
    turn_in = _hermite_path(main[centre - SPUR_HALF], travel, out_pts[0], away)
    turn_out = _hermite_path(in_pts[-1], -away, main[centre + SPUR_HALF], travel)
    routes = []
    # Leaving the side street, vehicles join the main lane this far along it. Onto an incoming
    # lane their route stops there and carries on along the main road's routes (which stop at
    # the intersection); onto an outgoing lane they follow it as routes through the
    # intersection do.
    join = math.hypot(*(main[centre + SPUR_HALF] - main[0]))
    merge_tail = main[centre + SPUR_HALF : centre + SPUR_HALF + 1] if side == "in" else main[centre + SPUR_HALF :]
    for path, entry, exit_, tail_in, tail_out, leaving in (
        (turn_in, seg_before, out_segs[0], main[: centre - SPUR_HALF + 1], out_pts, False),
        (turn_out, in_segs[-1], seg_after, in_pts, merge_tail, True),
    ):
        cid = _add(features, ids, MapFeatureKind.LANE, LaneType.SURFACE_STREET, path, speed)
        features[-1].entry_lanes.append(entry)
        features[-1].exit_lanes.append(exit_)
        _feature(features, entry).exit_lanes.append(cid)
        _feature(features, exit_).entry_lanes.append(cid)
        if not leaving and side == "out":
            continue  # vehicles on outgoing main lanes are placed by their own routes
        points = np.concatenate([tail_in, path[1:], tail_out[1:]])
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        key = 10_000 + number * 10
        routes.append(
            Route(
                points=points,
                arc=arc,
                s_stop=float(arc[len(tail_in) - 1]),
                s_exit=float(arc[len(tail_in) + len(path) - 2]),
                in_key=key if leaving else _lane_key(i, 0 if side == "in" else 1, count - 1),
                out_key=_lane_key(i, 1, count - 1) if leaving and side == "out" else key + (1 if leaving else 2),
                connector_id=cid,
                turn=RIGHT,
                arm_in=i,
                arm_out=i,
                bike=False,
                speed_mph=speed if leaving else arm.speed_mph,
                stop_sign=leaving,
                spur=True,
                next_key=_lane_key(i, 0, count - 1) if leaving and side == "in" else -1,
                next_offset=join if leaving and side == "in" else 0.0,
                out_offset=join if leaving and side == "out" else 0.0,
            )
        )
    return routes
