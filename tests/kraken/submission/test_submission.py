"""Tests of challenge submissions: metadata, coverage checks, and (ETL) the official-proto round trip."""

from __future__ import annotations

import dataclasses
import tarfile

import numpy as np
import pytest

from kraken.cli import main
from kraken.format.predictions import write_predictions
from kraken.metrics.ground_truth import ground_truth_from_scene
from kraken.metrics.synthetic import synthetic_predictions
from kraken.submission import SubmissionMetadata, expected_objects, format_num_parameters, select_rows
from kraken.synth import generate_scene

PAIR_SCENES = (0, 1, 2, 4)  # synthetic validation scenes with an objects_of_interest pair
META = [
    "--account-name",
    "me@example.com",
    "--method-name",
    "kraken-test",
    "--authors",
    "A. B",
    "C. D",
    "--affiliation",
    "Lab",
]


@pytest.fixture(scope="module")
def scenes():
    return [generate_scene(0, "validation", 0, i) for i in PAIR_SCENES]


@pytest.fixture(scope="module")
def files(scenes, tmp_path_factory):
    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.tfrecord import write_records

    root = tmp_path_factory.mktemp("submit")
    data = root / "testing.tfrecord-00000-of-00001"
    write_records(str(data), [scenario_bytes_from_scene(s) for s in scenes])
    pred = synthetic_predictions(scenes, seed=2, agents="interest")
    pred = dataclasses.replace(pred, model={"name": "cv", "num_parameters": 23_456_789, "config_hash": "x"})
    path = root / "pred.ktb"
    write_predictions(str(path), pred)
    return str(path), str(data), pred


def test_num_parameters_strings():
    assert format_num_parameters(950) == "950"
    assert format_num_parameters(200_000) == "200K"
    assert format_num_parameters(23_456_789) == "23.5M"
    assert format_num_parameters(1_500_000_000) == "1.5B"


def test_metadata_requires_fields():
    with pytest.raises(ValueError, match="account_name, affiliation"):
        SubmissionMetadata("", "m", ("a",), " ", "1M")
    with pytest.raises(ValueError, match="authors"):
        SubmissionMetadata("e", "m", (), "x", "1M")


def test_coverage_is_refused_with_a_clear_message(scenes, files):
    _, _, pred = files
    gt = {s.scenario_id: ground_truth_from_scene(s) for s in scenes}
    motion = expected_objects(gt, "motion")
    with pytest.raises(ValueError, match=r"tracks_to_predict .*extra"):
        extra = {sid: ids[:-1] for sid, ids in motion.items()}
        select_rows(pred, extra, "motion")
    rows = select_rows(pred, {sid: ids[:-1] for sid, ids in motion.items()}, "motion", select=True)
    assert len(rows) == sum(len(v) - 1 for v in motion.values())
    with pytest.raises(ValueError, match="missing"):
        select_rows(pred, {sid: ids + (999999,) for sid, ids in motion.items()}, "motion")
    with pytest.raises(ValueError, match="have no predictions"):
        select_rows(pred, {**motion, "other": (1,)}, "motion")
    pair = expected_objects(gt, "interaction")
    assert all(len(v) == 2 for v in pair.values())
    with pytest.raises(ValueError, match="objects_of_interest pair"):
        select_rows(pred, pair, "interaction")  # the file also predicts the other tracks_to_predict
    assert len(select_rows(pred, pair, "interaction", select=True)) == 2 * len(pair)


def test_submit_refuses_partial_predictions_before_writing(files, tmp_path):
    path, data, pred = files
    keep = pred.scenario_index != 0
    fewer = dataclasses.replace(
        pred,
        **{
            k: getattr(pred, k)[keep]
            for k in ("scenario_index", "object_id", "object_type", "trajectory", "probability", "sigma", "heading")
        },
    )
    write_predictions(str(tmp_path / "fewer.ktb"), fewer)
    out = tmp_path / "s.tar.gz"
    assert (
        main(
            [
                "submit",
                "--predictions",
                str(tmp_path / "fewer.ktb"),
                "--data",
                data,
                "--kind",
                "motion",
                "--out",
                str(out),
                *META,
            ]
        )
        == 2
    )
    assert not out.exists()


@pytest.mark.etl
def test_motion_submission_round_trips_through_official_protos(files, tmp_path, capsys):
    from waymo_open_dataset.protos import motion_submission_pb2

    from kraken.submission import read_submission

    path, data, pred = files
    out = tmp_path / "motion.tar.gz"
    assert (
        main(
            [
                "submit",
                "--predictions",
                path,
                "--data",
                data,
                "--kind",
                "motion",
                "--out",
                str(out),
                "--gmp",
                "default",
                "--scenarios-per-shard",
                "3",
                *META,
            ]
        )
        == 0
    )
    assert "validated with the official protos" in capsys.readouterr().out
    with tarfile.open(out) as tar:
        names = tar.getnames()
    assert names == ["motion_submission.binproto-00000-of-00002", "motion_submission.binproto-00001-of-00002"]
    shards = read_submission(str(out))
    sub = shards[0]
    assert isinstance(sub, motion_submission_pb2.MotionChallengeSubmission)
    assert sub.submission_type == motion_submission_pb2.MotionChallengeSubmission.MOTION_PREDICTION
    assert sub.num_model_parameters == "23.5M" and list(sub.authors) == ["A. B", "C. D"]
    assert sub.HasField("uses_lidar_data") and not sub.uses_lidar_data
    sp = sub.scenario_predictions[0]
    s = pred.scenario_ids.index(sp.scenario_id)
    obj = sp.single_predictions.predictions[0]
    row = int(np.flatnonzero((pred.scenario_index == s) & (pred.object_id == obj.object_id))[0])
    assert 1 <= len(obj.trajectories) <= 6
    confs = [t.confidence for t in obj.trajectories]
    assert confs == sorted(confs, reverse=True)
    t = obj.trajectories[0].trajectory
    assert len(t.center_x) == len(t.center_y) == 16
    # Global frame, steps 15 .. 90: the file's 10 Hz points 4, 9, ..., 79 plus the origin.
    glob = pred.global_trajectory()[row]
    assert any(
        np.allclose(t.center_x, glob[k, 4::5, 0], atol=0.01) and np.allclose(t.center_y, glob[k, 4::5, 1], atol=0.01)
        for k in range(6)
    )
    assert sum(len(s.scenario_predictions) for s in shards) == len(PAIR_SCENES)


@pytest.mark.etl
def test_interaction_submission_round_trips(files, tmp_path):
    from kraken.submission import read_submission, validate_submission

    path, data, pred = files
    out = tmp_path / "joint.tar.gz"
    assert (
        main(
            [
                "submit",
                "--predictions",
                path,
                "--data",
                data,
                "--kind",
                "interaction",
                "--out",
                str(out),
                "--select",
                *META,
            ]
        )
        == 0
    )
    shards = read_submission(str(out))
    assert shards[0].submission_type == 2
    for sp in shards[0].scenario_predictions:
        modes = sp.joint_prediction.joint_trajectories
        assert 1 <= len(modes) <= 6
        assert all(len(m.trajectories) == 2 for m in modes)
        assert len({tuple(sorted(o.object_id for o in m.trajectories)) for m in modes}) == 1
    # A doctored shard fails validation.
    bad = shards[0]
    del bad.scenario_predictions[0].joint_prediction.joint_trajectories[0].trajectories[1]
    with pytest.raises(ValueError, match="not 2"):
        validate_submission(shards, "interaction")
    # Without --select the extra tracks_to_predict agents are refused.
    assert (
        main(
            [
                "submit",
                "--predictions",
                path,
                "--data",
                data,
                "--kind",
                "interaction",
                "--out",
                str(tmp_path / "x.tar.gz"),
                *META,
            ]
        )
        == 2
    )
