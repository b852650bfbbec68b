"""Agent motion on a synthetic road network: vehicles (IDM car following), pedestrians, cyclists.

Everything is in the network's local frame. Trajectories are full (every step defined);
`observe` then decides which states the SDC saw.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from kraken.scene.codes import ObjectType
from kraken.scene.timeline import STEP_SECONDS
from kraken.synth.roads import LEFT, RIGHT, STRAIGHT, RoadNetwork, Route
from kraken.synth.signals import is_caution, must_stop

__all__ = [
    "Agents",
    "place_vehicles",
    "simulate_vehicles",
    "continuations",
    "route_poses",
    "parked_vehicles",
    "pedestrians",
    "cyclists",
    "vehicle_sizes",
    "observe",
    "concat_agents",
]

MAX_SPEED = 18.0
TURN_SPEED = 6.5
NO_SIGNAL = -1
VISIBLE_RANGE = 75.0
TURN_WEIGHT = {STRAIGHT: 3.0, LEFT: 1.0, RIGHT: 1.0}  # straight on more often than turns


@dataclasses.dataclass(frozen=True)
class Agents:
    """Full trajectories of a group of agents, (num_agents, num_steps) unless noted.

    Attributes:
      object_type: int8 (n,).
      xy: float64 (n, t, 2) box centres, local frame.
      heading: float64 (n, t).
      size: float64 (n, 3) length, width, height.
      present: bool (n, t) whether the agent exists (False once it has driven off the map).
      moving: bool (n,) whether it moves at all (candidates for the SDC and predictions).
      route: int (n,) route index for route-following agents, -1 otherwise.
    """

    object_type: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    size: np.ndarray
    present: np.ndarray
    moving: np.ndarray
    route: np.ndarray

    @property
    def count(self) -> int:
        return len(self.object_type)


def exact(function, x: np.ndarray) -> np.ndarray:
    """Applies a `math` function elementwise.

    numpy's vectorised sin/cos/exp differ in the last bit between numpy versions (SIMD kernels);
    the C library's are the same under both, so the output bytes do not depend on numpy.
    """
    x = np.asarray(x, np.float64)
    return np.fromiter(map(function, x.ravel()), np.float64, x.size).reshape(x.shape)


def vehicle_sizes(count: int, rng: np.random.Generator) -> np.ndarray:
    """Length, width, height of `count` vehicles: mostly cars (~4.7 x 2.1 m), some trucks."""
    truck = rng.random(count) < 0.07
    length = np.where(truck, rng.uniform(6.5, 12.0, count), np.clip(rng.normal(4.75, 0.4, count), 3.9, 5.9))
    width = np.where(truck, rng.uniform(2.4, 2.6, count), np.clip(rng.normal(2.07, 0.1, count), 1.8, 2.4))
    height = np.where(truck, rng.uniform(2.8, 3.8, count), np.clip(rng.normal(1.65, 0.2, count), 1.4, 2.3))
    return np.stack([length, width, height], axis=1)


def place_vehicles(net: RoadNetwork, rng: np.random.Generator, mean_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Puts moving vehicles on the incoming and outgoing lanes.

    Vehicles on an incoming lane pick a route from it (straight more often than turns);
    vehicles on an outgoing lane are placed as if they had come through on some route ending
    there.

    Returns:
      (route index (n,), arc-length position along the route (n,)).
    """
    routes = [r for r in net.routes]
    vehicle_routes = [k for k, r in enumerate(routes) if not r.bike]
    by_in: dict[int, list[int]] = {}
    by_out: dict[int, list[int]] = {}
    for k in vehicle_routes:
        by_in.setdefault(routes[k].in_key, []).append(k)
        if not routes[k].spur:
            by_out.setdefault(routes[k].out_key, []).append(k)
    chosen, positions = [], []
    for key in sorted(by_in):
        options = by_in[key]
        weights = np.array([TURN_WEIGHT[routes[k].turn] for k in options])
        lane_length = routes[options[0]].s_stop
        distance = rng.uniform(0.5, 20.0)  # behind the stop line, front vehicle first
        while distance < lane_length - 3.0:
            chosen.append(options[int(rng.choice(len(options), p=weights / weights.sum()))])
            positions.append(lane_length - distance)
            distance += 6.5 + rng.exponential(mean_gap)
    for key in sorted(by_out):
        options = by_out[key]
        route = routes[options[0]]
        lane_length = route.length - route.s_exit
        along = rng.uniform(2.0, 25.0)
        while along < lane_length - 10.0:
            k = options[int(rng.integers(len(options)))]
            chosen.append(k)
            positions.append(routes[k].s_exit + along)
            along += 6.5 + rng.exponential(mean_gap)
    return np.array(chosen, int), np.array(positions, float)


def _desired_speed(routes: list[Route], route_index: np.ndarray, speed_mph: np.ndarray, rng) -> np.ndarray:
    limit = speed_mph * 0.44704
    unposted = rng.uniform(9.0, 14.0, len(route_index))
    base = np.where(limit > 0, limit * rng.uniform(0.85, 1.2, len(route_index)), unposted)
    return np.minimum(base, MAX_SPEED * rng.uniform(0.9, 1.0, len(route_index)))


def continuations(net: RoadNetwork, route_index: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The route each vehicle takes on where its own ends (down the corridor), or -1.

    Returns:
      int (n,) route indices.
    """
    by_in: dict[int, list[int]] = {}
    for k, r in enumerate(net.routes):
        if not r.bike and not r.spur:
            by_in.setdefault(r.in_key, []).append(k)
    out = np.full(len(route_index), -1)
    for a, k in enumerate(route_index):
        options = by_in.get(net.routes[k].next_key, [])
        if options:
            weights = np.array([TURN_WEIGHT[net.routes[o].turn] for o in options])
            out[a] = options[int(rng.choice(len(options), p=weights / weights.sum()))]
    return out


def simulate_vehicles(
    net: RoadNetwork,
    route_index: np.ndarray,
    then: np.ndarray,
    s_start: np.ndarray,
    lengths: np.ndarray,
    signal_of_route: np.ndarray,
    signal_states: np.ndarray,
    num_steps: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Drives vehicles along their routes with the intelligent driver model, all at once per step.

    Each vehicle follows the nearest vehicle ahead on its incoming lane (until it clears the
    intersection), on its outgoing lane, or on the lane its outgoing lane runs into; stops at
    its stop line for a red light or a yellow it can stop for; and at a stop sign waits until
    it has stood still for a moment. A vehicle reaching the end of its route carries on along
    its `then` route (through the second intersection), if it has one.

    Args:
      net: the road network.
      route_index: int (n,) route of each vehicle at the first step.
      then: int (n,) route it carries on along afterwards, or -1.
      s_start: float64 (n,) arc-length position at the first step.
      lengths: float64 (n,) vehicle lengths.
      signal_of_route: int (num_routes,) row in `signal_states` of each route's connector, or -1.
      signal_states: int8 (m, num_steps) the true signal states.
      num_steps: steps to simulate.
      rng: the scene's generator.

    Returns:
      (route int (n, num_steps), arc-length position along it float64 (n, num_steps)).
    """
    routes = net.routes
    n = len(route_index)
    if n == 0:
        return np.zeros((0, num_steps), int), np.zeros((0, num_steps))
    r_stop = np.array([r.s_stop for r in routes])
    r_exit = np.array([r.s_exit for r in routes])
    r_lane_start = np.array([r.s_exit - r.out_offset for r in routes])  # where the out lane starts, in route arc
    r_next_offset = np.array([r.next_offset for r in routes])
    r_length = np.array([r.length for r in routes])
    r_in = np.array([r.in_key for r in routes])
    r_out = np.array([r.out_key for r in routes])
    r_next = np.array([r.next_key for r in routes])
    r_turning = np.array([r.turn != STRAIGHT for r in routes])
    r_sign = np.array([r.stop_sign for r in routes])
    chained = bool((then >= 0).any())

    v_desired = _desired_speed(routes, route_index, np.array([routes[k].speed_mph for k in route_index]), rng)
    accel = rng.uniform(1.2, 2.5, n)
    brake = rng.uniform(2.0, 3.0, n)
    headway = rng.uniform(1.0, 1.8, n)
    min_gap = rng.uniform(1.5, 3.0, n)
    hold = rng.uniform(0.8, 2.5, n)  # seconds a vehicle stands at a stop sign
    half_lengths = (lengths[:, None] + lengths[None, :]) / 2
    not_self = ~np.eye(n, dtype=bool)

    cur, then = route_index.copy(), then.copy()
    s = s_start.astype(np.float64).copy()
    released = ~r_sign[cur] | (s > r_stop[cur] - lengths / 2 - 1.0)
    stood = np.zeros(n)
    out_route = np.zeros((n, num_steps), int)
    out = np.zeros((n, num_steps))
    v = v_desired * rng.uniform(0.6, 1.0, n)  # provisional; capped by the gaps at step 0
    rows = np.arange(n)
    switched = True
    for t in range(num_steps):
        if switched:  # pairs sharing a lane change only when a vehicle moves on to its next route
            s_stop, s_exit, in_key, out_key = r_stop[cur], r_exit[cur], r_in[cur], r_out[cur]
            lane_start = r_lane_start[cur]
            exit_shift = lane_start[None, :] - lane_start[:, None]
            same_in = (in_key[:, None] == in_key[None, :]) & not_self
            same_out = (out_key[:, None] == out_key[None, :]) & not_self
            into = r_next[cur][:, None] == in_key[None, :] if chained else None
            switched = False
        ahead = s[None, :] - s[:, None]  # [follower, leader]
        on_in = same_in & (ahead > 0) & (s < s_stop + 2.0)[:, None] & (s < s_exit)[None, :]
        on_out = same_out & (ahead - exit_shift > 0) & (s > s_stop)[None, :]
        along = np.where(on_in, ahead, np.where(on_out, ahead - exit_shift, np.inf))
        if chained:
            # Leaders on the lane the follower's route runs into, not yet through their junction.
            behind = (r_length[cur] - s - r_next_offset[cur])[:, None] + s[None, :]
            along = np.where(into & (s < s_exit)[None, :] & (behind > 0), np.minimum(along, behind), along)
        leader = np.argmin(along, axis=1)
        gap = along[rows, leader] - half_lengths[rows, leader]

        to_stop = s_stop - s - lengths / 2 - 0.5
        signal_row = signal_of_route[cur]
        state = signal_states[np.maximum(signal_row, 0), t] if len(signal_states) else np.zeros(n, np.int8)
        red = (signal_row >= 0) & (must_stop(state) | (is_caution(state) & (to_stop > v * v / 5.0 + 1.0)))
        at_sign = ~released
        blocked = (red | at_sign) & (to_stop > -0.5)
        gap_stop = np.where(blocked, to_stop, np.inf)
        use_stop = gap_stop < gap
        gap = np.minimum(gap, gap_stop)

        # Turning vehicles slow towards TURN_SPEED ahead of the stop line (a linear cap in
        # distance means a gentle, roughly constant deceleration).
        v_cap = np.where(r_turning[cur] & (s < s_exit), TURN_SPEED + 0.25 * np.maximum(s_stop - s, 0.0), np.inf)
        v_goal = np.minimum(v_desired, v_cap)
        if t == 0:
            # Start each vehicle at a speed it could stop from within its gap.
            v = np.minimum(np.minimum(v, v_goal), np.sqrt(4.0 * np.maximum(gap - min_gap, 0.0)))
        lead_speed = np.where(use_stop | ~np.isfinite(gap), 0.0, v[leader])
        out_route[:, t] = cur
        out[:, t] = s

        desired_gap = min_gap + np.maximum(0.0, v * headway + v * (v - lead_speed) / (2 * np.sqrt(accel * brake)))
        # Products, not `**`: numpy's power kernels differ in the last bit across versions.
        ratio = v / np.maximum(v_goal, 0.1)
        ratio = ratio * ratio
        crowd = desired_gap / np.maximum(gap, 0.1)
        acc = accel * (1.0 - ratio * ratio - crowd * crowd)
        v_next = np.maximum(v + np.clip(acc, -8.0, accel) * STEP_SECONDS, 0.0)
        step = np.minimum((v + v_next) / 2 * STEP_SECONDS, np.maximum(gap, 0.0))  # never run into the obstacle
        v = np.minimum(v_next, step / STEP_SECONDS * 2.0)
        s = s + step

        standing = (v < 0.3) & (to_stop < 3.0)
        stood = np.where(standing & at_sign, stood + STEP_SECONDS, stood)
        released |= stood >= hold
        done = (then >= 0) & (s > r_length[cur])
        if done.any():  # on along the next route, from its start
            s = np.where(done, s - r_length[cur] + r_next_offset[cur], s)
            cur, then = np.where(done, then, cur), np.where(done, -1, then)
            released = np.where(done, ~r_sign[cur], released)
            stood = np.where(done, 0.0, stood)
            switched = True
    return out_route, out


def route_poses(net: RoadNetwork, route_index: np.ndarray, s: np.ndarray, lateral: np.ndarray):
    """Positions and headings of agents at arc lengths `s` (n, t) along their routes.

    Args:
      route_index: int (n,) or (n, t) route of each agent (at each step).
      lateral: float64 (n,) sideways offset from the lane centre (left positive).

    Returns:
      (xy float64 (n, t, 2), heading float64 (n, t), present bool (n, t)).
    """
    n, t = s.shape
    route_index = np.broadcast_to(route_index[:, None], s.shape) if route_index.ndim == 1 else route_index
    xy = np.zeros((n, t, 2))
    heading = np.zeros((n, t))
    present = np.ones((n, t), bool)
    for a in range(n):
        for k in np.unique(route_index[a]) if route_index[a, 0] != route_index[a, -1] else route_index[a, :1]:
            cols = route_index[a] == k
            route = net.routes[k]
            sa = np.clip(s[a, cols], 0.0, route.length)
            present[a, cols] = s[a, cols] <= route.length
            seg = np.clip(np.searchsorted(route.arc, sa, side="right") - 1, 0, len(route.arc) - 2)
            p0, p1 = route.points[seg], route.points[seg + 1]
            frac = ((sa - route.arc[seg]) / np.maximum(route.arc[seg + 1] - route.arc[seg], 1e-9))[:, None]
            direction = p1 - p0
            # The unit normal from the segment itself (not sin/cos of the heading: bit-exact
            # across numpy versions).
            norm = np.maximum(np.hypot(direction[:, 0], direction[:, 1]), 1e-12)[:, None]
            xy[a, cols] = (
                p0 + frac * direction + lateral[a] * np.stack([-direction[:, 1], direction[:, 0]], axis=1) / norm
            )
            heading[a, cols] = np.arctan2(direction[:, 1], direction[:, 0])
    return xy, heading, present


def parked_vehicles(net: RoadNetwork, num_steps: int, rng: np.random.Generator, occupancy: float) -> Agents:
    """Vehicles standing in parking strips (a few facing the other way)."""
    spots = net.parking_spots
    spots = spots[rng.random(len(spots)) < occupancy]
    count = len(spots)
    size = vehicle_sizes(count, rng)
    size[:, 0] = np.minimum(size[:, 0], 6.0)
    heading = spots[:, 2] + np.where(rng.random(count) < 0.1, np.pi, 0.0) + rng.normal(0, 0.03, count)
    along = rng.normal(0.0, 0.4, count)
    xy = spots[:, :2] + along[:, None] * np.stack([exact(math.cos, spots[:, 2]), exact(math.sin, spots[:, 2])], axis=1)
    return Agents(
        object_type=np.full(count, ObjectType.VEHICLE, np.int8),
        xy=np.repeat(xy[:, None, :], num_steps, axis=1),
        heading=np.repeat(heading[:, None], num_steps, axis=1),
        size=size,
        present=np.ones((count, num_steps), bool),
        moving=np.zeros(count, bool),
        route=np.full(count, -1),
    )


def _linear_walkers(start: np.ndarray, direction: np.ndarray, speed: np.ndarray, num_steps: int, rng) -> tuple:
    """Straight-line walks with a gentle speed wobble; heading along the walk."""
    count = len(start)
    times = np.arange(num_steps) * STEP_SECONDS
    wobble = 1.0 + 0.08 * exact(
        math.sin, rng.uniform(0.5, 1.5, count)[:, None] * times[None, :] + rng.uniform(0, 6.3, count)[:, None]
    )
    distance = np.cumsum(speed[:, None] * wobble * STEP_SECONDS, axis=1) - speed[:, None] * wobble[:, :1] * STEP_SECONDS
    xy = start[:, None, :] + distance[..., None] * direction[:, None, :]
    heading = np.repeat(np.arctan2(direction[:, 1], direction[:, 0])[:, None], num_steps, axis=1)
    return xy, heading


def pedestrians(net: RoadNetwork, count: int, num_steps: int, rng: np.random.Generator) -> Agents:
    """Pedestrians crossing at crosswalks, walking along sidewalks or standing."""
    on_crossing = rng.random(count) < (0.35 if len(net.crossings) else 0.0)
    segments = np.where(
        on_crossing[:, None, None],
        net.crossings[rng.integers(0, max(len(net.crossings), 1), count) % max(len(net.crossings), 1)]
        if len(net.crossings)
        else net.sidewalks[rng.integers(0, len(net.sidewalks), count)],
        net.sidewalks[rng.integers(0, len(net.sidewalks), count)],
    )
    reverse = rng.random(count) < 0.5
    p0 = np.where(reverse[:, None], segments[:, 1], segments[:, 0])
    p1 = np.where(reverse[:, None], segments[:, 0], segments[:, 1])
    vector = p1 - p0
    length = np.linalg.norm(vector, axis=1)
    direction = vector / np.maximum(length, 1e-9)[:, None]
    start_frac = np.where(on_crossing, rng.uniform(-0.4, 0.9, count), rng.uniform(0.0, 1.0, count))
    start = p0 + (start_frac * length)[:, None] * direction
    standing = ~on_crossing & (rng.random(count) < 0.3)
    speed = np.where(standing, 0.0, rng.uniform(1.0, 1.6, count))
    side = rng.normal(0.0, 0.6, count)
    start = start + side[:, None] * np.stack([-direction[:, 1], direction[:, 0]], axis=1)
    xy, heading = _linear_walkers(start, direction, speed, num_steps, rng)
    heading = np.where(standing[:, None], rng.uniform(-np.pi, np.pi, count)[:, None], heading)
    size = np.stack([rng.uniform(0.6, 1.2, count), rng.uniform(0.6, 1.0, count), rng.uniform(1.5, 1.9, count)], axis=1)
    return Agents(
        object_type=np.full(count, ObjectType.PEDESTRIAN, np.int8),
        xy=xy,
        heading=heading,
        size=size,
        present=np.ones((count, num_steps), bool),
        moving=speed > 0,
        route=np.full(count, -1),
    )


def cyclists(net: RoadNetwork, count: int, num_steps: int, rng: np.random.Generator) -> Agents:
    """Cyclists riding bike routes at 3-6 m/s, or the right edge of a straight lane without them."""
    bike_routes = [k for k, r in enumerate(net.routes) if r.bike]
    road_routes = [k for k, r in enumerate(net.routes) if not r.bike and r.turn == STRAIGHT]
    pool = bike_routes or road_routes
    route_index = np.array([pool[int(i)] for i in rng.integers(0, len(pool), count)], int)
    lengths = np.array([net.routes[k].length for k in route_index])
    speed = rng.uniform(3.0, 6.0, count)
    s0 = rng.uniform(0.1, 0.9, count) * lengths
    times = np.arange(num_steps) * STEP_SECONDS
    s = s0[:, None] + speed[:, None] * times[None, :]
    lateral = np.full(count, 0.0 if bike_routes else -1.2) + rng.normal(0, 0.15, count)
    xy, heading, present = route_poses(net, route_index, s, lateral)
    size = np.stack(
        [rng.uniform(1.6, 1.95, count), rng.uniform(0.6, 0.9, count), rng.uniform(1.6, 1.85, count)], axis=1
    )
    return Agents(
        object_type=np.full(count, ObjectType.CYCLIST, np.int8),
        xy=xy,
        heading=heading,
        size=size,
        present=present,
        moving=np.ones(count, bool),
        route=route_index,
    )


def concat_agents(groups: list[Agents]) -> Agents:
    return Agents(*(np.concatenate([getattr(g, f.name) for g in groups]) for f in dataclasses.fields(Agents)))


def observe(
    xy: np.ndarray, present: np.ndarray, sdc_xy: np.ndarray, rng: np.random.Generator, gap_rate: float
) -> np.ndarray:
    """Which states the SDC observed: in range, within each track's lifetime, minus dropouts.

    Real WOMD tracks enter and leave part way (occlusion, range) and have short interior gaps,
    nearly all one step long.

    Args:
      xy: float64 (n, t, 2) positions.
      present: bool (n, t).
      sdc_xy: float64 (t, 2) the SDC's positions.
      rng: the scene's generator.
      gap_rate: chance per state that an interior gap starts there.

    Returns:
      bool (n, t).
    """
    n, t = present.shape
    distance = np.linalg.norm(xy - sdc_xy[None], axis=-1)
    reach = VISIBLE_RANGE * np.where(rng.random(n) < 0.25, rng.uniform(0.45, 1.0, n), 1.0)
    # A track is one stretch of time: the longest run of steps the agent is in range (one that
    # leaves range and comes back is a new, unmatched object, so its other runs are dropped).
    seen = present & (distance <= reach[:, None])
    run = np.cumsum(seen & ~np.concatenate([np.zeros((n, 1), bool), seen[:, :-1]], axis=1), axis=1) * seen
    run_sizes = np.bincount((np.arange(n)[:, None] * (t + 1) + run).ravel(), minlength=n * (t + 1)).reshape(n, t + 1)
    run_sizes[:, 0] = 0
    valid = seen & (run == run_sizes.argmax(axis=1)[:, None])
    steps = np.arange(t)
    # A lifetime window for some tracks: first seen late, or lost early (occlusion).
    windowed = rng.random(n) < 0.5
    first = np.where(windowed & (rng.random(n) < 0.6), rng.integers(0, t, n), 0)
    last = np.where(windowed & (rng.random(n) < 0.6), rng.integers(0, t, n), t - 1)
    first, last = np.minimum(first, last), np.maximum(first, last)
    valid &= (steps[None, :] >= first[:, None]) & (steps[None, :] <= last[:, None])
    # Short dropouts: length 1 mostly, geometric, at most 5.
    starts = rng.random((n, t)) < gap_rate
    # No start within 6 steps after another, so dropouts never run together into longer gaps.
    recent = np.zeros_like(starts)
    for back in range(1, 7):
        recent[:, back:] |= starts[:, :-back]
    starts &= ~recent
    lengths = rng.geometric(0.75, size=(n, t))
    dropped = starts.copy()
    for extra in range(1, 5):
        dropped[:, extra:] |= starts[:, :-extra] & (lengths[:, :-extra] > extra)
    return valid & ~dropped
