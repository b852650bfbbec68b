"""Tests of GMP tuning and of GmpConfig as JSON."""

from __future__ import annotations

import json

import pytest

from kraken.cli import main
from kraken.cli.scoring_files import load_gmp_config
from kraken.format.predictions import write_predictions
from kraken.metrics.gmp import Criterion, Elimination, GmpConfig, GmpTypeConfig
from kraken.metrics.ground_truth import ground_truth_from_scene
from kraken.metrics.synthetic import synthetic_predictions
from kraken.metrics.tune import candidates, gmp_config_from_dict, gmp_config_to_dict, tune_gmp
from kraken.synth import generate_scene


@pytest.fixture(scope="module")
def validation():
    scenes = [generate_scene(0, "validation", 0, i) for i in range(10)]
    return synthetic_predictions(scenes, seed=5), {s.scenario_id: ground_truth_from_scene(s) for s in scenes}, scenes


def test_config_json_round_trip():
    config = GmpConfig(
        vehicle=GmpTypeConfig(Criterion.ALL_STEPS, 0.75, Elimination.WEIGHTED_AVERAGE),
        pedestrian=GmpTypeConfig(threshold=0.0),
    )
    data = json.loads(json.dumps(gmp_config_to_dict(config)))
    assert gmp_config_from_dict(data) == config
    assert data["vehicle"] == {"criterion": "all_steps", "threshold": 0.75, "elimination": "weighted_average"}
    with pytest.raises(ValueError, match="unknown keys"):
        gmp_config_from_dict({"truck": {}})
    with pytest.raises(ValueError):
        gmp_config_from_dict({"vehicle": {"criterion": "sideways"}})


def test_candidates_start_with_off():
    c = candidates((0.5, 1.0))
    assert c[0].threshold == 0 and len(c) == 1 + 2 * 2 * 3


def test_tuning_never_loses_to_raw_and_picks_per_type(validation):
    pred, gt, _ = validation
    config, report = tune_gmp(pred, gt, thresholds=(0.5, 1.0, 2.0))
    assert len(report["candidates"]) == 1 + 3 * 2 * 3
    assert report["candidates"][0]["setting"]["threshold"] == 0  # the first candidate is GMP off
    tuned = 0
    for name in ("vehicle", "pedestrian", "cyclist"):
        scores = [c["scores"][name] for c in report["candidates"]]
        if report["raw"][name] is None:
            continue
        # raw is the score without GMP; best is the highest score of any candidate, and the
        # setting chosen for the type is one that scored it.
        assert report["raw"][name] == scores[0]
        assert report["best"][name] == max(s for s in scores if s is not None)
        chosen = gmp_config_to_dict(config)[name]
        assert chosen in [c["setting"] for c, s in zip(report["candidates"], scores) if s == report["best"][name]]
        tuned += report["best"][name] > report["raw"][name]
    assert tuned >= 1  # on these noisy synthetic predictions some GMP setting helps some type


def test_cli_tune_gmp_writes_a_config_eval_reads(validation, tmp_path, capsys):
    pred, _, scenes = validation
    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.tfrecord import write_records

    data = tmp_path / "validation.tfrecord"
    write_records(str(data), [scenario_bytes_from_scene(s) for s in scenes])
    write_predictions(str(tmp_path / "p.ktb"), pred)
    out = tmp_path / "gmp.json"
    assert (
        main(
            [
                "tune-gmp",
                "--predictions",
                str(tmp_path / "p.ktb"),
                "--data",
                str(data),
                "--out",
                str(out),
                "--thresholds",
                "1",
                "--criteria",
                "final",
                "--eliminations",
                "keep_most_probable",
            ]
        )
        == 0
    )
    assert "vehicle" in capsys.readouterr().out
    config = load_gmp_config(str(out))
    assert isinstance(config, GmpConfig)
    assert "tuning" in json.loads(out.read_text())
    assert main(["eval", "--predictions", str(tmp_path / "p.ktb"), "--data", str(data), "--gmp", str(out)]) == 0
