"""`kraken tune-gmp`: pick GMP's criterion, threshold and elimination per object type by validation mAP.

Examples:
  kraken tune-gmp --predictions val.ktb --data data/shards/shards --out gmp.json
  kraken tune-gmp --predictions val.ktb --data 'womd/validation.tfrecord-*' --metric soft_map \
      --thresholds 0.5 1 1.5

Writes the GmpConfig as JSON (kraken eval --gmp and kraken submit --gmp read it), with the
scores of every candidate under "tuning".
"""

from __future__ import annotations

import sys

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "tune-gmp",
        help="tune Greedy Mode Processing on a validation prediction file",
        description=__doc__.splitlines()[0],
    )
    parser.add_argument("--predictions", required=True, metavar="FILE.ktb", help="validation prediction file")
    parser.add_argument(
        "--data",
        required=True,
        nargs="+",
        metavar="GT",
        help="ground truth: TFRecord files/globs, *.zarr shards, or folders of them",
    )
    parser.add_argument("--out", default="gmp.json", metavar="GMP.json", help="where to write the config (gmp.json)")
    parser.add_argument("--metric", choices=("map", "soft_map"), default="map", help="what to maximise (mAP)")
    parser.add_argument(
        "--thresholds",
        nargs="+",
        type=float,
        metavar="T",
        help="thresholds to try, in hit-window units (default 0.25 ... 2)",
    )
    parser.add_argument("--criteria", nargs="+", choices=("final", "all_steps"), help="criteria to try (all)")
    parser.add_argument(
        "--eliminations",
        nargs="+",
        choices=("keep_most_probable", "average", "weighted_average"),
        help="elimination options to try (all)",
    )
    parser.set_defaults(run=run)


def run(args) -> int:
    from kraken.cli.scoring_files import load_ground_truth, save_gmp_config
    from kraken.format.predictions import read_predictions
    from kraken.metrics.gmp import Criterion, Elimination
    from kraken.metrics.tune import DEFAULT_THRESHOLDS, gmp_config_to_dict, tune_gmp

    predictions = read_predictions(args.predictions)
    ground_truth = load_ground_truth(args.data, predictions.scenario_ids)
    metric = {"map": "mean_average_precision", "soft_map": "soft_mean_average_precision"}[args.metric]

    def progress(i, n, cand, scores):
        print(
            f"\r[{i + 1}/{n}] {cand.criterion.value} {cand.threshold:g} {cand.elimination.value}    ",
            end="",
            file=sys.stderr,
            flush=True,
        )

    config, report = tune_gmp(
        predictions,
        ground_truth,
        thresholds=tuple(args.thresholds or DEFAULT_THRESHOLDS),
        criteria=tuple(Criterion(c) for c in (args.criteria or [c.value for c in Criterion])),
        eliminations=tuple(Elimination(e) for e in (args.eliminations or [e.value for e in Elimination])),
        metric=metric,
        progress=progress,
    )
    print(file=sys.stderr)
    chosen = gmp_config_to_dict(config)
    for name in ("vehicle", "pedestrian", "cyclist"):
        raw, best = report["raw"][name], report["best"][name]
        c = chosen[name]
        setting = "off" if c["threshold"] == 0 else f"{c['criterion']} x{c['threshold']:g} {c['elimination']}"
        if raw is None:
            print(f"{name:<11} no objects: off")
        else:
            print(f"{name:<11} {args.metric} {raw:.4f} -> {best:.4f} ({best - raw:+.4f})  {setting}")
    report["predictions"] = args.predictions
    report["scenarios"] = len(ground_truth)
    save_gmp_config(args.out, config, extra=report)
    print(f"wrote {args.out}")
    return 0
