"""Tests of scoring prediction files: ground truth from TFRecords, GMP and joint modes, `kraken eval`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kraken.cli import main
from kraken.cli.scoring_files import load_ground_truth
from kraken.format.predictions import read_predictions, write_predictions
from kraken.metrics import motion_metrics
from kraken.metrics.eval import apply_gmp, marginal_batches, metrics_summary, score_predictions
from kraken.metrics.gmp import GmpConfig
from kraken.metrics.ground_truth import ground_truth_from_scene
from kraken.metrics.joint import JointConfig
from kraken.metrics.synthetic import synthetic_predictions
from kraken.synth import generate_scene

SCENES = (0, 1, 2, 3, 4, 5)


@pytest.fixture(scope="module")
def scenes():
    return [generate_scene(0, "validation", 0, i) for i in SCENES]


@pytest.fixture(scope="module")
def files(scenes, tmp_path_factory):
    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.tfrecord import write_records

    root = tmp_path_factory.mktemp("eval")
    data = root / "validation.tfrecord-00000-of-00001"
    write_records(str(data), [scenario_bytes_from_scene(s) for s in scenes])
    pred = root / "pred.ktb"
    write_predictions(str(pred), synthetic_predictions(scenes, seed=3, agents="interest"))
    return str(pred), str(data)


def test_tfrecord_ground_truth_matches_scenes(scenes, files):
    gt = load_ground_truth(files[1])
    assert list(gt) == [s.scenario_id for s in scenes]
    direct = ground_truth_from_scene(scenes[0])
    np.testing.assert_allclose(gt[scenes[0].scenario_id].trajectory, direct.trajectory, atol=1e-3)
    assert gt[scenes[0].scenario_id].tracks_to_predict.tolist() == direct.tracks_to_predict.tolist()
    with pytest.raises(ValueError, match="not in --data"):
        load_ground_truth(files[1], ["nope"])


def test_batches_equal_one_op_call_and_restrict_to_tracks_to_predict(scenes, files):
    pred = read_predictions(files[0])
    gt = load_ground_truth(files[1])
    batches = list(marginal_batches(pred, gt, batch_scenarios=2))
    assert len(batches) == 3
    n_ttp = sum(len(s.tracks_to_predict) for s in scenes)
    assert sum(int(b.prediction_ground_truth_indices_mask.sum()) for b in batches) == n_ttp
    whole = next(marginal_batches(pred, gt, batch_scenarios=100))
    one = motion_metrics(**whole.arguments())
    pooled = score_predictions(pred, gt, batch_scenarios=2)
    for name in pooled.ALL_OUTPUTS:
        np.testing.assert_allclose(getattr(pooled, name), getattr(one, name), atol=1e-6)
    all_pred = synthetic_predictions(scenes, seed=3, agents="all")
    assert score_predictions(all_pred, gt).num_objects.sum() == pooled.num_objects.sum()  # tracks_to_predict only
    assert score_predictions(all_pred, gt, all_agents=True).num_objects.sum() > pooled.num_objects.sum()


def test_missing_tracks_to_predict_is_an_error(scenes, files):
    pred = read_predictions(files[0])
    gt = load_ground_truth(files[1])
    drop = int(gt[pred.scenario_ids[0]].tracks_to_predict[0])
    keep = ~((pred.scenario_index == 0) & (pred.object_id == drop))
    import dataclasses

    fewer = dataclasses.replace(
        pred,
        **{
            k: getattr(pred, k)[keep]
            for k in ("scenario_index", "object_id", "object_type", "trajectory", "probability", "sigma", "heading")
        },
    )
    with pytest.raises(ValueError, match="have no predictions"):
        score_predictions(fewer, gt)


def test_gmp_keeps_probability_mass_and_mode_count(scenes, files):
    pred = read_predictions(files[0])
    gt = load_ground_truth(files[1])
    traj, prob, alive = apply_gmp(pred, gt, GmpConfig())
    assert traj.shape == pred.trajectory.shape
    np.testing.assert_allclose(prob.sum(1), pred.probability.sum(1), atol=1e-5)
    assert (~alive).any() and alive.any(1).all()
    assert np.all(prob[~alive] == 0)


def test_joint_scoring_has_one_object_per_pair(scenes, files):
    pred = read_predictions(files[0])
    gt = load_ground_truth(files[1])
    m = score_predictions(pred, gt, joint=JointConfig())
    pairs = sum(len(s.objects_of_interest) == 2 for s in scenes)
    num_steps = 3
    assert m.num_objects.reshape(3, num_steps)[:, 0].sum() == pairs


def test_cli_eval_prints_and_writes_json(files, tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["eval", "--predictions", files[0], "--data", files[1], "--json", str(out), "--gmp", "default"]) == 0
    text = capsys.readouterr().out
    assert "AVERAGE" in text and "TYPE_VEHICLE_15 (8s)" in text
    data = json.loads(out.read_text())
    assert set(data) == {"cells", "by_type", "by_step", "average", "run"}
    assert data["run"]["mode"] == "marginal" and data["run"]["gmp"]["vehicle"]["threshold"] == 1.0
    assert 0 <= data["average"]["mean_average_precision"] <= 1
    assert main(["eval", "--predictions", files[0], "--data", files[1], "--joint"]) == 0
    assert main(["eval", "--predictions", files[0], "--data", str(tmp_path / "missing")]) == 2


def test_summary_averages_seen_cells_only(scenes, files):
    pred = read_predictions(files[0])
    gt = load_ground_truth(files[1])
    m = score_predictions(pred, gt)
    s = metrics_summary(m)
    seen = [v for v in s["cells"].values() if v["valid"]]
    assert s["average"]["min_ade"] == pytest.approx(np.mean([v["min_ade"] for v in seen]))


def test_tf_example_ground_truth_equals_the_scenarios(scenes, files, tmp_path):
    from kraken.synth.tf_example import tf_example_bytes_from_scene
    from kraken.womd.tfrecord import write_records

    data = tmp_path / "validation_tfexample.tfrecord-00000-of-00001"
    write_records(str(data), [tf_example_bytes_from_scene(s) for s in scenes])
    want = load_ground_truth(files[1])
    got = load_ground_truth(str(data))
    assert list(got) == list(want)
    for sid, truth in want.items():
        order = {int(i): k for k, i in enumerate(truth.object_id)}
        rows = np.array([order[int(i)] for i in got[sid].object_id])
        assert sorted(got[sid].tracks_to_predict.tolist()) == sorted(truth.tracks_to_predict.tolist())
        np.testing.assert_array_equal(got[sid].valid, truth.valid[rows])
        valid = truth.valid[rows]
        np.testing.assert_allclose(got[sid].trajectory[valid], truth.trajectory[rows][valid], atol=1e-2)
    # Scored the same (overlap aside: the tf.Example drops the context agents beyond its 128 slots).
    pred = read_predictions(files[0])
    a = metrics_summary(score_predictions(pred, want))["average"]
    b = metrics_summary(score_predictions(pred, got))["average"]
    for name in ("min_ade", "min_fde", "miss_rate", "mean_average_precision"):
        assert b[name] == pytest.approx(a[name], abs=1e-3), name


def test_shard_ground_truth_is_the_same_from_tar_zarr_and_the_manifest(scenes, tmp_path):
    # The readers of kraken.format: a tar shard, a Zarr store, and a pipeline output (its folder
    # or its manifest.json, listing the stores) give the same ground truth, the samples'.
    from kraken.features import FeaturizeConfig, sample_from_scene
    from kraken.format import encode_members
    from kraken.format.manifest import encode_json
    from kraken.format.tar import TarShardWriter
    from kraken.format.zarr_store import write_zarr_shard
    from kraken.metrics.ground_truth import ground_truth_from_sample
    from kraken.raster import RasterConfig

    config = FeaturizeConfig(raster=RasterConfig(size=64))
    samples = [sample_from_scene(s, config, split="validation") for s in scenes[:3]]
    (tmp_path / "shards").mkdir()
    with TarShardWriter(str(tmp_path / "shards" / "validation-000000.tar")) as tar:
        for s in samples:
            tar.write(s.scenario_id, encode_members(s))
    write_zarr_shard(str(tmp_path / "shards" / "validation-000000.zarr"), samples)
    files = [{"path": "validation-000000.tar"}, {"path": "validation-000000.zarr"}]
    manifest = {"kraken_manifest_version": 1, "shards": [{"name": "validation-000000", "scenes": 3, "files": files}]}
    (tmp_path / "manifest.json").write_text(encode_json(manifest))
    want = {s.scenario_id: ground_truth_from_sample(s) for s in samples}
    for data in ("shards/validation-000000.tar", "shards/validation-000000.zarr", ".", "manifest.json"):
        got = load_ground_truth(str(tmp_path / data))
        assert list(got) == list(want), data
        for sid, gt in got.items():
            assert not gt.exact and np.array_equal(gt.trajectory, want[sid].trajectory), (data, sid)
            assert np.array_equal(gt.tracks_to_predict, want[sid].tracks_to_predict), (data, sid)
    manifest["kraken_manifest_version"] = 2
    (tmp_path / "manifest.json").write_text(encode_json(manifest))
    with pytest.raises(ValueError, match="manifest.json: kraken_manifest_version should be 1, got 2"):
        load_ground_truth(str(tmp_path))


def test_bucket_report_explains_each_cells_map(scenes, files, tmp_path, capsys):
    # A cell's mAP is the mean of its buckets' APs; a bucket's hit share bounds its AP, and
    # reversing every agent's confidences keeps the hits and loses AP (a ranking problem).
    import dataclasses

    from kraken.metrics.eval import accumulate_predictions

    pred, gt = read_predictions(files[0]), load_ground_truth(files[1])
    acc = accumulate_predictions(pred, gt)
    rows, result = acc.bucket_report(), acc.result()
    assert rows
    maps = dict(zip(result.names, result.mean_average_precision))
    for cell in {(r["type"], r["measurement_step"]) for r in rows}:
        aps = [r["average_precision"] for r in rows if (r["type"], r["measurement_step"]) == cell]
        assert maps[f"{cell[0]}_{cell[1]}"] == pytest.approx(np.mean(aps), abs=1e-6)
    for r in rows:
        assert 0 <= r["hits"] <= r["trajectories"] and r["average_precision"] <= r["hit_share"] + 1e-6
        assert r["bucket"] in {
            "STATIONARY",
            "STRAIGHT",
            "STRAIGHT_LEFT",
            "STRAIGHT_RIGHT",
            "LEFT_U_TURN",
            "LEFT_TURN",
            "RIGHT_TURN",
        }
    reversed_scores = dataclasses.replace(pred, probability=pred.probability[..., ::-1].copy())
    worse = accumulate_predictions(reversed_scores, gt).bucket_report()
    assert sum(r["average_precision"] for r in worse) < sum(r["average_precision"] for r in rows)
    out = tmp_path / "m.json"
    assert main(["eval", "--predictions", files[0], "--data", files[1], "--buckets", "--json", str(out)]) == 0
    assert "hit share" in capsys.readouterr().out
    assert json.loads(out.read_text())["buckets"] == rows
