"""kraken.paths: which paths are URLs."""

from __future__ import annotations

from pathlib import Path

import pytest

from kraken.paths import is_remote


@pytest.mark.parametrize("path", ["gs://bucket/a.tfrecord", "s3://b/out", "http://host/x.tar", "file:///tmp/x"])
def test_urls_are_remote(path):
    assert is_remote(path)


@pytest.mark.parametrize("path", ["data/shards", "/tmp/out", "C:/data", Path("/tmp/x"), "pipe:cat a.tar"])
def test_local_paths_are_not(path):
    assert not is_remote(path)
