"""What the scene page draws (kraken/inspect/serve/scenes.py), on samples featurized here: the
vector map in raster pixels."""

from __future__ import annotations

import json

import numpy as np

from kraken.features import ContentsConfig, FeaturizeConfig, sample_from_scene
from kraken.inspect.draw import scene_to_pixel
from kraken.inspect.serve.scenes import vector_map_json
from kraken.scene import SignalState
from tests.helpers import make_scene


def _px(sample):
    angle, resolution, size = float(sample.meta["raster_angle"]), sample.geometry.resolution, sample.raster_size
    return lambda xy: scene_to_pixel(xy, angle, resolution, size)


def test_the_vector_map_is_sent_in_raster_pixels():
    sample = sample_from_scene(make_scene())
    vector_map = json.loads(json.dumps(vector_map_json(sample, _px(sample), sample.raster_size)))  # plain JSON
    rg = sample.roadgraph
    features = {f["id"]: f for f in vector_map["features"]}
    assert sorted(features) == sorted(rg.id.tolist())  # the whole small map lies inside the raster
    for i, feature_id in enumerate(rg.id.tolist()):
        f = features[feature_id]
        assert np.allclose(f["points"], _px(sample)(rg.points.row(i)[:, :2]), atol=0.005)
        assert f["closed"] == (f["kind"] in ("crosswalk", "speed_bump", "driveway"))
    assert features[100]["kind"] == "lane" and features[400]["kind"] == "stop_sign"
    (signal,) = vector_map["signals"]  # lane 100's light at the current step
    assert signal["lane"] == 100 and signal["state"] == SignalState.GO and signal["color"] == "go"
    assert np.allclose(signal["point"], _px(sample)(sample.signals.stop_point[-1, :2]), atol=0.005)


def test_a_sample_without_a_vector_map_sends_none():
    sample = sample_from_scene(make_scene(), FeaturizeConfig(contents=ContentsConfig(vectors=False)))
    assert vector_map_json(sample, _px(sample), sample.raster_size) is None
