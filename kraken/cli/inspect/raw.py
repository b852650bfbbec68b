"""`kraken inspect raw FILE...`: one line (or JSON object) per WOMD record (Scenario or tf.Example).

Examples:
  kraken inspect raw data/sample/training.tfrecord-00000-of-00002
  kraken inspect raw scenario.tfrecord --json
  kraken inspect raw uncompressed/tf_example/validation/validation_tfexample.tfrecord-00000-of-00150

Each file is read as the format of its first record (--input-format auto) unless told.

A record that cannot be read or decoded gets a line with its error; the exit status is 1 when
any record was bad, 0 otherwise.
"""

from __future__ import annotations

import json
import sys
from typing import TYPE_CHECKING

from kraken.errors import RecordError

if TYPE_CHECKING:
    from kraken.scene import Scene

__all__ = ["add_parser", "run", "raw_summary"]


def add_parser(verbs) -> None:
    raw = verbs.add_parser(
        "raw", help="per-record summary of WOMD scenario TFRecord files", description=__doc__.splitlines()[0]
    )
    raw.add_argument("files", nargs="+", metavar="FILE", help="TFRecord files (plain or GZIP, local or URL)")
    raw.add_argument("--json", action="store_true", help="one JSON object per record")
    raw.add_argument(
        "--input-format",
        choices=("auto", "scenario", "tf_example"),
        default="auto",
        help="record format (default auto: each file as its first record's)",
    )


def raw_summary(scene: Scene, record_bytes: int, crc_ok: bool, input_format: str = "scenario") -> dict:
    """What `inspect raw` reports about one decoded record."""
    import numpy as np

    from kraken.scene import Difficulty, MapFeatureKind, ObjectType

    tracks = scene.tracks
    by_type = {
        t.name.lower(): int(np.sum(tracks.object_type == t)) for t in ObjectType if np.any(tracks.object_type == t)
    }
    kinds = scene.roadgraph.kind
    by_kind = {k.name.lower(): int(np.sum(kinds == k)) for k in MapFeatureKind if np.any(kinds == k)}
    return {
        "scenario_id": scene.scenario_id,
        "steps": scene.num_steps,
        "current_time_index": scene.current_time_index,
        "sdc_track_index": scene.sdc_track_index,
        "tracks": tracks.num_tracks,
        "tracks_by_type": by_type,
        "map_features": scene.roadgraph.num_features,
        "map_features_by_kind": by_kind,
        "map_points": scene.roadgraph.num_points,
        "tracks_to_predict": [
            {"track_index": int(i), "difficulty": Difficulty(int(d)).name.lower()}
            for i, d in zip(scene.tracks_to_predict, scene.difficulty)
        ],
        "objects_of_interest": [int(v) for v in scene.objects_of_interest],
        "record_bytes": record_bytes,
        "crc_ok": crc_ok,
        "format": input_format,
    }


def _line(path: str, index: int, summary: dict) -> str:
    types = " ".join(f"{k}={v}" for k, v in summary["tracks_by_type"].items())
    kinds = " ".join(f"{k}={v}" for k, v in summary["map_features_by_kind"].items())
    ttp = ",".join(
        f"{t['track_index']}:{t['difficulty'][-1] if t['difficulty'] != 'none' else 0}"
        for t in summary["tracks_to_predict"]
    )
    ooi = ",".join(str(v) for v in summary["objects_of_interest"]) or "-"
    return (
        f"{path}#{index} {summary['scenario_id']} steps={summary['steps']} "
        f"current={summary['current_time_index']} sdc={summary['sdc_track_index']} "
        f"tracks={summary['tracks']} ({types}) map={summary['map_features']} ({kinds}) "
        f"points={summary['map_points']} predict=[{ttp or '-'}] interest=[{ooi}] "
        f"bytes={summary['record_bytes']} crc={'ok' if summary['crc_ok'] else 'BAD'} format={summary['format']}"
    )


def run(args) -> int:
    from kraken.womd.records import peek_scenario_id, resolve_format, scene_from_record
    from kraken.womd.tfrecord import read_records

    bad = 0
    out = sys.stdout

    def report(err: RecordError) -> bool:
        nonlocal bad
        bad += 1
        if args.json:
            out.write(
                json.dumps(
                    {
                        "path": err.path,
                        "record": err.record,
                        "error": err.kind,
                        "field": err.field,
                        "scenario_id": err.scenario_id,
                        "message": str(err),
                    }
                )
                + "\n"
            )
        else:
            out.write(f"{err.path}#{err.record if err.record is not None else '-'} ERROR {err}\n")
        return True

    for path in args.files:
        fmt = resolve_format(args.input_format, path)
        for record in read_records(path, verify=False, handler=report):
            try:
                scene = scene_from_record(
                    record.data, fmt, path=path, record=record.index, auto=args.input_format == "auto"
                )
            except RecordError as err:
                if err.scenario_id is None:
                    err = RecordError(
                        err.kind,
                        err.reason,
                        path=path,
                        record=record.index,
                        field=err.field,
                        scenario_id=peek_scenario_id(record.data),
                    )
                report(err)
                continue
            summary = raw_summary(scene, len(record.data), record.crc_ok, fmt)
            if not record.crc_ok:
                bad += 1
            if args.json:
                out.write(json.dumps({"path": path, "record": record.index, **summary}) + "\n")
            else:
                out.write(_line(path, record.index, summary) + "\n")
    return 1 if bad else 0
