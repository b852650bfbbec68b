"""Assembles one synthetic WOMD scenario (a validated `Scene`) from a seeded generator."""

from __future__ import annotations

import hashlib
import math

import numpy as np

from kraken.errors import UserError
from kraken.geometry import from_frame, rotate, wrap_angle
from kraken.scene.codes import Difficulty, MapFeatureKind, ObjectType
from kraken.scene.timeline import CURRENT_INDEX, HISTORY_STEPS, NUM_STEPS, STEP_SECONDS
from kraken.scene.types import Ragged, RoadGraph, Scene, Tracks, TrafficSignals
from kraken.synth import agents as agents_mod
from kraken.synth.agents import Agents
from kraken.synth.roads import LEFT, RoadNetwork, sample_network
from kraken.synth.signals import reported_states, sample_program, true_states

__all__ = ["SPLITS", "scene_seed", "scenario_id", "generate_scene", "scene_from_rng"]

SPLITS = ("training", "validation", "testing")
MAX_TRACKS = 250
MAX_PREDICT = 8


def scene_seed(seed: int, split: str, file_index: int, scene_index: int) -> np.random.SeedSequence:
    """The seed sequence of one scene: a pure function of where the scene sits in the output."""
    if split not in SPLITS:
        raise UserError(f"split should be one of {SPLITS}, got {split!r}")
    if min(seed, file_index, scene_index) < 0:
        raise UserError(f"seed, file_index and scene_index should be >= 0, got {seed}, {file_index}, {scene_index}")
    return np.random.SeedSequence([seed, SPLITS.index(split), file_index, scene_index])


def scenario_id(seed: int, split: str, file_index: int, scene_index: int) -> str:
    """16 lowercase hex characters, like WOMD ids, derived from the scene's position."""
    key = f"kraken-synth/{seed}/{split}/{file_index}/{scene_index}".encode()
    return hashlib.sha256(key).hexdigest()[:16]


def generate_scene(seed: int, split: str, file_index: int, scene_index: int) -> Scene:
    """Generates the scene at (seed, split, file, scene); same arguments, same scene."""
    rng = np.random.default_rng(scene_seed(seed, split, file_index, scene_index))
    steps = HISTORY_STEPS if split == "testing" else NUM_STEPS
    return scene_from_rng(rng, scenario_id(seed, split, file_index, scene_index), steps)


def scene_from_rng(rng: np.random.Generator, scene_id: str, num_steps: int = NUM_STEPS) -> Scene:
    """Builds a scene: road network, signals, agents, observation, selection, global frame.

    The whole 9 s are simulated even for the testing split (11 steps) so that the agents
    picked for prediction really have a future, as in WOMD where it is only withheld.

    Args:
      rng: the scene's generator (all randomness comes from it).
      scene_id: the scenario_id.
      num_steps: steps kept (91, or 11 for the testing split).

    Returns:
      A validated Scene.
    """
    net = sample_network(rng)
    times = np.arange(NUM_STEPS) * STEP_SECONDS
    feature_by_id = {f.id: f for f in net.features}

    # Each signalized intersection runs its own two-phase program.
    controlled, programs = [], [np.zeros((0, NUM_STEPS), np.int8)]
    for junction, signalized in enumerate(net.signalized):
        if not signalized:
            continue
        mine = [k for k, r in enumerate(net.routes) if not r.bike and r.junction == junction]
        group = np.array([net.arms[net.routes[k].arm_in].group for k in mine], int)
        left = np.array([net.routes[k].turn == LEFT for k in mine], bool)
        programs.append(true_states(group, left, times, sample_program(rng)))
        controlled += mine
    signal_of_route = np.full(len(net.routes), -1)
    signal_of_route[controlled] = np.arange(len(controlled))
    states = np.concatenate(programs)
    shown = reported_states(states, rng) if controlled else states

    everyone = _simulate_agents(net, signal_of_route, states, rng)
    sdc = _pick_sdc(everyone, rng)
    sdc_xy = everyone.xy[sdc]
    valid = agents_mod.observe(everyone.xy, everyone.present, sdc_xy, rng, gap_rate=rng.uniform(0.025, 0.045))
    valid[sdc] = True

    keep = np.flatnonzero(valid[:, :num_steps].any(axis=1))
    if len(keep) > MAX_TRACKS:
        others = keep[keep != sdc]
        keep = np.sort(np.concatenate([[sdc], rng.choice(others, MAX_TRACKS - 1, replace=False)]))
    order = keep[rng.permutation(len(keep))]
    sdc_row = int(np.flatnonzero(order == sdc)[0])
    track_ids = (int(rng.integers(0, 2000)) + np.cumsum(rng.integers(1, 12, len(order)))).astype(np.int32)

    predict_rows, difficulty, interest_rows = _pick_predictions(everyone, valid, order, sdc_row, rng)

    frame = _global_frame(rng)
    tracks = _tracks(everyone, valid, order, track_ids, frame, num_steps, rng)
    roadgraph = _roadgraph(net, frame)
    stop_points = np.array([feature_by_id[net.routes[k].connector_id].points[0] for k in controlled]).reshape(-1, 2)
    signals = _signals(net, controlled, shown, stop_points, frame, num_steps)

    scene = Scene(
        scenario_id=scene_id,
        timestamps=np.round(np.arange(num_steps) * STEP_SECONDS, 1),
        current_time_index=CURRENT_INDEX,
        sdc_track_index=sdc_row,
        tracks=tracks,
        roadgraph=roadgraph,
        signals=signals,
        tracks_to_predict=np.asarray(predict_rows, np.int32),
        difficulty=np.asarray(difficulty, np.int8),
        objects_of_interest=track_ids[np.asarray(interest_rows, int)].astype(np.int32),
    )
    scene.validate()
    return scene


def _simulate_agents(net: RoadNetwork, signal_of_route, states, rng) -> Agents:
    """Moving and parked vehicles, pedestrians and cyclists over the full 91 steps."""
    route_index, s_start = agents_mod.place_vehicles(net, rng, mean_gap=rng.uniform(2.0, 12.0))
    if len(route_index) > 200:
        pick = np.sort(rng.choice(len(route_index), 200, replace=False))
        route_index, s_start = route_index[pick], s_start[pick]
    size = agents_mod.vehicle_sizes(len(route_index), rng)
    then = agents_mod.continuations(net, route_index, rng)
    on_route, s = agents_mod.simulate_vehicles(
        net, route_index, then, s_start, size[:, 0], signal_of_route, states, NUM_STEPS, rng
    )
    xy, heading, present = agents_mod.route_poses(net, on_route, s, rng.normal(0.0, 0.15, len(route_index)))
    moving_vehicles = Agents(
        object_type=np.full(len(route_index), ObjectType.VEHICLE, np.int8),
        xy=xy,
        heading=heading,
        size=size,
        present=present,
        moving=np.linalg.norm(xy[:, -1] - xy[:, 0], axis=-1) > 1.0,
        route=route_index,
    )
    parked = agents_mod.parked_vehicles(net, NUM_STEPS, rng, occupancy=rng.uniform(0.35, 0.9))
    walkers = agents_mod.pedestrians(net, int(rng.integers(3, 32)), NUM_STEPS, rng)
    riders = agents_mod.cyclists(net, int(rng.choice(7, p=[0.2, 0.25, 0.2, 0.15, 0.1, 0.05, 0.05])), NUM_STEPS, rng)
    return agents_mod.concat_agents([moving_vehicles, parked, walkers, riders])


def _pick_sdc(everyone: Agents, rng) -> int:
    """A moving vehicle that stays on the map all 9 s and is near the intersection now."""
    current = everyone.xy[:, CURRENT_INDEX]
    near = np.linalg.norm(current, axis=1)
    travelled = np.linalg.norm(everyone.xy[:, -1] - everyone.xy[:, 0], axis=1)
    base = (everyone.object_type == ObjectType.VEHICLE) & everyone.present.all(axis=1) & (everyone.route >= 0)
    for radius, min_travel in ((35.0, 10.0), (50.0, 3.0), (80.0, 1.0), (np.inf, 0.0)):
        candidates = np.flatnonzero(base & (near < radius) & (travelled > min_travel))
        if len(candidates):
            return int(rng.choice(candidates))
    vehicles = np.flatnonzero(everyone.object_type == ObjectType.VEHICLE)
    return int(vehicles[np.argmin(near[vehicles])]) if len(vehicles) else int(np.argmin(near))


def _pick_predictions(everyone: Agents, valid, order, sdc_row, rng):
    """tracks_to_predict rows (mixed types, moving first) and an interacting pair, if any.

    Returns:
      (rows, difficulty codes, objects_of_interest rows), rows index `order`.
    """
    now = CURRENT_INDEX
    v = valid[order]
    future_share = v[:, now + 1 :].mean(axis=1)
    xy = everyone.xy[order]
    travelled = np.linalg.norm(xy[:, -1] - xy[:, now], axis=1)
    kinds = everyone.object_type[order]
    eligible = v[:, now] & (future_share >= 0.85)
    eligible[sdc_row] = False
    moving = eligible & (travelled > 2.0)

    interest = _crossing_pair(xy, np.flatnonzero(moving), rng) if rng.random() < 0.6 else []
    budget = int(rng.integers(1, MAX_PREDICT + 1))
    rows = list(interest)
    for kind, share in ((ObjectType.PEDESTRIAN, 0.25), (ObjectType.CYCLIST, 0.2), (ObjectType.VEHICLE, 1.0)):
        pool = [r for r in rng.permutation(np.flatnonzero(moving & (kinds == kind))) if r not in rows]
        take = max(1, int(round(share * budget))) if kind != ObjectType.VEHICLE else budget
        rows.extend(pool[: max(0, min(take, budget - len(rows)))])
    still = [r for r in rng.permutation(np.flatnonzero(eligible & ~moving)) if r not in rows]
    rows.extend(still[: max(0, min(budget - len(rows), 1 + budget // 4))])
    rows = [int(r) for r in rows[: max(budget, len(interest))]]
    if not rows:
        # Nothing qualifies: take the track seen longest from now on (the SDC as a last resort).
        seen = v[:, now].copy()
        seen[sdc_row] = False
        rows = [int(np.argmax(np.where(seen, future_share, -1.0)))] if seen.any() else [sdc_row]
    difficulty = np.where(rng.random(len(rows)) < 0.35, Difficulty.LEVEL_2, Difficulty.LEVEL_1)
    return rows, difficulty, [int(r) for r in interest]


def _crossing_pair(xy: np.ndarray, candidates: np.ndarray, rng) -> list[int]:
    """Two agents whose future paths cross (not follow) each other, closest in time first."""
    now = CURRENT_INDEX
    if len(candidates) < 2:
        return []
    candidates = candidates[:60]
    paths = xy[candidates, now::2]  # (c, k, 2)
    low, high = paths.min(axis=1) - 3.0, paths.max(axis=1) + 3.0
    overlap = np.all((low[:, None] <= high[None, :]) & (low[None, :] <= high[:, None]), axis=-1)
    best, best_score = [], np.inf
    for a, b in zip(*np.nonzero(np.triu(overlap, 1))):
        distance = np.linalg.norm(paths[a][:, None] - paths[b][None, :], axis=-1)
        ia, ib = np.unravel_index(np.argmin(distance), distance.shape)
        if distance[ia, ib] > 2.5:
            continue
        da = paths[a][min(ia + 1, len(paths[a]) - 1)] - paths[a][max(ia - 1, 0)]
        db = paths[b][min(ib + 1, len(paths[b]) - 1)] - paths[b][max(ib - 1, 0)]
        cos = abs(da[0] * db[0] + da[1] * db[1]) / max(np.linalg.norm(da) * np.linalg.norm(db), 1e-9)
        if cos > math.cos(math.radians(35)):
            continue  # same or opposite direction: following, not crossing
        score = abs(int(ia) - int(ib))
        if score < best_score:
            best, best_score = [int(candidates[a]), int(candidates[b])], score
    return best


def _global_frame(rng) -> dict:
    """A rotation, a large origin offset and a gentle ground slope, as real WOMD coordinates have."""
    return dict(
        angle=float(rng.uniform(-np.pi, np.pi)),
        origin=rng.uniform(-9000.0, 9000.0, 2),
        z0=float(rng.uniform(-200.0, 200.0)),
        slope=rng.normal(0.0, 0.012, 2),
    )


def _ground(xy_local: np.ndarray, frame: dict) -> np.ndarray:
    return frame["z0"] + xy_local[..., 0] * frame["slope"][0] + xy_local[..., 1] * frame["slope"][1]


def _tracks(everyone: Agents, valid, order, track_ids, frame, num_steps, rng) -> Tracks:
    xy = everyone.xy[order]
    velocity = np.zeros_like(xy)
    velocity[:, 1:] = np.diff(xy, axis=1) / STEP_SECONDS
    velocity[:, 0] = velocity[:, 1]
    velocity = rotate(velocity, frame["angle"])
    vx, vy = velocity[..., 0], velocity[..., 1]
    size = everyone.size[order]
    world = from_frame(xy, frame["origin"], frame["angle"])
    z = _ground(xy, frame) + size[:, 2:3] / 2
    heading = wrap_angle(everyone.heading[order] + frame["angle"])
    v = valid[order][:, :num_steps]
    n = len(order)

    def masked(values, dtype):
        return np.where(v, values[:, :num_steps], 0.0).astype(dtype)

    def box(column):
        return masked(np.repeat(size[:, column : column + 1], num_steps, axis=1), np.float32)

    # Real invalid states carry only center_z, a tiny value near zero.
    junk_z = -np.abs(rng.normal(0.0, 3e-4, (n, num_steps)))
    return Tracks(
        id=track_ids,
        object_type=everyone.object_type[order].astype(np.int8),
        x=masked(world[..., 0], np.float64),
        y=masked(world[..., 1], np.float64),
        z=np.where(v, z[:, :num_steps], junk_z).astype(np.float64),
        length=box(0),
        width=box(1),
        height=box(2),
        heading=masked(heading, np.float32),
        vx=masked(vx, np.float32),
        vy=masked(vy, np.float32),
        valid=v.astype(bool),
    )


def _map_points(features, frame) -> Ragged:
    """Every feature's points in the global frame with z, as one Ragged (n_points, 3)."""
    local = np.concatenate([f.points for f in features])
    lengths = np.array([len(f.points) for f in features], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    z = _ground(local, frame)
    # Polygons lie flat at the ground height of their centre, as in WOMD.
    flat = np.isin(
        [f.kind for f in features], (MapFeatureKind.CROSSWALK, MapFeatureKind.SPEED_BUMP, MapFeatureKind.DRIVEWAY)
    )
    centres = np.add.reduceat(local, offsets[:-1], axis=0) / lengths[:, None]
    z = np.where(np.repeat(flat, lengths), np.repeat(_ground(centres, frame), lengths), z)
    return Ragged(offsets, np.column_stack([from_frame(local, frame["origin"], frame["angle"]), z]))


def _roadgraph(net: RoadNetwork, frame) -> RoadGraph:
    feats = net.features

    def ragged(name, width=None):
        rows = [getattr(f, name) for f in feats]
        if width is None:
            return Ragged.from_rows([np.asarray(r, np.int64) for r in rows], np.int64)
        return Ragged.from_rows([np.asarray(r, np.int64).reshape(-1, width) for r in rows], np.int64, (width,))

    return RoadGraph(
        id=np.array([f.id for f in feats], np.int64),
        kind=np.array([f.kind for f in feats], np.int8),
        type=np.array([f.type for f in feats], np.int8),
        points=_map_points(feats, frame),
        speed_limit_mph=np.array([f.speed_limit_mph for f in feats], np.float64),
        interpolating=np.zeros(len(feats), bool),
        entry_lanes=ragged("entry_lanes"),
        exit_lanes=ragged("exit_lanes"),
        stop_sign_lanes=ragged("stop_sign_lanes"),
        left_neighbors=ragged("left_neighbors", 5),
        right_neighbors=ragged("right_neighbors", 5),
        left_boundaries=ragged("left_boundaries", 4),
        right_boundaries=ragged("right_boundaries", 4),
    )


def _signals(net: RoadNetwork, controlled, shown, stop_points, frame, num_steps) -> TrafficSignals:
    m = len(controlled)
    lane_ids = np.array([net.routes[k].connector_id for k in controlled], np.int64)
    offsets = (np.arange(num_steps + 1) * m).astype(np.int64)
    stop = (
        np.column_stack([from_frame(stop_points, frame["origin"], frame["angle"]), _ground(stop_points, frame)])
        if m
        else np.zeros((0, 3))
    )
    return TrafficSignals(
        lane=Ragged(offsets, np.tile(lane_ids, num_steps)),
        state=shown[:, :num_steps].T.reshape(-1).astype(np.int8),
        stop_point=np.tile(stop, (num_steps, 1)).astype(np.float64),
    )
