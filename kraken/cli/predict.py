"""`kraken predict`: write a prediction file (.ktb, kraken.format.predictions) for shards.

Examples:
  kraken predict --checkpoint runs/cpu-small/best.pt --data data/demo/val/manifest.json --out runs/cpu-small/val.ktb
  kraken predict --baseline constant-velocity --data data/demo/val/manifest.json --out runs/cv-val.ktb
  kraken predict --checkpoint runs/paper/checkpoint.pt --data 'shards/validation-{000000..000149}.tar' \
      --out val.ktb --device cuda --batch-size 32

Every tracks_to_predict agent of every scenario gets 6 modes x 80 steps (x, y in the scene
frame: add the file's origin for the global frame), mode probabilities, Sigma (a, b, c) and
its heading; meta.model holds the name, parameter count and config hash. Where the data has
ground truth, the plain minADE (mean over the 80 steps, best mode, in metres) is printed.
"""

from __future__ import annotations

import argparse

from kraken.errors import UserError

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "predict",
        help="write a prediction file from a checkpoint or a baseline",
        description=__doc__.splitlines()[0],
        epilog=__doc__.split("\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--checkpoint", help="a kraken train checkpoint (checkpoint.pt / best.pt)")
    which.add_argument("--baseline", choices=("constant-velocity",), help="a baseline predictor instead")
    parser.add_argument("--data", required=True, help="manifest.json, brace pattern or tar shard(s)")
    parser.add_argument("--out", required=True, help="the prediction file to write (.ktb)")
    parser.add_argument("--split", default="validation", help="split name written to the file (default validation)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--num-workers", type=int, default=0)
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--max-scenes", type=int, default=0, help="stop after this many scenarios (0: all)")
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    import json
    import time

    from kraken.format.predictions import write_predictions
    from kraken.train.predict import constant_velocity_predictor, load_predictor, predict_shards

    if args.batch_size < 1:
        raise UserError(f"--batch-size should be >= 1, got {args.batch_size}")
    start = time.perf_counter()
    predictor = load_predictor(args.checkpoint, args.device) if args.checkpoint else constant_velocity_predictor()
    predictions, summary = predict_shards(
        predictor,
        args.data,
        batch_size=args.batch_size,
        num_workers=args.num_workers,
        device=args.device,
        split=args.split,
        max_scenes=args.max_scenes,
    )
    write_predictions(args.out, predictions)
    summary = {"model": predictor.name, **summary, "seconds": round(time.perf_counter() - start, 2), "out": args.out}
    print("predict: " + json.dumps(summary))
    return 0
