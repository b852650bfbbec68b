"""Prediction files from a checkpoint and from the constant-velocity baseline; the CLI."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

pytestmark = pytest.mark.train


@pytest.fixture(scope="module")
def checkpoint(shards, tmp_path_factory):
    from kraken.model import TINY
    from kraken.train import DataConfig, TrainConfig, train

    config = TrainConfig(
        model=TINY,
        data=DataConfig(train=shards["train"], validation="", batch_size=2),
        max_steps=1,
        device="cpu",
        threads=1,
    )
    out = tmp_path_factory.mktemp("predict-run")
    train(config, out, stream=io.StringIO())
    return out / "checkpoint.pt"


def _expected_agents(pattern):
    from torch.utils.data import DataLoader

    from kraken.data import ShardStream, collate

    ds = ShardStream(pattern, view="scene", shuffle_shards=False, shuffle_buffer=0, rank=0, world_size=1)
    out = {}
    for batch in DataLoader(ds, batch_size=4, collate_fn=collate):
        for i, sid in enumerate(batch.scenario_id):
            out[sid] = sorted(batch.id[i][batch.is_predict[i]].tolist())
    return out


@pytest.mark.parametrize("which", ["checkpoint", "baseline"])
def test_cli_writes_a_valid_file(which, checkpoint, shards, tmp_path, capsys):
    from kraken.cli import main
    from kraken.format.predictions import read_predictions
    from kraken.model import TINY
    from kraken.train import model_config_hash

    out = tmp_path / "val.ktb"
    source = ["--checkpoint", str(checkpoint)] if which == "checkpoint" else ["--baseline", "constant-velocity"]
    assert main(["predict", *source, "--data", shards["validation"], "--out", str(out), "--batch-size", "3"]) == 0
    assert "min_ade" in capsys.readouterr().out
    p = read_predictions(str(out))  # validates layout, dtypes and probabilities
    expected = _expected_agents(shards["validation"])
    assert sorted(p.scenario_ids) == sorted(expected)
    for s, sid in enumerate(p.scenario_ids):
        assert sorted(p.object_id[p.scenario_index == s].tolist()) == expected[sid]
    assert p.trajectory.shape == (p.num_agents, 6, 80, 2) and p.sigma.shape == (p.num_agents, 6, 80, 3)
    assert np.all(np.isfinite(p.sigma))
    if which == "checkpoint":
        assert p.model["name"] == "kraken" and p.model["num_parameters"] > 0
        assert p.model["config_hash"] == model_config_hash(TINY)
    else:
        assert p.model == {"name": "constant-velocity", "num_parameters": 0, "config_hash": ""}


def test_baseline_is_constant_velocity_in_the_scene_frame(shards):
    from kraken.train import constant_velocity_predictor, predict_shards

    predictions, summary = predict_shards(constant_velocity_predictor(), shards["validation"], batch_size=4)
    # Mode 0 (speed factor 1): current position + velocity * t, in the scene frame.
    from torch.utils.data import DataLoader

    from kraken.data import ShardStream, collate

    ds = ShardStream(shards["validation"], view="scene", shuffle_shards=False, shuffle_buffer=0, rank=0, world_size=1)
    batch = next(iter(DataLoader(ds, batch_size=1, collate_fn=collate)))
    s = predictions.scenario_ids.index(batch.scenario_id[0])
    j = int(np.nonzero(batch.is_predict[0].numpy())[0][0])
    row = np.nonzero((predictions.scenario_index == s) & (predictions.object_id == int(batch.id[0, j])))[0][0]
    x, y, _, vx, vy = batch.current[0, j, :5].tolist()
    t = 8.0
    np.testing.assert_allclose(predictions.trajectory[row, 0, 79], [x + vx * t, y + vy * t], atol=1e-3)
    np.testing.assert_allclose(predictions.origin[s], batch.origin[0].numpy())
    assert summary["scored_agents"] > 0 and math.isfinite(summary["min_ade"])


def test_displacement_headings():
    import torch

    from kraken.train import displacement_headings

    xy = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 1.0]])  # still, east, north, still
    np.testing.assert_allclose(displacement_headings(xy).numpy(), [0.0, 0.0, math.pi / 2, math.pi / 2], atol=1e-6)


def test_cli_refuses_bad_input(tmp_path, capsys):
    from kraken.cli import main

    assert (
        main(
            ["predict", "--checkpoint", str(tmp_path / "none.pt"), "--data", "x.tar", "--out", str(tmp_path / "o.ktb")]
        )
        == 2
    )
    assert "none.pt" in capsys.readouterr().err
