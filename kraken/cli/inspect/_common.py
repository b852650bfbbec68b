"""Shared bits of the inspect verbs: byte and number formatting, JSON output, OUTPUT loading."""

from __future__ import annotations

import json
import sys

from kraken.inspect.reports import fmt_bytes

__all__ = ["fmt_bytes", "emit_json", "add_json", "open_output"]


def emit_json(obj) -> None:
    sys.stdout.write(json.dumps(obj, sort_keys=False) + "\n")


def add_json(parser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def open_output(path: str):
    from kraken.inspect.output import Output

    return Output(path)
