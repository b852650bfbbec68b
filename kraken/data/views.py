"""Sample views: what one training example is. Scene mode: a scene with all its agents. Agent mode:
a scene and one of its tracks_to_predict agents (the paper trains on these interesting agents).

    items_from_sample(sample, "scene")   -> [Item(sample, target=-1)]
    items_from_sample(sample, "agent")   -> [Item(sample, target=i) for each i with is_predict[i]]

`target` indexes the sample's agent axis (the A axis of every agent array, and of the padded
batch), not the scenario's track list (that is `track_index[target]`). In agent mode the items of
one scene come out one after another, sharing one decoded Sample (one raster in memory); the
sample shuffle buffer mixes scenes, not agents. A scene without tracks_to_predict agents gives no
item in agent mode.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kraken.errors import FormatError
from kraken.format import Sample, decode_bundle
from kraken.format.sample import CONTENTS

__all__ = [
    "VIEWS",
    "RASTER_FORMS",
    "VECTOR_FORMS",
    "check_vectors",
    "Item",
    "items_from_sample",
    "count_items",
    "check_view",
    "check_rasters",
    "check_contents",
]

VIEWS = ("scene", "agent")
RASTER_FORMS = ("sparse", "dense")  # how a dataset gives a sample's raster (kraken.data.raster)
# How a dataset gives a sample's vector map: the RoadGraph and signals, or its points alone
# (Sample.map_points: what the polyline view reads, kraken.data.polylines).
VECTOR_FORMS = ("full", "points")


@dataclasses.dataclass(frozen=True)
class Item:
    """One example before collation.

    Attributes:
      sample: the decoded scene.
      target: the agent index (agent mode), -1 in scene mode.
      stream: (rank, worker, index): where the item came from in a streaming epoch (index counts
        the items of that rank and worker's stream from the epoch's start); (-1, -1, i) for
        map-style datasets, i the dataset index.
      errors: the stream's skipped (shards, samples, messages) so far when it skipped any, else
        None (kraken.data.errors.ErrorCounts.snapshot).
    """

    sample: Sample
    target: int = -1
    stream: tuple[int, int, int] = (-1, -1, -1)
    errors: tuple | None = None


def check_view(view: str) -> str:
    if view not in VIEWS:
        raise ValueError(f"view should be one of {VIEWS}, got {view!r}")
    return view


def check_rasters(rasters: str) -> str:
    if rasters not in RASTER_FORMS:
        raise ValueError(f"rasters should be one of {RASTER_FORMS}, got {rasters!r}")
    return rasters


def check_vectors(vectors: str) -> str:
    if vectors not in VECTOR_FORMS:
        raise ValueError(f"vectors should be one of {VECTOR_FORMS}, got {vectors!r}")
    return vectors


def check_contents(contents) -> tuple[str, ...] | None:
    """None (decode all a sample holds) or a non-empty tuple of CONTENTS names."""
    if contents is None:
        return None
    if isinstance(contents, str) or not contents or any(c not in CONTENTS for c in contents):
        raise ValueError(f"contents should be None or a non-empty tuple of {CONTENTS}, got {contents!r}")
    return tuple(contents)


def targets_of(is_predict: np.ndarray, view: str) -> list[int]:
    if view == "scene":
        return [-1]
    return [int(i) for i in np.flatnonzero(is_predict)]


def items_from_sample(sample: Sample, view: str) -> list[Item]:
    """The items of one scene in `view` ("scene" or "agent"), without stream positions."""
    return [Item(sample, t) for t in targets_of(sample.is_predict, check_view(view))]


def count_items(raw: dict, view: str) -> int:
    """How many items a raw (undecoded) sample gives, for skipping on resume without decoding it.

    Scene mode: 1. Agent mode: the tracks_to_predict agents, read from agents.ktb alone (~5% of a
    sample's decode time); 0 when that bundle does not decode. The live stream advances its index
    by the same number, whatever happens to the full decode, so a resumed stream lines up.
    """
    if view == "scene":
        return 1
    try:
        return int(np.count_nonzero(decode_bundle(raw["agents.ktb"])["is_predict"]))
    except (FormatError, KeyError):  # the live path counts 0 for this sample too
        return 0
