"""Measure: the same scenes read from Scenario and from tf.Example, raster channel by channel.

Usage (either environment):
  .venv-etl/bin/python tools/compare_formats.py "$KRAKEN_WOMD_RECORD"
  .venv-etl/bin/python tools/compare_formats.py --synth 20 --seed 0

Each Scenario record (or synthetic scene) is converted to its tf.Example by Waymo's rules
(kraken.synth.tf_example), both are decoded and featurized with the default config, and for
every raster channel it prints over all scenes:
  equal   share of all pixels with the same stored value in both rasters
  iou     |nonzero in both| / |nonzero in either| (1.0 when both are empty)
  nz_sc, nz_tf  non-zero pixels per scene, Scenario / tf.Example
and, per agent array of the two samples (agents matched by id), the largest difference.
"""

from __future__ import annotations

import argparse

import numpy as np

from kraken.features import FeaturizeConfig, sample_from_scene
from kraken.format.sample import AGENT_ARRAYS
from kraken.raster import CHANNEL_NAMES
from kraken.synth.tf_example import tf_example_bytes_from_scene
from kraken.womd.decode import scene_from_scenario_bytes
from kraken.womd.tf_example import ABSENT_CHANNELS, scene_from_tf_example_bytes

# Every agent array but track_index (the tf.Example's agent slots are not the Scenario's track rows).
AGENT_FIELDS = tuple(name for name in AGENT_ARRAYS if name != "track_index")


def scenes(args):
    if args.synth:
        from kraken.synth.scenario import generate_scene

        for i in range(args.synth):
            yield generate_scene(args.seed, "training", 0, i)
        return
    from kraken.womd.tfrecord import read_records

    for path in args.files:
        for record in read_records(path):
            yield scene_from_scenario_bytes(record.data, path=path, record=record.index)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", help="Scenario TFRecord files")
    parser.add_argument("--synth", type=int, default=0, help="use this many synthetic scenes instead")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    config = FeaturizeConfig()
    equal = np.zeros(len(CHANNEL_NAMES))
    both = np.zeros(len(CHANNEL_NAMES))
    either = np.zeros(len(CHANNEL_NAMES))
    nz_a = np.zeros(len(CHANNEL_NAMES))
    nz_b = np.zeros(len(CHANNEL_NAMES))
    pixels = 0
    n = 0
    agent_diff = {f: 0.0 for f in AGENT_FIELDS}
    agent_counts = []
    for scene in scenes(args):
        a = sample_from_scene(scene, config)
        b = sample_from_scene(
            scene_from_tf_example_bytes(tf_example_bytes_from_scene(scene)),
            config,
            input_format="tf_example",
            absent_channels=ABSENT_CHANNELS,
        )
        ra = np.concatenate([a.raster_map.astype(np.int32), a.raster_velocity.astype(np.int32)])
        rb = np.concatenate([b.raster_map.astype(np.int32), b.raster_velocity.astype(np.int32)])
        equal += (ra == rb).reshape(len(ra), -1).sum(axis=1)
        za, zb = (ra != 0).reshape(len(ra), -1), (rb != 0).reshape(len(rb), -1)
        both += (za & zb).sum(axis=1)
        either += (za | zb).sum(axis=1)
        nz_a += za.sum(axis=1)
        nz_b += zb.sum(axis=1)
        pixels += za.shape[1]
        n += 1
        # Agents: the same set (tf.Example keeps 128); compare them matched by id.
        order = {int(i): k for k, i in enumerate(a.id)}
        rows = np.array([order[int(i)] for i in b.id])
        agent_counts.append((len(a.id), len(b.id)))
        for f in AGENT_FIELDS:
            if getattr(a, f) is not None:
                d = np.abs(getattr(a, f)[rows].astype(np.float64) - getattr(b, f).astype(np.float64))
                agent_diff[f] = max(agent_diff[f], float(d.max(initial=0.0)))
    kept = sum(b for _, b in agent_counts)
    print(f"{n} scenes; agents in samples: Scenario {sum(a for a, _ in agent_counts)}, tf.Example {kept}")
    print(
        "largest |Scenario - tf.Example| per agent array: " + ", ".join(f"{f} {v:.3g}" for f, v in agent_diff.items())
    )
    print(f"{'channel':18s} {'equal':>9s} {'iou':>7s} {'nz_sc':>8s} {'nz_tf':>8s}")
    for i, name in enumerate(CHANNEL_NAMES):
        iou = both[i] / either[i] if either[i] else 1.0
        absent = "  (absent in tf.Example)" if name in ABSENT_CHANNELS else ""
        print(f"{name:18s} {equal[i] / pixels:9.5f} {iou:7.4f} {nz_a[i] / n:8.0f} {nz_b[i] / n:8.0f}{absent}")


if __name__ == "__main__":
    main()
