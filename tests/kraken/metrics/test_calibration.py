"""Tests of the mode-ranking diagnostics on synthetic scenes with hand-made predictions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kraken.metrics.calibration import mode_calibration, roc_auc
from kraken.metrics.ground_truth import ground_truth_from_scene
from kraken.metrics.synthetic import synthetic_predictions
from kraken.synth import generate_scene


@pytest.fixture(scope="module")
def scenes():
    return [generate_scene(0, "validation", 0, i) for i in range(4)]


@pytest.fixture(scope="module")
def truth(scenes):
    return {s.scenario_id: ground_truth_from_scene(s) for s in scenes}


def _with_mode(preds, truth, mode_of_agent, top: int):
    """The prediction file with mode 0 replaced by mode_of_agent(gt track, origin) and `top` most probable."""
    traj = preds.trajectory.copy()
    for p in range(preds.num_agents):
        sid = preds.scenario_ids[preds.scenario_index[p]]
        gt = truth[sid]
        row = gt.rows([preds.object_id[p]])[0]
        traj[p, 0] = mode_of_agent(gt.trajectory[row], preds.origin[preds.scenario_index[p]])
    prob = np.full(preds.probability.shape, 0.5 / (preds.probability.shape[1] - 1), np.float32)
    prob[:, top] = 0.5
    return dataclasses.replace(preds, trajectory=traj, probability=prob)


def _truth_mode(track, origin):
    return track[11:, :2] - origin


def _cv_mode(track, origin):
    t = (np.arange(80) + 1)[:, None] / 10
    return track[10, :2] - origin + track[10, 5:7] * t


def test_the_true_mode_on_top_hits_and_is_the_best(scenes, truth):
    preds = _with_mode(synthetic_predictions(scenes, seed=1), truth, _truth_mode, top=0)
    cells = mode_calibration(preds, truth)["cells"]
    assert cells
    for cell in cells.values():
        assert cell["top_hit"] == 1.0 and cell["any_hit"] == 1.0 and cell["best_is_top"] == 1.0
        assert cell["top_prob"] == pytest.approx(0.5)
    # The same mode ranked last: the top mode is a noisy one, the best mode is not on top.
    low = mode_calibration(_with_mode(synthetic_predictions(scenes, seed=1), truth, _truth_mode, top=3), truth)
    assert all(c["best_is_top"] < 1.0 for c in low["cells"].values())
    assert sum(c["top_hit"] for c in low["cells"].values()) < len(low["cells"])


def test_cv_hit_is_the_hit_rate_of_a_constant_velocity_top_mode(scenes, truth):
    preds = _with_mode(synthetic_predictions(scenes, seed=2), truth, _cv_mode, top=0)
    for cell in mode_calibration(preds, truth)["cells"].values():
        assert cell["top_hit"] == pytest.approx(cell["cv_hit"])


def test_identical_modes_count_as_duplicates(scenes, truth):
    preds = synthetic_predictions(scenes, seed=3)
    same = dataclasses.replace(preds, trajectory=np.repeat(preds.trajectory[:, :1], 6, axis=1))
    cells = mode_calibration(same, truth)["cells"]
    assert all(c["duplicates"] == 5 for c in cells.values())
    assert all(c["duplicates"] < 5 for c in mode_calibration(preds, truth)["cells"].values())


def test_roc_auc():
    assert roc_auc([0.9, 0.8, 0.2, 0.1], [True, True, False, False]) == 1.0
    assert roc_auc([0.1, 0.2, 0.8, 0.9], [True, True, False, False]) == 0.0
    assert roc_auc([0.5, 0.5, 0.5], [True, False, True]) == 0.5
    assert np.isnan(roc_auc([0.5, 0.4], [True, True]))
