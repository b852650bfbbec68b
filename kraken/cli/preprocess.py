"""`kraken preprocess`: WOMD scenario TFRecords -> training shards, by the Beam pipeline of pipelines/.

The same command as `python -m pipelines.preprocess`, with the same options; run it in the ETL
environment (.venv-etl), where Beam and TensorFlow live.
"""

from __future__ import annotations

import argparse

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    # The pipeline's package owns its options; its module imports nothing heavy at the top.
    from pipelines.preprocess import __doc__ as pipeline_doc
    from pipelines.preprocess import add_arguments

    parser = subparsers.add_parser(
        "preprocess",
        help="run the Beam pipeline: WOMD TFRecords -> WebDataset / Zarr shards",
        description=__doc__.splitlines()[0],
        epilog=__doc__.split("\n", 2)[2] + "\n" + pipeline_doc.split("\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser)
    # Arguments the parser does not know are Beam's (kraken.cli.main hands them over).
    parser.set_defaults(run=run, passes_unknown_args=True)
    return parser


def run(args) -> int:
    from pipelines.preprocess import run_parsed

    return run_parsed(args, args.unknown_args)
