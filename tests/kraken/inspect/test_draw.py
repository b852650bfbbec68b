"""A scene as a picture (kraken/inspect/draw.py): the vector map over the raster, and samples
without rasters."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kraken.features import ContentsConfig, FeaturizeConfig, sample_from_scene
from kraken.inspect.draw import (
    SIGNAL_COLORS,
    VECTOR_COLORS,
    VECTOR_ORDER,
    render_sample,
    scene_to_pixel,
    signal_color,
    vector_map_in_pixels,
)
from kraken.raster import RasterConfig
from kraken.scene import MapFeatureKind, SignalState
from kraken.synth import generate_scene
from tests.helpers import make_scene

SCALE = 2


def _quiet(sample):
    """The sample with no agent flagged, so no trail is drawn over the map."""
    none = np.zeros(sample.num_agents, bool)
    return dataclasses.replace(sample, is_sdc=none, is_predict=none, is_interest=none)


def _px(sample, xy):
    return scene_to_pixel(xy, float(sample.meta["raster_angle"]), sample.geometry.resolution, sample.raster_size, SCALE)


def _count(image, rgb) -> int:
    """Pixels of colour rgb in the picture, the legend left out."""
    picture = image[:, : image.shape[0]]
    return int((picture == np.array(rgb, np.uint8)).all(-1).sum())


def _near(image, uv, rgb) -> bool:
    """Whether a pixel within one pixel of (u, v) has colour rgb."""
    c, r = int(uv[0]), int(uv[1])
    return bool((image[r - 1 : r + 2, c - 1 : c + 2] == np.array(rgb, np.uint8)).all(-1).any())


def test_the_vector_map_is_drawn_along_its_polylines_only_when_asked():
    sample = _quiet(sample_from_scene(make_scene()))
    plain = render_sample(sample, scale=SCALE)
    drawn = render_sample(sample, scale=SCALE, vectors=True)
    for color in (*VECTOR_COLORS.values(), *SIGNAL_COLORS.values()):
        assert _count(plain, color) == 0
    rg = sample.roadgraph
    lanes = np.concatenate([rg.points.row(int(np.flatnonzero(rg.id == i)[0])) for i in (100, 101)])
    # Clear of the SDC's box (4.7 m long, at the origin, with its outline) and of the signal's dot.
    stop_x = sample.signals.stop_point[-1, 0]
    clear = lanes[(np.abs(lanes[:, 0]) > 3.5) & (np.abs(lanes[:, 0] - stop_x) > 2)]
    assert len(clear) > 30
    assert all(_near(drawn, uv, VECTOR_COLORS["lane"]) for uv in _px(sample, clear[:, :2]))
    edge = rg.points.row(int(np.flatnonzero(rg.id == 300)[0]))
    assert all(_near(drawn, uv, VECTOR_COLORS["road_edge"]) for uv in _px(sample, edge[:, :2]))
    assert _count(drawn, VECTOR_COLORS["lane"]) >= len(clear)
    # Lane 100's light is GO at the current step: a green dot at its stop point.
    stop = _px(sample, sample.signals.stop_point[-1:, :2])[0]
    assert _near(drawn, stop, SIGNAL_COLORS["go"])
    # The agents stay on top: the SDC's box centre keeps its colour.
    centre = _px(sample, sample.current[sample.id == 7, :2])[0]
    assert (drawn[int(centre[1]), int(centre[0])] == plain[int(centre[1]), int(centre[0])]).all()


def test_features_outside_the_picture_are_left_out():
    # A 100 px raster (75 m) shows part of the synthetic map.
    sample = sample_from_scene(generate_scene(0, "training", 0, 0), FeaturizeConfig(raster=RasterConfig(size=100)))
    size = sample.raster_size * SCALE
    features, signals = vector_map_in_pixels(sample, lambda xy: _px(sample, xy), size)
    kept = {(f["kind"], f["id"]) for f in features}
    assert [VECTOR_ORDER.index(f["kind"]) for f in features] == sorted(VECTOR_ORDER.index(f["kind"]) for f in features)
    rg = sample.roadgraph
    for i in range(rg.num_features):
        uv = _px(sample, rg.points.row(i)[:, :2])
        reaches = len(uv) > 0 and (uv.max(0) >= 0).all() and (uv.min(0) <= size).all()
        assert ((MapFeatureKind(rg.kind[i]).name.lower(), int(rg.id[i])) in kept) == bool(reaches)
    assert 0 < len(kept) < rg.num_features
    last = slice(sample.signals.lane.offsets[-2], None)
    assert len(signals) <= len(sample.signals.lane.values[last])
    assert all(s["color"] == signal_color(s["state"]) for s in signals)


@pytest.mark.parametrize(
    "state, color",
    [
        (SignalState.STOP, "stop"),
        (SignalState.ARROW_STOP, "stop"),
        (SignalState.FLASHING_STOP, "stop"),
        (SignalState.CAUTION, "caution"),
        (SignalState.ARROW_CAUTION, "caution"),
        (SignalState.FLASHING_CAUTION, "caution"),
        (SignalState.GO, "go"),
        (SignalState.ARROW_GO, "go"),
        (SignalState.UNKNOWN, "unknown"),
        (99, "unknown"),
    ],
)
def test_signal_colours_follow_what_the_state_tells_a_driver(state, color):
    assert signal_color(int(state)) == color


def test_a_sample_without_rasters_is_drawn_on_its_raster_drawn_again_from_the_vectors():
    # make_scene's map is on the 1 cm grid: the raster drawn again is the stored one, bit for bit.
    both = sample_from_scene(make_scene())
    vectors_only = sample_from_scene(make_scene(), FeaturizeConfig(contents=ContentsConfig(rasters=False)))
    assert vectors_only.raster_map is None
    assert np.array_equal(render_sample(vectors_only, vectors=True), render_sample(both, vectors=True))


def test_vectors_need_a_vector_map():
    rasters_only = sample_from_scene(make_scene(), FeaturizeConfig(contents=ContentsConfig(vectors=False)))
    render_sample(rasters_only)
    with pytest.raises(ValueError, match="vector map"):
        render_sample(rasters_only, vectors=True)
