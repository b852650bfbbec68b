"""Benchmark: MTR's per-scene preprocessing (sshaoshuai/MTR data_preprocess.py, run unmodified
from --mtr, default $KRAKEN_MTR_REFERENCE) against kraken's featurize + encode with the vector
map, same run.

Usage (ETL environment: MTR imports TensorFlow and the Waymo protos):
  .venv-etl/bin/python tools/bench_mtr.py                      # $KRAKEN_WOMD_RECORD, $KRAKEN_MTR_REFERENCE
  .venv-etl/bin/python tools/bench_mtr.py SCENARIO.tfrecord --mtr MTR/mtr/datasets/waymo --repeat 20

Single-threaded, the methods interleaved in every round, the median over --repeat rounds, per
scene (the file's scenes in turn):
  MTR file    process_waymo_data_with_scenario_proto on a one-scene file: its TFRecord reader,
              parse, decode and the pickle it writes (parsing through _ScenarioTakingBytearray)
  MTR scene   its per-scene decoders without its reader: Scenario.FromString, then its
              decode_tracks / decode_map_features / decode_dynamic_map_states, pickle.dumps
  kraken      scene_from_scenario_bytes + sample_from_scene + encode_members, with rasters and
              vectors (the default) and with vectors only
Bytes are the pickle MTR writes and the sum of kraken's members (zstd-compressed bundles).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import pickle
import statistics
import sys
import tempfile
import time
import types
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

from kraken.features import ContentsConfig, FeaturizeConfig, sample_from_scene  # noqa: E402
from kraken.format import encode_members  # noqa: E402
from kraken.womd.decode import scene_from_scenario_bytes  # noqa: E402
from kraken.womd.tfrecord import read_records, write_records  # noqa: E402


def load_mtr(folder: Path):
    """MTR's data_preprocess module, its code unmodified (its sibling waymo_types is loaded first,
    under the name its `from waymo_types import ...` asks for), reading protos through
    _ScenarioTakingBytearray."""
    types_spec = importlib.util.spec_from_file_location("waymo_types", folder / "waymo_types.py")
    sys.modules["waymo_types"] = importlib.util.module_from_spec(types_spec)
    types_spec.loader.exec_module(sys.modules["waymo_types"])
    spec = importlib.util.spec_from_file_location("mtr_data_preprocess", folder / "data_preprocess.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.scenario_pb2 = types.SimpleNamespace(Scenario=_ScenarioTakingBytearray)
    return module


class _ScenarioTakingBytearray:
    """scenario_pb2.Scenario, but ParseFromString takes the bytearray MTR's file function passes:
    it was written for protobuf 3, and protobuf 4's upb parser accepts bytes only ("expected
    bytes, bytearray found"). Everything else is the proto's own."""

    def __init__(self):
        from waymo_open_dataset.protos import scenario_pb2

        self._proto = scenario_pb2.Scenario()

    def ParseFromString(self, data) -> int:
        return self._proto.ParseFromString(bytes(data))

    def __getattr__(self, name):
        return getattr(self._proto, name)


def mtr_scene_bytes(mtr, data: bytes) -> bytes:
    """MTR's per-scene decoders on one record, pickled (its file function adds a few scalars)."""
    from waymo_open_dataset.protos import scenario_pb2

    scenario = scenario_pb2.Scenario.FromString(data)
    return pickle.dumps(
        {
            "track_infos": mtr.decode_tracks_from_proto(scenario.tracks),
            "dynamic_map_infos": mtr.decode_dynamic_map_states_from_proto(scenario.dynamic_map_states),
            "map_infos": mtr.decode_map_features_from_proto(scenario.map_features),
        }
    )


def kraken_bytes(data: bytes, config: FeaturizeConfig) -> int:
    members = encode_members(sample_from_scene(scene_from_scenario_bytes(data), config))
    return sum(len(v) for v in members.values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "record",
        nargs="?",
        default=os.environ.get("KRAKEN_WOMD_RECORD"),
        help="a Scenario TFRecord file (default: $KRAKEN_WOMD_RECORD, the real WOMD record)",
    )
    parser.add_argument("--repeat", type=int, default=10, help="rounds (default 10)")
    parser.add_argument(
        "--mtr",
        default=os.environ.get("KRAKEN_MTR_REFERENCE"),
        help="folder of MTR's data_preprocess.py (default: $KRAKEN_MTR_REFERENCE)",
    )
    args = parser.parse_args()
    if args.record is None or args.mtr is None:
        parser.error("name the record and --mtr (or set KRAKEN_WOMD_RECORD and KRAKEN_MTR_REFERENCE)")

    mtr = load_mtr(Path(args.mtr))
    records = [r.data for r in read_records(args.record)]
    with tempfile.TemporaryDirectory(prefix="bench_mtr_") as tmp:
        run(mtr, records, Path(tmp), args)


def run(mtr, records: list[bytes], work: Path, args) -> None:
    files = []
    for i, data in enumerate(records):  # MTR's function reads files: one scene each
        files.append(str(work / f"scene{i}.tfrecord"))
        write_records(files[-1], [data])
    out_dir = work / "mtr_out"
    out_dir.mkdir()

    def mtr_file(i):
        mtr.process_waymo_data_with_scenario_proto(files[i], output_path=str(out_dir))

    methods = {
        "MTR file (reader, decode, pickle written)": mtr_file,
        "MTR scene (decode, pickle.dumps)": lambda i: mtr_scene_bytes(mtr, records[i]),
        "kraken rasters + vectors": lambda i: kraken_bytes(records[i], FeaturizeConfig()),
        "kraken vectors only": lambda i: kraken_bytes(
            records[i], FeaturizeConfig(contents=ContentsConfig(rasters=False))
        ),
    }
    times = {name: [] for name in methods}
    for i in range(len(records)):  # warm-up: imports, TensorFlow's first dataset
        for fn in methods.values():
            fn(i)
    for _ in range(args.repeat):
        for i in range(len(records)):
            for name, fn in methods.items():
                start = time.perf_counter()
                fn(i)
                times[name].append(time.perf_counter() - start)
    mtr_pickle = sum(p.stat().st_size for p in out_dir.iterdir()) / len(records)
    sizes = {
        "MTR file (reader, decode, pickle written)": mtr_pickle,
        "MTR scene (decode, pickle.dumps)": statistics.mean(len(mtr_scene_bytes(mtr, d)) for d in records),
        "kraken rasters + vectors": statistics.mean(kraken_bytes(d, FeaturizeConfig()) for d in records),
        "kraken vectors only": statistics.mean(
            kraken_bytes(d, FeaturizeConfig(contents=ContentsConfig(rasters=False))) for d in records
        ),
    }
    print(f"{len(records)} scene(s) of {args.record}, {args.repeat} rounds, median per scene\n")
    print("| method | ms per scene | bytes per scene |")
    print("| --- | ---: | ---: |")
    for name in methods:
        print(f"| {name} | {statistics.median(times[name]) * 1e3:.1f} | {sizes[name]:,.0f} |")


if __name__ == "__main__":
    main()
