"""Local paths and URLs: the one test of which a path is."""

from __future__ import annotations

import os

__all__ = ["is_remote"]


def is_remote(path: str | os.PathLike) -> bool:
    """Whether `path` is a URL (`scheme://...`: gs://, s3://, http://, ...) rather than a local path.

    A `file://` URL is a URL here too; the readers that open it with open() strip the scheme
    themselves (kraken.data.shards, kraken.inspect.output).
    """
    return "://" in os.fspath(path)
