"""Per-file statistics of WOMD scenario TFRecords, side by side, to compare synthetic and real data.

Usage:
  python tools/synth_stats.py "$KRAKEN_WOMD_RECORD" \
      data/synth/training.tfrecord-00000-of-00002 [--markdown | --json]

Each column aggregates every record of one file: per-scene counts are shown as the median over
the file's scenes (with min..max when the file holds several), distributions over all its scenes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from kraken.scene import MapFeatureKind, ObjectType, SignalState
from kraken.scene.types import Scene
from kraken.womd.decode import scene_from_scenario_bytes
from kraken.womd.tfrecord import read_records

KINDS = {k.name.lower(): int(k) for k in MapFeatureKind}
TYPES = {"vehicle": ObjectType.VEHICLE, "pedestrian": ObjectType.PEDESTRIAN, "cyclist": ObjectType.CYCLIST}


def interior_gaps(valid: np.ndarray) -> np.ndarray:
    """Lengths of runs of invalid steps that lie between valid steps of the same track.

    Args:
      valid: bool (num_tracks, num_steps).

    Returns:
      int (num_gaps,).
    """
    lengths = []
    for row in valid:
        idx = np.flatnonzero(row)
        if len(idx) > 1:
            jumps = np.diff(idx) - 1
            lengths.append(jumps[jumps > 0])
    return np.concatenate(lengths) if lengths else np.zeros(0, int)


def scene_stats(scene: Scene, record_bytes: int) -> dict:
    """Statistics of one scene (see module docstring)."""
    tracks, graph = scene.tracks, scene.roadgraph
    now = scene.current_time_index
    sdc = scene.sdc_track_index
    sdc_xy = np.array([tracks.x[sdc, now], tracks.y[sdc, now]])
    out: dict = {"record_bytes": record_bytes, "tracks": tracks.num_tracks}
    for name, code in TYPES.items():
        out[f"tracks_{name}"] = int((tracks.object_type == code).sum())
    out["valid_state_pct"] = 100.0 * float(tracks.valid.mean())
    out["valid_at_current"] = int(tracks.valid[:, now].sum())
    gaps = interior_gaps(tracks.valid)
    out["interior_gaps"] = len(gaps)
    out["_gap_lengths"] = gaps
    for name, code in KINDS.items():
        out[f"features_{name}"] = int((graph.kind == code).sum())
    out["map_features"] = graph.num_features
    out["map_points"] = graph.num_points
    lane_rows = np.flatnonzero(graph.kind == MapFeatureKind.LANE)
    steps = [np.linalg.norm(np.diff(graph.points.row(r)[:, :2], axis=0), axis=1) for r in lane_rows]
    out["_lane_spacing"] = np.concatenate(steps) if steps else np.zeros(0)
    points = graph.points.values
    out["max_map_dist_m"] = float(np.linalg.norm(points[:, :2] - sdc_xy, axis=1).max()) if len(points) else 0.0
    agent_xy = np.stack([tracks.x[tracks.valid], tracks.y[tracks.valid]], axis=1)
    sdc_all = np.stack([tracks.x[sdc], tracks.y[sdc]], axis=1)
    per_step = np.broadcast_to(sdc_all[None], (tracks.num_tracks, tracks.num_steps, 2))[tracks.valid]
    out["max_agent_dist_m"] = float(np.linalg.norm(agent_xy - per_step, axis=1).max())
    speed = np.hypot(tracks.vx[:, now], tracks.vy[:, now])
    for name, code in TYPES.items():
        out[f"_speed_{name}"] = speed[(tracks.object_type == code) & tracks.valid[:, now]]
    vehicles = (tracks.object_type == ObjectType.VEHICLE) & tracks.valid[:, now]
    out["_vehicle_length"] = tracks.length[vehicles, now]
    out["_vehicle_width"] = tracks.width[vehicles, now]
    rows = scene.signals.lane.num_rows
    states = (
        scene.signals.state[scene.signals.lane.offsets[now] : scene.signals.lane.offsets[now + 1]] if rows > now else []
    )
    out["_signal_states"] = np.asarray(states, int)
    changes = 0
    if rows > 1 and len(scene.signals.state):
        lanes = scene.signals.lane.values
        for lane in np.unique(lanes):
            seq = scene.signals.state[lanes == lane]
            changes += int((np.diff(seq.astype(int)) != 0).sum())
    out["signal_changes"] = changes
    out["steps"] = scene.num_steps
    out["tracks_to_predict"] = len(scene.tracks_to_predict)
    out["objects_of_interest"] = len(scene.objects_of_interest)
    return out


def _median_range(values: list) -> str:
    arr = np.asarray(values, float)

    def fmt(x):
        return f"{x:.0f}" if float(x).is_integer() or abs(x) >= 100 else f"{x:.2f}"

    text = fmt(np.median(arr))
    if len(arr) > 1 and arr.min() != arr.max():
        text += f" ({fmt(arr.min())}..{fmt(arr.max())})"
    return text


def _dist(values: np.ndarray, fmt: str = "{:.2f}") -> str:
    if len(values) == 0:
        return "-"
    return f"{fmt.format(np.median(values))} / {fmt.format(np.max(values))}"


def file_stats(path: str) -> dict:
    """Aggregate statistics of every scene in one TFRecord file, as printable strings."""
    scenes = [
        scene_stats(scene_from_scenario_bytes(r.data, path=path, record=r.index), len(r.data))
        for r in read_records(path)
    ]
    if not scenes:
        return {"scenes": "0"}
    table: dict = {"scenes": str(len(scenes))}
    for key in scenes[0]:
        if not key.startswith("_"):
            table[key] = _median_range([s[key] for s in scenes])

    def pooled(key):
        return np.concatenate([np.asarray(s[key], float) for s in scenes])

    gaps = pooled("_gap_lengths")
    table["gap_length_1_pct"] = f"{100.0 * np.mean(gaps == 1):.0f}" if len(gaps) else "-"
    table["gap_length_max"] = f"{gaps.max():.0f}" if len(gaps) else "-"
    spacing = pooled("_lane_spacing")
    table["lane_spacing_median_p95_m"] = (
        f"{np.median(spacing):.3f} / {np.percentile(spacing, 95):.3f}" if len(spacing) else "-"
    )
    for name in TYPES:
        table[f"speed_{name}_median_max"] = _dist(pooled(f"_speed_{name}"))
    table["vehicle_box_median_m"] = (
        f"{np.median(pooled('_vehicle_length')):.2f} x {np.median(pooled('_vehicle_width')):.2f}"
    )
    states = pooled("_signal_states").astype(int)
    hist = {SignalState(c).name: int((states == c).sum()) for c in np.unique(states)}
    table["signal_states_current"] = ", ".join(f"{k} {v}" for k, v in hist.items()) or "none"
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", help="TFRecord files of Scenario protos")
    out = parser.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print one JSON object keyed by file")
    out.add_argument("--markdown", action="store_true", help="print a markdown table")
    args = parser.parse_args(argv)
    columns = {path: file_stats(path) for path in args.files}
    if args.json:
        print(json.dumps(columns, indent=2))
        return 0
    keys = list(dict.fromkeys(k for col in columns.values() for k in col))
    names = [os.path.basename(p) for p in args.files]
    rows = [[k] + [columns[p].get(k, "-") for p in args.files] for k in keys]
    if args.markdown:
        print("| statistic | " + " | ".join(names) + " |")
        print("| --- |" + " --- |" * len(names))
        for row in rows:
            print("| " + " | ".join(row) + " |")
        return 0
    widths = [max(len(str(r[i])) for r in rows + [["statistic"] + names]) for i in range(len(names) + 1)]
    for row in [["statistic"] + names] + rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(row, widths)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
