"""`kraken plot`: a PNG of training runs' loss and validation metrics (from their metrics.jsonl).

Examples:
  kraken plot runs/cpu-small                          # -> runs/cpu-small/curves.png
  kraken plot runs/a runs/b --labels A B --out ab.png --title "A against B"

TensorBoard reads the same figures from each run's tensorboard/ folder:
  tensorboard --logdir runs
"""

from __future__ import annotations

import os

from kraken.errors import UserError

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "plot", help="PNG of training runs' loss and validation curves", description=__doc__.splitlines()[0]
    )
    parser.add_argument("runs", nargs="+", metavar="RUN", help="training folders (or their metrics.jsonl)")
    parser.add_argument("--out", metavar="PNG", help="output file (default: RUN/curves.png of the first run)")
    parser.add_argument("--labels", nargs="+", metavar="NAME", help="one legend label per run (default: folder names)")
    parser.add_argument("--title", default="", help="figure title")
    parser.set_defaults(run=run)


def run(args) -> int:
    from kraken.train.plot import plot_runs, read_metrics

    labels = args.labels or [os.path.basename(os.path.normpath(r)) or r for r in args.runs]
    if len(labels) != len(args.runs):
        raise UserError(f"--labels should give one label per run ({len(args.runs)}), got {len(labels)}")
    runs = {label: read_metrics(r) for label, r in zip(labels, args.runs)}
    first = args.runs[0] if os.path.isdir(args.runs[0]) else os.path.dirname(args.runs[0]) or "."
    out = plot_runs(runs, args.out or os.path.join(first, "curves.png"), args.title)
    print(f"plot: {len(runs)} run(s) -> {out}")
    return 0
