"""kraken/metrics/ground_truth.py: GroundTruth.validate and the factories that call it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kraken.metrics.ground_truth import (
    CURRENT_STEP,
    NUM_TRACK_STEPS,
    GroundTruth,
    current_speed,
    ground_truth_from_sample,
    ground_truth_from_scene,
    op_ground_truth,
)
from kraken.synth import generate_scene


@pytest.fixture(scope="module")
def scene():
    return generate_scene(11, "validation", 0, 2)


def test_from_scene_is_the_scene_in_the_op_layout(scene):
    gt = ground_truth_from_scene(scene)
    t = scene.tracks
    assert gt.trajectory.shape == (len(t.id), NUM_TRACK_STEPS, 7) and gt.valid.dtype == np.bool_
    a = int(scene.tracks_to_predict[0])
    assert gt.tracks_to_predict[0] == t.id[a]
    np.testing.assert_array_equal(gt.trajectory[a, gt.valid[a], 0], t.x[a, t.valid[a]])
    assert np.all(gt.trajectory[~gt.valid] == -1.0)
    speed = current_speed(gt, [t.id[a], 10**9])  # a known track and an unknown id
    assert speed[0] == pytest.approx(np.hypot(t.vx[a, CURRENT_STEP], t.vy[a, CURRENT_STEP])) and speed[1] == 0


def test_op_ground_truth_moves_to_the_scene_frame_and_keeps_invalid_at_minus_one(scene):
    gt = ground_truth_from_scene(scene)
    origin = np.array([gt.trajectory[0, CURRENT_STEP, 0], gt.trajectory[0, CURRENT_STEP, 1]])
    traj, valid = op_ground_truth(gt, origin)
    assert traj.dtype == np.float32 and np.array_equal(valid, gt.valid)
    assert np.allclose(traj[0, CURRENT_STEP, :2], 0.0) and np.all(traj[~valid] == -1.0)


def test_from_sample_matches_the_scene_where_the_shard_keeps_the_state(scene):
    from kraken.features import FeaturizeConfig, sample_from_scene

    sample = sample_from_scene(scene, FeaturizeConfig(), source="s", record=0, split="validation")
    exact, approx = ground_truth_from_scene(scene), ground_truth_from_sample(sample)
    assert not approx.exact and approx.valid[:, :CURRENT_STEP].sum() == 0  # no history in a shard
    rows = exact.rows(approx.object_id)
    both = approx.valid & exact.valid[rows]
    np.testing.assert_allclose(approx.trajectory[both][:, :2], exact.trajectory[rows][both][:, :2], atol=0.05)
    assert set(approx.tracks_to_predict.tolist()) == set(exact.tracks_to_predict.tolist())


@pytest.mark.parametrize(
    "change, field",
    [
        (lambda g: {"trajectory": g.trajectory[:, :80]}, "trajectory"),  # a testing scene's length, not padded
        (lambda g: {"valid": g.valid.astype(np.uint8)}, "valid"),
        (lambda g: {"object_type": g.object_type[:-1]}, "object_type"),
        (lambda g: {"object_id": g.object_id.astype(np.int32)}, "object_id"),
        (lambda g: {"tracks_to_predict": np.array([10**9], np.int64)}, "tracks_to_predict"),
        (lambda g: {"objects_of_interest": g.object_id[:2].astype(float)}, "objects_of_interest"),
    ],
)
def test_validate_names_the_scenario_and_the_field(scene, change, field):
    gt = ground_truth_from_scene(scene)
    gt.validate()
    bad = dataclasses.replace(gt, **change(gt))
    with pytest.raises(ValueError, match=f"scenario {gt.scenario_id}: {field} should be"):
        bad.validate()


def test_a_testing_scene_is_padded_to_the_op_length():
    scene = generate_scene(11, "testing", 0, 0)
    gt = ground_truth_from_scene(scene)
    assert gt.trajectory.shape[1] == NUM_TRACK_STEPS and not gt.valid[:, CURRENT_STEP + 1 :].any()
    assert isinstance(gt, GroundTruth)


def test_the_real_record_gives_valid_ground_truth(womd_fixture_path):
    from kraken.cli.scoring_files import load_ground_truth

    (gt,) = load_ground_truth(str(womd_fixture_path)).values()
    gt.validate()
    assert gt.scenario_id == "637f20cafde22ff8" and len(gt.object_id) == 83 and gt.exact
    assert gt.rows(gt.tracks_to_predict).tolist() == [72, 43, 42]
