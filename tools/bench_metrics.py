"""Benchmark: Waymo motion metrics, kraken.metrics against the official op, in scenes per second.

Usage:
  .venv-etl/bin/python tools/bench_metrics.py --scenes 256            # ours and the official op
  .venv-train/bin/python tools/bench_metrics.py --scenes 256 --no-official   # ours only

Inputs are kraken.synth validation scenes (all their tracks as ground truth, ~50-200 agents)
with constant-velocity-plus-noise predictions for their tracks_to_predict (K = --modes), built
once and stacked into batches of --batch-size; input building is not timed. Each implementation
scores every batch (the op call per batch; ours through one MotionMetricsAccumulator, i.e.
pooled); the time is the median of --repeat passes, single-threaded for ours (numpy), the op as
TensorFlow runs it. Prints a markdown table with scenes/s and the time 44k validation scenes
would take at that rate.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ["CUDA_VISIBLE_DEVICES"] = ""  # TensorFlow must not map a GPU (see the Makefile)
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np

from kraken.metrics import CHALLENGE_CONFIG, MotionMetricsAccumulator, config_to_proto_bytes
from kraken.metrics.synthetic import constant_velocity_predictions, stack_batch
from kraken.synth import generate_scene

VALIDATION_SCENES = 44_097


def passes(fn, repeat: int) -> float:
    fn()  # warm-up (TensorFlow builds the op on first use)
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=256)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--modes", type=int, default=6)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-official", action="store_true", help="skip the op (no TensorFlow needed)")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    scenes = [generate_scene(args.seed, "validation", 0, i) for i in range(args.scenes)]
    batches = [
        stack_batch([constant_velocity_predictions(s, rng, args.modes) for s in scenes[i : i + args.batch_size]])
        for i in range(0, len(scenes), args.batch_size)
    ]
    agents = np.mean([b["ground_truth_trajectory"].shape[1] for b in batches])
    objects = sum(int(b["prediction_ground_truth_indices_mask"].any(-1).sum()) for b in batches)

    def ours():
        acc = MotionMetricsAccumulator(CHALLENGE_CONFIG)
        for b in batches:
            acc.update(**b)
        return acc.result()

    rows = [("kraken.metrics (numpy)", passes(ours, args.repeat))]
    if not args.no_official:
        from waymo_open_dataset.metrics.ops import py_metrics_ops

        config = config_to_proto_bytes(CHALLENGE_CONFIG)

        def official():
            return [py_metrics_ops.motion_metrics(config=config, **b) for b in batches]

        rows.append(("py_metrics_ops.motion_metrics (official)", passes(official, args.repeat)))

    print(
        f"{args.scenes} synthetic validation scenes, {objects} predicted objects, K = {args.modes}, "
        f"batches of {args.batch_size} (mean padded A = {agents:.0f}), median of {args.repeat}\n"
    )
    print("| implementation | seconds | scenes/s | 44k validation scenes |")
    print("|---|---|---|---|")
    for name, seconds in rows:
        rate = args.scenes / seconds
        print(f"| {name} | {seconds:.3f} | {rate:,.0f} | {VALIDATION_SCENES / rate / 60:.1f} min |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
