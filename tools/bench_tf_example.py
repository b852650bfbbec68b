"""Benchmark: tf.Example bytes -> Scene (ours against protobuf + numpy), and featurize + encode
of a scene read from tf.Example against the same scene read from its Scenario.

Usage (ETL environment: the baselines need TensorFlow's Example proto):
  .venv-etl/bin/python tools/bench_tf_example.py "$KRAKEN_WOMD_RECORD"
  .venv-etl/bin/python tools/bench_tf_example.py data/synth/training.tfrecord-00000-of-00002 --records 4

Each Scenario record is converted to its tf.Example (kraken.synth.tf_example, Waymo's rules),
then, single-threaded, with the methods interleaved in every round (A B C A B C ...) and the
median over --repeat rounds:
  parse  tf.train.Example.FromString (upb): the floor
  naive  parse, then np.array(...) of every feature's value list, then the same scene assembly
  ours   kraken.womd.tf_example.scene_from_tf_example_bytes (no protobuf runtime)
  featurize+encode  kraken.features.sample_from_scene + kraken.format.encode_members of the
         scene read from the Scenario and of the one read from the tf.Example
It prints `ours - parse` (target: at most 3 ms), naive/ours, and the
tf.Example/Scenario featurize+encode ratio (target: at most 1.20), each twice: from wall time
and from this thread's CPU time (time.thread_time), which a loaded machine inflates far less
(a preempted call keeps counting wall time, not CPU time).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import numpy as np  # noqa: E402

from kraken.features import FeaturizeConfig, sample_from_scene  # noqa: E402
from kraken.format import encode_members  # noqa: E402
from kraken.synth.tf_example import tf_example_bytes_from_scene  # noqa: E402
from kraken.womd import tf_example  # noqa: E402
from kraken.womd.decode import scene_from_scenario_bytes  # noqa: E402
from kraken.womd.tfrecord import read_records  # noqa: E402


def naive_scene(example_pb2, data: bytes):
    proto = example_pb2.Example.FromString(data)
    values = {}
    for key, feature in proto.features.feature.items():
        kind = feature.WhichOneof("kind")
        if kind == "float_list":
            values[key] = np.array(feature.float_list.value, np.float32)
        elif kind == "int64_list":
            values[key] = np.array(feature.int64_list.value, np.int64)
        elif kind == "bytes_list":
            values[key] = list(feature.bytes_list.value)
    scene = tf_example._scene(values)
    scene.validate()
    return scene


def interleaved_ms(methods: dict, repeat: int, clock=time.perf_counter) -> dict:
    """Median ms of each method, the methods called in turn in every round (after a warm-up)."""
    times = {name: [] for name in methods}
    for fn in methods.values():
        fn()
    for _ in range(repeat):
        for name, fn in methods.items():
            start = clock()
            fn()
            times[name].append(clock() - start)
    return {name: 1000.0 * float(np.median(t)) for name, t in times.items()}


def line(label: str, decode: dict, featurize: dict) -> str:
    return (
        f"  {label:4s} parse {decode['parse']:.2f} ms  naive {decode['naive']:.2f} ms  ours {decode['ours']:.2f} ms  "
        f"ours-parse {decode['ours'] - decode['parse']:+.2f} ms  naive/ours {decode['naive'] / decode['ours']:.2f}x  |  "
        f"featurize+encode scenario {featurize['scenario']:.1f} ms  tf_example {featurize['tf_example']:.1f} ms  "
        f"ratio {featurize['tf_example'] / featurize['scenario']:.3f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file", help="Scenario TFRecord file")
    parser.add_argument("--records", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=30)
    args = parser.parse_args()
    from tensorflow.core.example import example_pb2

    config = FeaturizeConfig()
    rows = []
    for record in read_records(args.file):
        if record.index >= args.records:
            break
        scene = scene_from_scenario_bytes(record.data)
        data = tf_example_bytes_from_scene(scene)
        from_example = tf_example.scene_from_tf_example_bytes(data)
        decoders = {
            "parse": lambda: example_pb2.Example.FromString(data),
            "naive": lambda: naive_scene(example_pb2, data),
            "ours": lambda: tf_example.scene_from_tf_example_bytes(data),
        }
        featurizers = {
            "scenario": lambda: encode_members(sample_from_scene(scene, config)),
            "tf_example": lambda: encode_members(
                sample_from_scene(
                    from_example, config, input_format="tf_example", absent_channels=tf_example.ABSENT_CHANNELS
                )
            ),
        }
        print(f"{scene.scenario_id} {len(data) / 1e6:.2f} MB tf.Example", flush=True)
        for label, clock in (("wall", time.perf_counter), ("cpu", time.thread_time)):
            decode = interleaved_ms(decoders, args.repeat, clock)
            featurize = interleaved_ms(featurizers, max(5, args.repeat // 3), clock)
            rows.append((label, decode, featurize))
            print(line(label, decode, featurize), flush=True)
    for label in ("wall", "cpu"):
        mine = [(d, f) for lab, d, f in rows if lab == label]
        if len(mine) > 1:
            over = [d["ours"] - d["parse"] for d, _ in mine]
            ratio = [f["tf_example"] / f["scenario"] for _, f in mine]
            print(
                f"{label}: median over {len(mine)} records: ours-parse {np.median(over):+.2f} ms (max "
                f"{max(over):+.2f}), featurize+encode ratio {np.median(ratio):.3f} (max {max(ratio):.3f})"
            )


if __name__ == "__main__":
    main()
