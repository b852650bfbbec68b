"""Featurization: a decoded Scene becomes a training Sample (raster + agents + masks)."""

from kraken.features.agents import AgentConfig, AgentFeatures, agent_features_from_scene, interpolate_gaps
from kraken.features.sample import ContentsConfig, FeaturizeConfig, sample_from_scene

__all__ = [
    "AgentConfig",
    "AgentFeatures",
    "ContentsConfig",
    "FeaturizeConfig",
    "agent_features_from_scene",
    "interpolate_gaps",
    "sample_from_scene",
]
