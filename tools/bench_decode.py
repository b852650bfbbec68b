"""Benchmark: Scenario bytes -> Scene, ours against the official parser and a naive loop, per byte layout.

Usage (ETL environment, it needs the official protos for the baselines):
  .venv-etl/bin/python tools/bench_decode.py "$KRAKEN_WOMD_RECORD"
  .venv-etl/bin/python tools/bench_decode.py data/sample/training.tfrecord-00000-of-00002 --records 8

Each record is timed in every layout of kraken.womd.encode.relayout_scenario (ascending: as
protobuf serializers write, the fixture's own; descending; shuffled), single-threaded, the
methods and layouts interleaved call by call (a loaded machine slows all alike), median CPU
time of --repeat rounds:
  parse  official `scenario_pb2.Scenario.FromString` (upb) of the same bytes, the floor every
         method pays or beats
  naive  parse, then a plain per-field Python loop filling the same Scene arrays (ascending only)
  ours   kraken.womd.decode.scene_from_scenario_bytes (no protobuf runtime at all)
and prints `ours - parse` (target: at most 4 ms on the real record, in any byte layout)
and ours / ours-ascending (at most 1.3x). --against REV adds the decoder of a git revision
(its kraken/womd/decode.py and wire.py, imported beside ours), timed in the same rounds.

The whole pipeline on each layout is `tools/bench_pipeline.py --layouts N`.
"""

from __future__ import annotations

import argparse

import numpy as np

from kraken.scene import ROADGRAPH_LINKS, MapFeatureKind, Ragged, RoadGraph, Scene, Tracks, TrafficSignals
from kraken.womd.decode import scene_from_scenario_bytes
from kraken.womd.tfrecord import read_records


def scene_from_proto_naive(p) -> Scene:
    """The straightforward way: visit every field of the parsed proto in Python."""
    tracks = p.tracks
    n, steps = len(tracks), len(p.timestamps_seconds)
    cols = {k: np.zeros((n, steps), np.float64) for k in ("x", "y", "z")}
    cols.update({k: np.zeros((n, steps), np.float32) for k in ("length", "width", "height", "heading", "vx", "vy")})
    valid = np.zeros((n, steps), bool)
    for i, track in enumerate(tracks):
        for j, s in enumerate(track.states):
            cols["x"][i, j] = s.center_x
            cols["y"][i, j] = s.center_y
            cols["z"][i, j] = s.center_z
            cols["length"][i, j] = s.length
            cols["width"][i, j] = s.width
            cols["height"][i, j] = s.height
            cols["heading"][i, j] = s.heading
            cols["vx"][i, j] = s.velocity_x
            cols["vy"][i, j] = s.velocity_y
            valid[i, j] = s.valid
    ids, kinds, types, speed, interp, points = [], [], [], [], [], []
    lists: dict[str, list] = {k: [] for k in ROADGRAPH_LINKS}
    for f in p.map_features:
        which = f.WhichOneof("feature_data")
        m = getattr(f, which)
        ids.append(f.id)
        kinds.append(MapFeatureKind[which.upper()])
        types.append(getattr(m, "type", 0))
        speed.append(getattr(m, "speed_limit_mph", 0.0))
        interp.append(getattr(m, "interpolating", False))
        pts = [m.position] if which == "stop_sign" else list(getattr(m, "polyline", None) or getattr(m, "polygon", []))
        points.append([(q.x, q.y, q.z) for q in pts])
        lane = which == "lane"
        lists["entry_lanes"].append(list(m.entry_lanes) if lane else [])
        lists["exit_lanes"].append(list(m.exit_lanes) if lane else [])
        lists["stop_sign_lanes"].append(list(m.lane) if which == "stop_sign" else [])
        for side in ("left", "right"):
            lists[f"{side}_neighbors"].append(
                [
                    (q.feature_id, q.self_start_index, q.self_end_index, q.neighbor_start_index, q.neighbor_end_index)
                    for q in getattr(m, f"{side}_neighbors")
                ]
                if lane
                else []
            )
            lists[f"{side}_boundaries"].append(
                [
                    (q.lane_start_index, q.lane_end_index, q.boundary_feature_id, q.boundary_type)
                    for q in getattr(m, f"{side}_boundaries")
                ]
                if lane
                else []
            )
    widths = {"left_neighbors": (5,), "right_neighbors": (5,), "left_boundaries": (4,), "right_boundaries": (4,)}
    roadgraph = RoadGraph(
        id=np.array(ids, np.int64),
        kind=np.array(kinds, np.int8),
        type=np.array(types, np.int8),
        points=Ragged.from_rows(points, np.float64, (3,)),
        speed_limit_mph=np.array(speed, np.float64),
        interpolating=np.array(interp, bool),
        **{k: Ragged.from_rows(v, np.int64, widths.get(k, ())) for k, v in lists.items()},
    )
    lanes, states, stops = [], [], []
    for d in p.dynamic_map_states:
        lanes.append([s.lane for s in d.lane_states])
        states.extend(s.state for s in d.lane_states)
        stops.extend((s.stop_point.x, s.stop_point.y, s.stop_point.z) for s in d.lane_states)
    return Scene(
        scenario_id=p.scenario_id,
        timestamps=np.array(p.timestamps_seconds, np.float64),
        current_time_index=p.current_time_index,
        sdc_track_index=p.sdc_track_index,
        tracks=Tracks(
            id=np.array([t.id for t in tracks], np.int32),
            object_type=np.array([t.object_type for t in tracks], np.int8),
            valid=valid,
            **cols,
        ),
        roadgraph=roadgraph,
        signals=TrafficSignals(
            lane=Ragged.from_rows(lanes, np.int64),
            state=np.array(states, np.int8),
            stop_point=np.array(stops, np.float64).reshape(-1, 3),
        ),
        tracks_to_predict=np.array([r.track_index for r in p.tracks_to_predict], np.int32),
        difficulty=np.array([r.difficulty for r in p.tracks_to_predict], np.int8),
        objects_of_interest=np.array(list(p.objects_of_interest), np.int32),
    )


def interleaved_ms(fns: dict, repeat: int) -> dict:
    """Median CPU milliseconds of each function (this process's CPU time: steadier than wall time
    on a shared machine), calling them in turn each round, after one warm-up call."""
    import statistics
    import time

    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            start = time.process_time()
            fn()
            times[name].append(time.process_time() - start)
    return {name: statistics.median(t) * 1e3 for name, t in times.items()}


def decoder_at(rev: str):
    """`scene_from_scenario_bytes` of kraken/womd/decode.py and wire.py at git revision `rev`,
    imported beside ours (both read the same kraken.scene), for an A/B in one process."""
    import importlib
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    tag = "".join(c if c.isalnum() else "_" for c in rev)
    folder = Path(tempfile.mkdtemp(prefix="kraken-decoder-"))

    def source(name: str) -> str:
        return subprocess.run(
            ["git", "show", f"{rev}:kraken/womd/{name}.py"], cwd=root, check=True, capture_output=True, text=True
        ).stdout

    (folder / f"wire_{tag}.py").write_text(source("wire"))
    (folder / f"decode_{tag}.py").write_text(
        source("decode")
        .replace("from kraken.womd import wire\n", f"import wire_{tag} as wire\n")
        .replace("from kraken.womd.wire import", f"from wire_{tag} import")
    )
    sys.path.insert(0, str(folder))
    return importlib.import_module(f"decode_{tag}").scene_from_scenario_bytes


def bench_records(files, records: int, repeat: int, against=()) -> None:
    from waymo_open_dataset.protos import scenario_pb2

    from kraken.womd.encode import LAYOUTS, relayout_scenario

    others = {rev: decoder_at(rev) for rev in against}
    print(
        f"{'record':<36} {'layout':<11} {'bytes':>9} {'parse ms':>9} {'naive ms':>9} {'ours ms':>8} "
        f"{'ours-parse':>10} {'ours/asc':>8} {'slow':>5}"
        + "".join(f" {rev[:10] + ' ms':>13} {'ours/it':>7}" for rev in others)
    )
    for path in files:
        for record in read_records(path):
            if record.index >= records:
                break
            layouts = {layout: relayout_scenario(record.data, layout, seed=record.index) for layout in LAYOUTS}
            fns = {}
            for layout, data in layouts.items():
                fns[("parse", layout)] = lambda data=data: scenario_pb2.Scenario.FromString(data)
                fns[("ours", layout)] = lambda data=data: scene_from_scenario_bytes(data)
                for rev, decode in others.items():
                    try:
                        decode(data)
                    except ValueError as err:  # an older decoder may refuse a valid layout
                        print(f"{rev} refuses {layout} record {record.index}: {err}")
                        continue
                    fns[(rev, layout)] = lambda data=data, decode=decode: decode(data)
            ms = interleaved_ms(fns, repeat)
            ascending = layouts["ascending"]
            naive = interleaved_ms(
                {"naive": lambda: scene_from_proto_naive(scenario_pb2.Scenario.FromString(ascending))},
                max(5, repeat // 5),
            )["naive"]
            name = f"{path.rsplit('/', 1)[-1]}#{record.index}"
            for layout, data in layouts.items():
                stats = {}
                scene_from_scenario_bytes(data, stats=stats)
                parse, ours = ms[("parse", layout)], ms[("ours", layout)]
                naive_text = f"{naive:>9.2f}" if layout == "ascending" else f"{'':>9}"
                print(
                    f"{name:<36} {layout:<11} {len(data):>9} {parse:>9.2f} {naive_text} {ours:>8.2f} "
                    f"{ours - parse:>10.2f} {ours / ms[('ours', 'ascending')]:>8.2f} {stats['slow_messages']:>5}"
                    + "".join(
                        f" {ms[(rev, layout)]:>13.2f} {ours / ms[(rev, layout)]:>7.2f}"
                        if (rev, layout) in ms
                        else f" {'refused':>13} {'':>7}"
                        for rev in others
                    )
                )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+")
    parser.add_argument("--records", type=int, default=1, help="records per file to time")
    parser.add_argument("--repeat", type=int, default=50)
    parser.add_argument(
        "--against",
        action="append",
        default=[],
        metavar="REV",
        help="also time the decoder of this git revision, interleaved (repeatable)",
    )
    args = parser.parse_args(argv)
    bench_records(args.files, args.records, args.repeat, args.against)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
