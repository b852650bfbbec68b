"""`kraken inspect VERB`: look inside WOMD records, pipeline outputs, shards and predictions.

Examples:
  kraken inspect raw scenario.tfrecord
  kraken inspect render-raw scenario.tfrecord --record 0 -o raw.png
  kraken inspect ls data/shards
  kraken inspect show data/shards 637f20cafde22ff8
  kraken inspect stats data/shards --json
  kraken inspect render data/shards 637f20cafde22ff8 -o scene.png --predictions preds.ktb
  kraken inspect validate data/shards
  kraken inspect diff data/shards-a data/shards-b
  kraken inspect serve data/shards --predictions preds.ktb --raw 'data/sample/*'

Every verb takes --json (one JSON object; `raw`: one per record). One module per verb under
kraken/cli/inspect/; each imports what it needs only when it runs, so `ls` and `show` load
no framework (no Beam, torch, TensorFlow or zarr).
Exit status: 0 when all is well, 1 when the verb found a problem (a bad record, a shard that
is missing or differs, a failed validation, outputs that differ), 2 for bad arguments.
"""

from __future__ import annotations

import importlib

__all__ = ["add_parser", "run", "VERBS"]

# verb -> module under kraken.cli.inspect
VERBS = {
    "raw": "raw",
    "render-raw": "render_raw",
    "ls": "ls",
    "show": "show",
    "stats": "stats",
    "render": "render",
    "validate": "validate",
    "diff": "diff",
    "serve": "serve",
}


def _module(verb: str):
    return importlib.import_module(f"kraken.cli.inspect.{VERBS[verb]}")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "inspect", help="look inside records, pipeline outputs and predictions", description=__doc__.splitlines()[0]
    )
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    for verb in VERBS:
        _module(verb).add_parser(verbs)
    parser.set_defaults(run=run)


def run(args) -> int:
    if args.verb not in VERBS:
        raise NotImplementedError(f"inspect verb should be one of {', '.join(VERBS)}, got {args.verb!r}")
    return _module(args.verb).run(args)


def __getattr__(name: str):
    # `from kraken.cli.inspect import raw_summary` keeps working without importing it eagerly.
    if name == "raw_summary":
        return _module("raw").raw_summary
    raise AttributeError(name)
