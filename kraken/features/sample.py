"""Scene -> Sample: the featurizer that the pipeline runs on every scenario."""

from __future__ import annotations

import dataclasses
import hashlib
import json

from kraken.errors import RecordError
from kraken.features.agents import AgentConfig, agent_features_from_scene
from kraken.features.vectors import vector_map_from_scene
from kraken.format.quantize import dequantize_future, dequantize_history, quantize_future, quantize_history
from kraken.format.sample import AGENT_ARRAYS, CONTENTS, CONTRACT_VERSION, Sample
from kraken.raster import RasterConfig, frame_of, raster_from_scene
from kraken.scene import Scene

__all__ = ["ContentsConfig", "FeaturizeConfig", "sample_from_scene"]


@dataclasses.dataclass(frozen=True)
class ContentsConfig:
    """What a sample holds besides its agents (meta.contents).

    Attributes:
      rasters: the 17 raster channels (raster.ktb).
      vectors: the vector map (map.ktb): every map feature and the history's signal states.
    """

    rasters: bool = True
    vectors: bool = True

    def __post_init__(self):
        if not (self.rasters or self.vectors):
            raise ValueError("a sample should hold rasters, vectors or both: rasters and vectors are both false")

    @property
    def names(self) -> list[str]:
        return [name for name in CONTENTS if getattr(self, name)]


@dataclasses.dataclass(frozen=True)
class FeaturizeConfig:
    """Everything that decides a sample's bytes besides the input.

    Attributes:
      raster: raster geometry and channel options.
      agents: history / future lengths and gap interpolation.
      contents: rasters, vectors or both.
    """

    raster: RasterConfig = RasterConfig()
    agents: AgentConfig = AgentConfig()
    contents: ContentsConfig = ContentsConfig()

    def to_dict(self) -> dict:
        return {"contract_version": CONTRACT_VERSION, **dataclasses.asdict(self)}

    def config_hash(self) -> str:
        """16 hex digits of sha256 over the canonical JSON of the config and contract version."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"), default=list)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def sample_from_scene(
    scene: Scene,
    config: FeaturizeConfig = FeaturizeConfig(),
    *,
    source: str = "",
    record: int = -1,
    split: str = "training",
    input_format: str = "scenario",
    absent_channels: tuple[str, ...] = (),
    absent_map_fields: tuple[str, ...] = (),
) -> Sample:
    """Featurizes one decoded scenario.

    Args:
      input_format: the WOMD format the scene was read from ("scenario" or "tf_example"),
        written to meta.input_format.
      absent_channels: raster channels the input format cannot fill (kraken.womd.records.
        absent_channels), written to meta.absent_channels; the raster still has all 17.
      absent_map_fields: RoadGraph attributes the input format does not hold (kraken.womd.
        records.absent_map_fields), written to meta.absent_map_fields; they are zeros and empty
        rows in the vector map.

    Raises:
      RecordError: kind "empty" for a scenario without map features, "missing_field" when the
        SDC is not valid at the current step (there is no raster centre).
    """
    where = {"path": source or None, "record": record if record >= 0 else None, "scenario_id": scene.scenario_id}
    if scene.roadgraph.num_features == 0:
        raise RecordError("empty", "the scenario has no map features", field="map_features", **where)
    if not scene.tracks.valid[scene.sdc_track_index, scene.current_time_index]:
        raise RecordError(
            "missing_field",
            "the SDC is not valid at the current step, so the scene has no centre",
            field=f"tracks[{scene.sdc_track_index}].states[{scene.current_time_index}].valid",
            **where,
        )
    center, angle = frame_of(scene, config.raster)
    # The raster is drawn from the vector map as stored (1 cm), so that drawing it again from a
    # sample's vectors gives it bit for bit (kraken.raster.from_vectors).
    roadgraph, signals = vector_map_from_scene(scene, center, config.agents.history_steps, where)
    raster = raster_from_scene(scene, config.raster, roadgraph) if config.contents.rasters else None
    agents = agent_features_from_scene(scene, center, config.agents)
    vectors = {"roadgraph": roadgraph, "signals": signals} if config.contents.vectors else {}
    meta = {
        "contract_version": CONTRACT_VERSION,
        "scenario_id": scene.scenario_id,
        "split": split,
        "source": source,
        "record": int(record),
        "config_hash": config.config_hash(),
        "origin": [float(v) for v in center],
        "raster_angle": float(angle),
        "contents": config.contents.names,
        **config.raster.geometry.to_meta(),
        "input_format": input_format,
        "absent_channels": sorted(absent_channels),
        "absent_map_fields": sorted(absent_map_fields) if config.contents.vectors else [],
    }
    # The sample holds exactly what the shard will hold (kraken.format.quantize), so encoding
    # and decoding it round-trips bit for bit.
    history = dequantize_history(quantize_history(agents.history, agents.history_valid))
    future = None
    if agents.future is not None:
        future = dequantize_future(
            *quantize_future(agents.future, agents.future_valid, agents.current), agents.future_valid, agents.current
        )
    arrays = {name: getattr(agents, name) for name in AGENT_ARRAYS}
    arrays.update(history=history, future=future)
    sample = Sample(
        scenario_id=scene.scenario_id,
        meta=meta,
        raster_map=raster.map if raster else None,
        raster_velocity=raster.velocity if raster else None,
        **arrays,
        **vectors,
    )
    sample.validate()
    return sample
