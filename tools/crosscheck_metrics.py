"""Cross-check kraken.metrics.motion_metrics against the official py_metrics_ops.motion_metrics.

Usage (ETL environment; it needs the official op):
  .venv-etl/bin/python tools/crosscheck_metrics.py --synthetic 64
  .venv-etl/bin/python tools/crosscheck_metrics.py --tfrecord "$KRAKEN_WOMD_RECORD"
  .venv-etl/bin/python tools/crosscheck_metrics.py --inputs preds.npz --batch-size 0

Inputs, one of:
  --synthetic N   N scenes from kraken.synth.generate_scene(seed, "validation", 0, i) with
                  constant-velocity-plus-noise predictions (K modes) for their tracks_to_predict
  --tfrecord F    the Scenario records of F with perturbed ground truth as predictions
  --inputs F.npz  the op's arguments, saved under the op's names (prediction_trajectory, ...,
                  object_type; object_id and scenario_id optional); --batch-size 0 scores it
                  in one call
Both implementations score the same batches (--batch-size scenes each); the script prints the
largest absolute difference per output over all batches and cells, and our pooled table, and
exits 1 when a difference exceeds --tolerance (default 1e-6,
the largest difference accepted).
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ["CUDA_VISIBLE_DEVICES"] = ""  # TensorFlow must not map a GPU (see the Makefile)
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np

from kraken.metrics import (
    CHALLENGE_CONFIG,
    MotionMetrics,
    MotionMetricsAccumulator,
    config_to_proto_bytes,
    motion_metrics,
)
from kraken.metrics.synthetic import constant_velocity_predictions, perturbed_predictions, stack_batch

OP_ARGS = (
    "prediction_trajectory",
    "prediction_score",
    "ground_truth_trajectory",
    "ground_truth_is_valid",
    "prediction_ground_truth_indices",
    "prediction_ground_truth_indices_mask",
    "object_type",
    "object_id",
    "scenario_id",
)


def synthetic_batches(count: int, batch_size: int, seed: int, num_modes: int, noise: float):
    from kraken.synth import generate_scene

    rng = np.random.default_rng(seed)
    for start in range(0, count, batch_size):
        scenes = [generate_scene(seed, "validation", 0, i) for i in range(start, min(count, start + batch_size))]
        yield stack_batch([constant_velocity_predictions(s, rng, num_modes, noise) for s in scenes])


def tfrecord_batches(path: str, batch_size: int, seed: int, num_modes: int):
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.tfrecord import read_records

    rng = np.random.default_rng(seed)
    scenes = [scene_from_scenario_bytes(r.data) for r in read_records(path)]
    for start in range(0, len(scenes), batch_size):
        yield stack_batch([perturbed_predictions(s, rng, num_modes) for s in scenes[start : start + batch_size]])


def npz_batches(path: str, batch_size: int):
    with np.load(path) as data:
        arrays = {k: data[k] for k in OP_ARGS if k in data}
    missing = [k for k in OP_ARGS[:7] if k not in arrays]
    if missing:
        raise SystemExit(f"{path} should hold the op's arguments; missing {', '.join(missing)}")
    total = len(arrays["prediction_trajectory"])
    step = batch_size or total
    for start in range(0, total, step):
        yield {k: v[start : start + step] for k, v in arrays.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--synthetic", type=int, metavar="N")
    source.add_argument("--tfrecord")
    source.add_argument("--inputs", metavar="FILE.npz")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--modes", type=int, default=6)
    parser.add_argument("--noise", type=float, default=1.0, help="synthetic prediction noise, metres")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tolerance", type=float, default=1e-6)
    args = parser.parse_args(argv)

    from waymo_open_dataset.metrics.ops import py_metrics_ops

    if args.synthetic is not None:
        batches = synthetic_batches(args.synthetic, args.batch_size, args.seed, args.modes, args.noise)
    elif args.tfrecord:
        batches = tfrecord_batches(args.tfrecord, args.batch_size, args.seed, args.modes)
    else:
        batches = npz_batches(args.inputs, args.batch_size)

    config_bytes = config_to_proto_bytes(CHALLENGE_CONFIG)
    worst = dict.fromkeys(MotionMetrics.OP_OUTPUTS, 0.0)
    pooled = MotionMetricsAccumulator()
    scenes = calls = 0
    for batch in batches:
        ours = motion_metrics(**batch)
        official = py_metrics_ops.motion_metrics(config=config_bytes, **batch)
        for name, ref, mine in zip(MotionMetrics.OP_OUTPUTS, official, ours):
            worst[name] = max(worst[name], float(np.max(np.abs(np.asarray(ref) - mine))))
        pooled.update(**batch)
        scenes += len(batch["prediction_trajectory"])
        calls += 1

    print(f"{scenes} scenes in {calls} batches; max |official - ours| per output (all cells):")
    print("| output | max abs diff |\n|---|---|")
    for name, diff in worst.items():
        print(f"| {name} | {diff:.3g} |")
    result = pooled.result()
    print("\nours, pooled over all batches:")
    print("| cell | " + " | ".join(result.ALL_OUTPUTS) + " |")
    print("|---" * (len(result.ALL_OUTPUTS) + 1) + "|")
    for i, name in enumerate(result.names):
        print(f"| {name} | " + " | ".join(f"{getattr(result, k)[i]:.4f}" for k in result.ALL_OUTPUTS) + " |")
    failed = max(worst.values()) > args.tolerance
    print(
        f"\n{'FAIL' if failed else 'OK'}: largest difference {max(worst.values()):.3g} (tolerance {args.tolerance:g})"
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
