"""Cheap distinct scenarios from a few: each clone is a source scenario with a new id and a rigid
transform (rotation about the origin, then a shift) of every coordinate.

Synthesising a realistic scene costs ~180 ms; a clone costs one encode (the source is decoded
once), so 10,000 distinct scenes for a benchmark take minutes, not half an hour. A clone is a
real Scenario proto with different bytes and a different raster (the raster's axes are the
global frame's, and the map turns under them); its agents' local-frame features are the
source's up to rounding, which a pipeline benchmark does not mind.
"""

from __future__ import annotations

import dataclasses
import hashlib
import multiprocessing
import os
from collections.abc import Iterator, Sequence

import numpy as np

from kraken.scene import Scene

__all__ = ["clone_id", "rigid_transform", "small_scene", "with_scenario_id", "cloned_records", "write_clone_files"]


def clone_id(seed: int, index: int) -> str:
    """The scenario id of clone `index`: 16 hex digits of sha256 (WOMD ids are 16 hex digits)."""
    return hashlib.sha256(f"kraken-clone:{seed}:{index}".encode()).hexdigest()[:16]


def _rotate(x: np.ndarray, y: np.ndarray, c: float, s: float) -> tuple[np.ndarray, np.ndarray]:
    return c * x - s * y, s * x + c * y


def rigid_transform(scene: Scene, scenario_id: str, angle: float, shift: tuple[float, float]) -> Scene:
    """`scene` with a new id, every point rotated by `angle` (radians) about the origin and then
    shifted by `shift` (metres); headings turn by `angle`, velocities rotate."""
    c, s = float(np.cos(angle)), float(np.sin(angle))
    dx, dy = shift
    tr = scene.tracks
    x, y = _rotate(tr.x, tr.y, c, s)
    vx, vy = _rotate(tr.vx, tr.vy, c, s)
    heading = (np.angle(np.exp(1j * (tr.heading.astype(np.float64) + angle)))).astype(tr.heading.dtype)
    tracks = dataclasses.replace(
        tr,
        x=(x + dx).astype(tr.x.dtype),
        y=(y + dy).astype(tr.y.dtype),
        vx=vx.astype(tr.vx.dtype),
        vy=vy.astype(tr.vy.dtype),
        heading=heading,
    )

    def moved(points: np.ndarray) -> np.ndarray:
        out = points.copy()
        px, py = _rotate(points[:, 0], points[:, 1], c, s)
        out[:, 0], out[:, 1] = px + dx, py + dy
        return out

    rg = scene.roadgraph
    roadgraph = dataclasses.replace(rg, points=dataclasses.replace(rg.points, values=moved(rg.points.values)))
    signals = dataclasses.replace(scene.signals, stop_point=moved(scene.signals.stop_point))
    out = dataclasses.replace(scene, scenario_id=scenario_id, tracks=tracks, roadgraph=roadgraph, signals=signals)
    out.validate()
    return out


def _take(ragged, rows: np.ndarray):
    from kraken.scene import Ragged

    return Ragged.from_rows([ragged.row(int(i)) for i in rows], ragged.values.dtype, ragged.values.shape[1:])


def small_scene(scene: Scene, max_tracks: int = 2, max_features: int = 8, max_points: int = 10) -> Scene:
    """A small but valid scene cut from `scene`: the SDC and the first tracks to predict (up to
    `max_tracks` tracks), the `max_features` map features nearest the SDC with at most
    `max_points` points each, no signals. For bookkeeping benchmarks (~15 KB a record, most of
    it the tracks' 91 states, instead of ~0.9 MB)."""
    sdc = scene.sdc_track_index
    rows = [sdc] + [int(r) for r in scene.tracks_to_predict if r != sdc]
    rows = sorted(dict.fromkeys(rows[:max_tracks]))
    new_row = {old: new for new, old in enumerate(rows)}
    tr = scene.tracks
    tracks = type(tr)(**{f.name: getattr(tr, f.name)[rows] for f in dataclasses.fields(tr)})
    predict = [(new_row[int(r)], d) for r, d in zip(scene.tracks_to_predict, scene.difficulty) if int(r) in new_row]
    kept_ids = set(tracks.id.tolist())

    rg = scene.roadgraph
    c = scene.current_time_index
    centre = np.array([tr.x[sdc, c], tr.y[sdc, c]])
    owner = np.repeat(np.arange(rg.points.num_rows), rg.points.lengths)
    dist = np.full(rg.points.num_rows, np.inf)
    np.minimum.at(dist, owner, np.hypot(*(rg.points.values[:, :2] - centre).T))
    features = np.sort(np.argsort(dist, kind="stable")[:max_features])
    fields = {}
    for f in dataclasses.fields(rg):
        value = getattr(rg, f.name)
        fields[f.name] = _take(value, features) if hasattr(value, "offsets") else value[features]
    points = fields["points"]
    fields["points"] = type(points).from_rows(
        [points.row(i)[:: max(1, -(-len(points.row(i)) // max_points))] for i in range(points.num_rows)],
        points.values.dtype,
        points.values.shape[1:],
    )
    sig = scene.signals
    no_signals = type(sig)(
        lane=type(sig.lane)(np.zeros(sig.lane.num_rows + 1, np.int64), sig.lane.values[:0]),
        state=sig.state[:0],
        stop_point=sig.stop_point[:0],
    )
    out = dataclasses.replace(
        scene,
        tracks=tracks,
        roadgraph=type(rg)(**fields),
        signals=no_signals,
        tracks_to_predict=np.array([r for r, _ in predict], np.int32),
        difficulty=np.array([d for _, d in predict], np.int8),
        sdc_track_index=new_row[sdc],
        objects_of_interest=np.array([i for i in scene.objects_of_interest if int(i) in kept_ids], np.int32),
    )
    out.validate()
    return out


def with_scenario_id(data: bytes, scenario_id: str) -> bytes:
    """A serialized Scenario with its scenario_id (top-level field 5) replaced, nothing else
    touched: the cheapest distinct copy (microseconds), for bookkeeping benchmarks.

    Raises:
      ValueError: the bytes hold no scenario_id field.
    """
    from kraken.womd import wire

    for number, wire_type, a, b in wire.fields(data, 0, len(data)):
        if number == 5 and wire_type == wire.LEN:
            head = a - len(wire.encode_varint(b - a))  # the tag byte(s) and the length before the value
            new = scenario_id.encode()
            return data[:head] + wire.encode_varint(len(new)) + new + data[b:]
    raise ValueError("data should be a serialized Scenario with a scenario_id, got none")


def cloned_records(
    sources: Sequence[bytes], seed: int, first: int, count: int, small: bool = False, ids_only: bool = False
) -> Iterator[bytes]:
    """Serialized clones `first` .. `first + count - 1`: clone i is source i % len(sources), with
    id clone_id(seed, i) and a rotation and shift drawn from (seed, i); with `small`, of the
    source's small_scene; with `ids_only`, the source (or its small cut) with only the id new."""
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.encode import scenario_bytes_from_scene

    if not sources:
        raise ValueError("sources should hold at least one serialized Scenario, got none")
    scenes: dict[int, Scene] = {}
    cuts: dict[int, bytes] = {}
    for i in range(first, first + count):
        k = i % len(sources)
        if ids_only:
            if k not in cuts:
                cuts[k] = (
                    scenario_bytes_from_scene(small_scene(scene_from_scenario_bytes(sources[k], record=k)))
                    if small
                    else sources[k]
                )
            yield with_scenario_id(cuts[k], clone_id(seed, i))
            continue
        if k not in scenes:
            scenes[k] = scene_from_scenario_bytes(sources[k], record=k)
            if small:
                scenes[k] = small_scene(scenes[k])
        rng = np.random.default_rng([seed, i])
        angle = float(rng.uniform(-np.pi, np.pi))
        shift = (float(rng.uniform(-5000.0, 5000.0)), float(rng.uniform(-5000.0, 5000.0)))
        yield scenario_bytes_from_scene(rigid_transform(scenes[k], clone_id(seed, i), angle, shift))


def _write_one(job: tuple) -> tuple[str, int, int]:
    from kraken.womd.tfrecord import write_records

    path, sources, seed, first, count, small, ids_only = job
    written = write_records(path, cloned_records(sources, seed, first, count, small, ids_only))
    return path, written, os.path.getsize(path)


def write_clone_files(
    out_dir: str,
    sources: Sequence[bytes],
    *,
    num_files: int,
    scenes_per_file: int,
    seed: int,
    split: str = "training",
    workers: int | None = None,
    small: bool = False,
    ids_only: bool = False,
) -> list[tuple[str, int, int]]:
    """Writes num_files x scenes_per_file clones of `sources`, named like WOMD's files; the bytes
    do not depend on `workers`. Returns (path, scenes, bytes) per file."""
    from kraken.synth.writer import file_name

    if num_files < 1 or scenes_per_file < 1:
        raise ValueError(f"num_files and scenes_per_file should be >= 1, got {num_files} and {scenes_per_file}")
    os.makedirs(out_dir, exist_ok=True)
    if small:  # cut once here, not once per file
        from kraken.womd.decode import scene_from_scenario_bytes
        from kraken.womd.encode import scenario_bytes_from_scene

        sources = [scenario_bytes_from_scene(small_scene(scene_from_scenario_bytes(s))) for s in sources]
    jobs = [
        (
            os.path.join(out_dir, file_name(split, f, num_files)),
            list(sources),
            seed,
            f * scenes_per_file,
            scenes_per_file,
            False,
            ids_only,
        )
        for f in range(num_files)
    ]
    workers = min(num_files, workers or os.cpu_count() or 1)
    if workers == 1:
        return [_write_one(job) for job in jobs]
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        return pool.map(_write_one, jobs)
