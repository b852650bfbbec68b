"""Clones: distinct real Scenario protos (new ids, every coordinate moved rigidly), reproducible."""

from __future__ import annotations

import numpy as np
import pytest

from kraken.errors import RecordError
from kraken.synth.clone import cloned_records, rigid_transform, small_scene, with_scenario_id, write_clone_files
from kraken.womd.decode import scene_from_scenario_bytes
from kraken.womd.encode import scenario_bytes_from_scene
from kraken.womd.records import peek_scenario_id
from tests.helpers import make_scene


def _pairwise(points: np.ndarray) -> np.ndarray:
    return np.hypot(*(points[:, None, :2] - points[None, :, :2]).transpose(2, 0, 1))


def test_a_rigid_transform_keeps_shapes_and_moves_everything():
    scene = make_scene()
    moved = rigid_transform(scene, "moved0000000000a", 1.1, (250.0, -40.0))
    assert moved.scenario_id == "moved0000000000a"
    for before, after in (
        (scene.roadgraph.points.values, moved.roadgraph.points.values),
        (
            np.stack([scene.tracks.x[:, 20], scene.tracks.y[:, 20]], 1),
            np.stack([moved.tracks.x[:, 20], moved.tracks.y[:, 20]], 1),
        ),
    ):
        assert np.allclose(_pairwise(before), _pairwise(after))
        assert not np.allclose(before[:, :2], after[:, :2])
    turn = np.angle(np.exp(1j * (moved.tracks.heading - scene.tracks.heading)))
    assert np.allclose(turn, 1.1, atol=1e-5)
    assert np.allclose(np.hypot(moved.tracks.vx, moved.tracks.vy), np.hypot(scene.tracks.vx, scene.tracks.vy))


def test_clones_are_distinct_valid_and_reproducible(tmp_path):
    sources = [scenario_bytes_from_scene(make_scene()), scenario_bytes_from_scene(make_scene(origin=(0.0, 5.0)))]
    clones = list(cloned_records(sources, seed=3, first=0, count=5))
    assert len(set(clones)) == 5 and not set(clones) & set(sources)
    ids = [scene_from_scenario_bytes(c).scenario_id for c in clones]
    assert len(set(ids)) == 5 and all(len(i) == 16 for i in ids)
    assert list(cloned_records(sources, seed=3, first=2, count=2)) == clones[2:4]
    one = write_clone_files(str(tmp_path / "a"), sources, num_files=2, scenes_per_file=2, seed=3, workers=1)
    assert [r[1] for r in one] == [2, 2]
    assert (tmp_path / "a" / "training.tfrecord-00001-of-00002").is_file()


def test_a_small_scene_is_valid_small_and_keeps_the_sdc():
    from kraken.features import sample_from_scene

    scene = make_scene()
    small = small_scene(scene, max_tracks=2, max_features=3, max_points=4)
    assert small.tracks.num_tracks == 2 and small.roadgraph.num_features == 3
    assert small.tracks.id[small.sdc_track_index] == scene.tracks.id[scene.sdc_track_index]
    assert np.all(small.roadgraph.points.lengths <= 4)
    data = scenario_bytes_from_scene(small)
    assert len(data) < len(scenario_bytes_from_scene(scene))
    sample_from_scene(scene_from_scenario_bytes(data))  # featurizes: a usable scene


def test_an_id_only_clone_changes_the_id_and_nothing_else():
    data = scenario_bytes_from_scene(make_scene())
    scene = scene_from_scenario_bytes(data)
    for new in ("x", "abcdef0123456789", "a-longer-id-than-before-" * 2):
        clone = scene_from_scenario_bytes(with_scenario_id(data, new))
        assert clone.scenario_id == new
        assert np.array_equal(clone.tracks.x, scene.tracks.x) and np.array_equal(
            clone.roadgraph.points.values, scene.roadgraph.points.values
        )
    # An id of 128 bytes or more needs a two-byte length varint: the clone holds it whole (the
    # decoder then refuses it, as an id longer than 64 characters cannot name a sample's files).
    long_id = "a-much-longer-id-than-before-" * 5
    clone = with_scenario_id(data, long_id)
    assert peek_scenario_id(clone) == long_id and len(clone) == len(data) + len(long_id) + 1 - len(scene.scenario_id)
    with pytest.raises(RecordError, match="scenario_id should be 1 to 64"):
        scene_from_scenario_bytes(clone)
    ids = [scene_from_scenario_bytes(c).scenario_id for c in cloned_records([data], 5, 0, 3, ids_only=True)]
    assert len(set(ids)) == 3
