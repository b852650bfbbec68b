"""Scenario ids by the hundred thousand: exact repeats found with one sort of a fixed-width byte
array (~20 bytes an id), not a dict or set of every id (~150 bytes an entry).

Used by the planner (pipelines.shard.find_id_groups: which input records claim one id) and
by `kraken inspect validate` (is every id of an output unique).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

__all__ = ["id_keys", "key_id", "first_occurrences"]


def id_keys(ids: Iterable[str]) -> np.ndarray:
    """Ids as a fixed-width bytes array ("S" dtype), one row an id, exact for any content: a
    trailing 0x01 keeps ids that end in NUL bytes apart ("S" arrays strip trailing NULs)."""
    return np.array([sid.encode("utf-8") + b"\x01" for sid in ids], dtype=bytes)


def key_id(key: bytes) -> str:
    """The id of one `id_keys` row."""
    return key[:-1].decode("utf-8")


def first_occurrences(keys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The keys of several `id_keys` arrays joined, and for each row the row of its id's first
    occurrence (its own row when it is the first)."""
    width = max((k.dtype.itemsize for k in keys), default=1)
    joined = np.concatenate([k.astype(f"S{width}") for k in keys]) if keys else np.zeros(0, f"S{width}")
    _, first, inverse = np.unique(joined, return_index=True, return_inverse=True)
    return joined, first[inverse.reshape(-1)]
