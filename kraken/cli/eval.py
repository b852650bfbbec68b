"""`kraken eval`: the Waymo metrics of a prediction file against ground truth.

Examples:
  kraken eval --predictions val.ktb --data data/shards/shards --json metrics.json
  kraken eval --predictions val.ktb --data 'womd/validation.tfrecord-*' --gmp gmp.json
  kraken eval --predictions val.ktb --data womd/validation_interactive --joint

Ground truth: raw WOMD TFRecords (exact) or *.zarr shards (future velocities approximated, see
kraken.metrics.ground_truth). Prints one row per (type, step) cell plus the averages; --json writes
the same numbers (cells, by_type, by_step, average). --buckets adds where mAP comes from: each
trajectory bucket's AP beside its hit share, the AP a perfect ranking of the same modes would get.
"""

from __future__ import annotations

import json
import os
import sys

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "eval", help="Waymo metrics of a prediction file", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--predictions", required=True, metavar="FILE.ktb", help="prediction file (kraken predict)")
    parser.add_argument(
        "--data",
        required=True,
        nargs="+",
        metavar="GT",
        help="ground truth: TFRecord files/globs, *.zarr shards, or folders of them",
    )
    parser.add_argument("--json", metavar="OUT.json", help="write the metrics as JSON")
    parser.add_argument(
        "--gmp",
        metavar="GMP.json",
        help="apply Greedy Mode Processing with this config first "
        "(kraken tune-gmp writes one); 'default' for the built-in settings",
    )
    parser.add_argument(
        "--joint",
        action="store_true",
        help="score pairwise joint predictions of the "
        "objects_of_interest pairs (interaction metrics) built from the marginal ones",
    )
    parser.add_argument("--joint-config", metavar="JOINT.json", help="JointConfig as JSON (implies --joint)")
    parser.add_argument(
        "--buckets",
        action="store_true",
        help="also print (and with --json write) each trajectory bucket's AP and hit share",
    )
    parser.add_argument(
        "--all-agents",
        action="store_true",
        help="score every predicted agent with ground truth, not only tracks_to_predict",
    )
    parser.set_defaults(run=run)


def run(args) -> int:
    from kraken.cli.scoring_files import load_gmp_config, load_ground_truth, load_joint_config
    from kraken.format.predictions import read_predictions
    from kraken.metrics.eval import accumulate_predictions, format_buckets, format_table, metrics_summary
    from kraken.metrics.gmp import GmpConfig
    from kraken.metrics.joint import JointConfig, joint_config_to_dict
    from kraken.metrics.tune import gmp_config_to_dict

    predictions = read_predictions(args.predictions)
    ground_truth = load_ground_truth(args.data, predictions.scenario_ids)
    gmp = None
    if args.gmp:
        gmp = GmpConfig() if args.gmp == "default" else load_gmp_config(args.gmp)
    joint = None
    if args.joint or args.joint_config:
        joint = load_joint_config(args.joint_config) if args.joint_config else JointConfig()
    acc = accumulate_predictions(predictions, ground_truth, gmp=gmp, joint=joint, all_agents=args.all_agents)
    summary = metrics_summary(acc.result())
    if args.buckets:
        summary["buckets"] = acc.bucket_report()
    approx = sum(not g.exact for g in ground_truth.values())
    summary["run"] = {
        "predictions": args.predictions,
        "data": args.data,
        "scenarios": len(ground_truth),
        "mode": "joint" if joint else "marginal",
        "gmp": gmp_config_to_dict(gmp) if gmp else None,
        "joint": joint_config_to_dict(joint) if joint else None,
        "approximate_ground_truth_scenarios": approx,
    }
    print(format_table(summary))
    if args.buckets:
        print()
        print(format_buckets(summary["buckets"]))
    if approx:
        print(
            f"note: {approx} scenarios scored against shard ground truth (approximate future velocities)",
            file=sys.stderr,
        )
    if args.json:
        _write_json(args.json, summary)
    return 0


def _write_json(path: str, data: dict) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"  # written whole, then renamed: no half-written metrics file
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, sort_keys=False)
        f.write("\n")
    os.replace(tmp, path)
