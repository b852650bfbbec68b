"""`kraken diagnose-modes`: why mode probabilities rank the way they do, as calibration per type and horizon.

Examples:
  kraken diagnose-modes --data 'data/val-raw/*.tfrecord*' model.ktb cv.ktb [--json out.json]

Per file: for each type and 3/5/8 s, the hit rate of the most probable mode and its mean
probability, the reliability of that probability in bins, 1 - miss rate, the AUC of the top
probability for top hits (what mAP's sorting rewards; 0.5 = uninformative), how often the
closest mode is the most probable, the entropy (in log K), duplicate modes in the top mode's
hit window, the constant-velocity hit rate of the same agents and their trajectory classes
(kraken.metrics.calibration).
"""

from __future__ import annotations

import argparse
import json

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "diagnose-modes",
        help="calibration of prediction files' mode probabilities",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("predictions", nargs="+", metavar="FILE.ktb", help="prediction files (kraken predict)")
    parser.add_argument("--data", required=True, help="ground truth: TFRecords or shards, as for kraken eval")
    parser.add_argument("--json", metavar="OUT.json", help="write the reports here")
    parser.set_defaults(run=run)


def run(args) -> int:
    from kraken.cli.scoring_files import load_ground_truth
    from kraken.format.predictions import read_predictions
    from kraken.metrics.calibration import format_calibration, mode_calibration

    reports = {}
    gt = None
    for path in args.predictions:
        preds = read_predictions(path)
        if gt is None:
            gt = load_ground_truth(args.data, preds.scenario_ids)
        reports[path] = mode_calibration(preds, gt)
        print(f"== {path}")
        print(format_calibration(reports[path]))
        for name, cell in reports[path]["cells"].items():
            if name.endswith("_8"):
                rows = ", ".join(
                    f"{c} {n} ({cell['class_top_hit'][c]:.2f}/{cell['class_any_hit'][c]:.2f})"
                    for c, n in cell["classes"].items()
                )
                print(f"  {name[:-2]} at 8 s, trajectory class agents (top hit / any hit): {rows}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(reports, f, indent=1)
    return 0
