"""Prediction files: round trip, ordering, refusals."""

from __future__ import annotations

import numpy as np
import pytest

from kraken.errors import FormatError
from kraken.format.bundle import encode_bundle
from kraken.format.predictions import Predictions, read_predictions, write_predictions


def _predictions(p=5, s=2, k=6, t=80, seed=0):
    rng = np.random.default_rng(seed)
    prob = rng.random((p, k)).astype(np.float32)
    return Predictions(
        scenario_ids=tuple(f"{i:016x}" for i in range(s)),
        scenario_index=rng.integers(0, s, p).astype(np.int32),
        object_id=rng.permutation(1000)[:p].astype(np.int32),
        object_type=rng.integers(1, 4, p).astype(np.int8),
        origin=rng.normal(size=(s, 2)) * 5000,
        trajectory=rng.normal(size=(p, k, t, 2)).astype(np.float32) * 30,
        probability=(prob / prob.sum(1, keepdims=True)).astype(np.float32),
        sigma=rng.normal(size=(p, k, t, 3)).astype(np.float32),
        heading=rng.uniform(-3, 3, p).astype(np.float32),
        split="validation",
        model={"name": "kraken-small", "num_parameters": 123, "config_hash": "abc"},
    )


def test_round_trip_sorted_by_scenario_then_object(tmp_path):
    pred = _predictions()
    path = tmp_path / "p.ktb"
    write_predictions(str(path), pred)
    back = read_predictions(str(path))
    order = np.lexsort((pred.object_id, pred.scenario_index))
    assert back.scenario_ids == pred.scenario_ids and back.model == pred.model and back.split == "validation"
    for name in ("scenario_index", "object_id", "object_type", "trajectory", "probability", "sigma", "heading"):
        assert np.array_equal(getattr(back, name), getattr(pred, name)[order]), name
    assert np.array_equal(back.origin, pred.origin)
    glob = back.global_trajectory()
    assert glob.dtype == np.float64
    np.testing.assert_allclose(glob[0, 0, 0], back.trajectory[0, 0, 0] + back.origin[back.scenario_index[0]])


def test_bad_predictions_are_refused(tmp_path):
    pred = _predictions()
    bad = Predictions(**{**pred.__dict__, "probability": pred.probability * 2})
    with pytest.raises(FormatError, match="sum to"):
        write_predictions(str(tmp_path / "x.ktb"), bad)
    negative = pred.probability.copy()
    negative[1, 0] = -0.1
    with pytest.raises(FormatError, match="agent 1 should be >= 0"):
        write_predictions(str(tmp_path / "x.ktb"), Predictions(**{**pred.__dict__, "probability": negative}))
    other = tmp_path / "other.ktb"
    other.write_bytes(encode_bundle({"a": np.zeros(3)}, meta={"format": "something-else", "version": 1}))
    with pytest.raises(FormatError, match="not a kraken-predictions file"):
        read_predictions(str(other))


def test_scores_below_one_round_trip(tmp_path):
    # A hit-score model's confidences sum to P(some mode hits) < 1; the rest is "no mode hits".
    pred = _predictions()
    scores = Predictions(**{**pred.__dict__, "probability": pred.probability * 0.3})
    write_predictions(str(tmp_path / "s.ktb"), scores)
    back = read_predictions(str(tmp_path / "s.ktb"))
    order = np.lexsort((pred.object_id, pred.scenario_index))
    assert np.array_equal(back.probability, scores.probability[order])
