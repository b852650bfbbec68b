"""The typed scene model: WOMD scenarios as frozen dataclasses of numpy arrays."""

from kraken.scene.codes import (
    Difficulty,
    LaneType,
    MapFeatureKind,
    ObjectType,
    RoadEdgeType,
    RoadLineType,
    SignalState,
)
from kraken.scene.types import ROADGRAPH_LINKS, Ragged, RoadGraph, Scene, Tracks, TrafficSignals

__all__ = [
    "Difficulty",
    "LaneType",
    "MapFeatureKind",
    "ObjectType",
    "ROADGRAPH_LINKS",
    "Ragged",
    "RoadEdgeType",
    "RoadGraph",
    "RoadLineType",
    "Scene",
    "SignalState",
    "Tracks",
    "TrafficSignals",
]
