"""Agent features: local-frame histories, gap interpolation, futures in both frames, masks."""

from __future__ import annotations

import numpy as np
import pytest

from kraken.features import AgentConfig, agent_features_from_scene, interpolate_gaps, sample_from_scene
from kraken.format.quantize import ANGLE_UNIT, POSITION_UNIT
from kraken.geometry import wrap_angle
from tests.helpers import make_scene, replace

HALF_CM = POSITION_UNIT / 2 + 1e-6


def _origin(scene):
    c = scene.current_time_index
    return np.array([scene.tracks.x[scene.sdc_track_index, c], scene.tracks.y[scene.sdc_track_index, c]])


def test_history_of_an_agent_driving_straight_reads_back_in_its_frame():
    scene = make_scene()
    sample = sample_from_scene(scene)
    # Agent 0 drives along +x at 10 m/s; agent 2 at 45 degrees at 4 m/s (valid from step 5).
    for row, speed in ((0, 10.0), (2, 4.0)):
        i = int(np.flatnonzero(sample.track_index == row)[0])
        t = (np.arange(11) - 10) * 0.1
        valid = sample.history_valid[i]
        assert valid.tolist() == ([True] * 11 if row == 0 else [False] * 5 + [True] * 6)
        h = sample.history[i][valid]
        np.testing.assert_allclose(h[:, 0], speed * t[valid], atol=HALF_CM)
        np.testing.assert_allclose(h[:, 1], 0.0, atol=HALF_CM)
        np.testing.assert_allclose(h[:, 2], 0.0, atol=ANGLE_UNIT)
        np.testing.assert_allclose(h[:, 3], speed, atol=0.006)
        np.testing.assert_allclose(h[:, 4], 0.0, atol=0.006)
        assert np.all(sample.history[i][~valid] == 0)


def test_interpolation_fills_a_3_step_gap_and_leaves_a_7_step_gap():
    t = np.arange(20, dtype=float)
    values = np.stack([t * 2.0, -t], axis=-1)[None]
    valid = np.ones((1, 20), bool)
    valid[0, 3:6] = False  # 3 steps
    valid[0, 9:16] = False  # 7 steps
    filled, filled_valid = interpolate_gaps(values * valid[..., None], valid, max_gap=5)
    assert filled_valid[0, 3:6].all() and not filled_valid[0, 9:16].any()
    np.testing.assert_allclose(filled[0, 3:6], values[0, 3:6])
    assert np.all(filled[0, 9:16] == 0)


def test_interpolation_never_extrapolates_and_takes_the_short_way_round_for_angles():
    valid = np.array([[False, True, False, True, False]])
    angles = np.array([[[0.0], [np.pi - 0.1], [0.0], [-np.pi + 0.1], [0.0]]])
    out, out_valid = interpolate_gaps(angles, valid, max_gap=5, angle_columns=(0,))
    assert out_valid.tolist() == [[False, True, True, True, False]]
    assert abs(abs(out[0, 2, 0]) - np.pi) < 1e-9  # through pi, not through 0


def test_history_gaps_are_interpolated_in_the_scene():
    scene = make_scene()
    valid = scene.tracks.valid.copy()
    valid[0, 3:6] = False  # 3-step gap inside the history window
    valid[1, 1:8] = False  # 7-step gap
    x = np.where(valid, scene.tracks.x, 0.0)  # what a missing state holds
    sample = sample_from_scene(replace(scene, tracks=replace(scene.tracks, valid=valid, x=x)))
    assert sample.history_valid[0].all()
    np.testing.assert_allclose(sample.history[0, 3:6, 0], [-7.0, -6.0, -5.0], atol=HALF_CM)
    assert sample.history_valid[1].tolist() == [True] + [False] * 7 + [True] * 3


def test_future_in_scene_and_agent_frames():
    scene = make_scene()
    sample = sample_from_scene(scene)
    origin = np.array(sample.meta["origin"])
    i = 2  # cyclist at 45 degrees, 4 m/s
    row = int(sample.track_index[i])
    c = scene.current_time_index
    steps = np.arange(c + 1, c + 81)
    np.testing.assert_allclose(sample.future[i, :, 0], scene.tracks.x[row, steps] - origin[0], atol=HALF_CM)
    np.testing.assert_allclose(sample.future[i, :, 1], scene.tracks.y[row, steps] - origin[1], atol=HALF_CM)
    local = sample.future_local[i]
    np.testing.assert_allclose(local[:, 0], 4.0 * 0.1 * np.arange(1, 81), atol=2 * HALF_CM)
    np.testing.assert_allclose(local[:, 1], 0.0, atol=2 * HALF_CM)
    assert sample.future_valid[i].all() and not sample.future_valid[1, 19:22].any()


def test_masks():
    scene = make_scene()
    sample = sample_from_scene(scene)
    assert sample.track_index.tolist() == [0, 1, 2]
    assert sample.is_sdc.tolist() == [True, False, False]
    assert sample.is_predict.tolist() == [True, False, True]
    assert sample.difficulty.tolist() == [1, 0, 2]
    assert sample.is_interest.tolist() == [True, False, True]  # ids 7 and 13
    assert sample.meta["origin"] == [float(v) for v in _origin(scene)]


def test_agents_invalid_at_the_current_step_are_left_out():
    scene = make_scene()
    valid = scene.tracks.valid.copy()
    valid[1, scene.current_time_index] = False
    sample = sample_from_scene(replace(scene, tracks=replace(scene.tracks, valid=valid)))
    assert sample.track_index.tolist() == [0, 2]


def test_testing_split_has_no_future():
    sample = sample_from_scene(make_scene(11), split="testing")
    assert sample.future is None and sample.future_valid is None and sample.future_local is None
    assert sample.history.shape == (3, 11, 5)


def test_history_does_not_depend_on_the_global_frame():
    scene = make_scene()
    a = agent_features_from_scene(scene, _origin(scene))
    angle = 0.7
    c, s = np.cos(angle), np.sin(angle)
    tr = scene.tracks
    rotated = replace(
        tr,
        x=c * tr.x - s * tr.y,
        y=s * tr.x + c * tr.y,
        heading=np.where(tr.valid, wrap_angle(tr.heading + angle), 0).astype(np.float32),
        vx=(c * tr.vx - s * tr.vy).astype(np.float32),
        vy=(s * tr.vx + c * tr.vy).astype(np.float32),
    )
    scene_r = replace(scene, tracks=rotated)
    b = agent_features_from_scene(scene_r, _origin(scene_r))
    np.testing.assert_allclose(a.history, b.history, atol=1e-4)


def test_config_is_checked():
    with pytest.raises(ValueError, match="max_gap"):
        AgentConfig(max_gap=-1)


def test_agent_features_are_the_contracts_agent_arrays():
    # The featurizer's output names and dtypes are the shard contract's (kraken.format.sample).
    import dataclasses

    from kraken.format.sample import AGENT_ARRAYS

    scene = make_scene()
    agents = agent_features_from_scene(scene, _origin(scene))
    assert [f.name for f in dataclasses.fields(agents)] == list(AGENT_ARRAYS)
    for name, (dtype, _) in AGENT_ARRAYS.items():
        assert getattr(agents, name).dtype == dtype, name
