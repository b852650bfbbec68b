"""The `kraken` command line: one tool, one module per subcommand under kraken/cli/.

Each subcommand module exposes `add_parser(subparsers)` and `run(args) -> int`.

Examples:
  kraken synth --out data/synth --files 2 --scenes-per-file 8 --seed 0
  kraken inspect raw data/synth/training.tfrecord-00000-of-00002
  kraken preprocess --input 'data/synth/*.tfrecord-*' --output data/shards --config configs/featurize/default.toml
  kraken train --config configs/cpu-small.toml --out runs/cpu-small
  kraken predict --checkpoint runs/cpu-small/best.pt --data data/demo/val/manifest.json --out val.ktb
"""

from __future__ import annotations

import argparse
import importlib
import sys

from kraken.errors import USER_ERRORS

__all__ = ["main"]

SUBCOMMANDS = (
    "synth",
    "preprocess",
    "inspect",
    "render_raster",
    "train",
    "predict",
    "eval",
    "tune_gmp",
    "submit",
    "plot",
    "ablate",
    "sweep_sigma",
    "diagnose_modes",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kraken", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in SUBCOMMANDS:
        importlib.import_module(f"kraken.cli.{name}").add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    # Only `preprocess` takes arguments it does not know: Beam's pipeline options.
    if unknown and not getattr(args, "passes_unknown_args", False):
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    args.unknown_args = unknown
    try:
        return args.run(args)
    except USER_ERRORS as err:
        # The user's mistakes get one line; anything else (a bug) keeps its traceback.
        print(f"kraken {args.command}: error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
