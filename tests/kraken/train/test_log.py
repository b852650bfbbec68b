"""Training curves a person can look at: TensorBoard event files beside metrics.jsonl, and `kraken plot`."""

from __future__ import annotations

import io

import pytest

pytestmark = pytest.mark.train


def _scalars(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_tensorboard_events_match_the_jsonl_and_survive_a_resume(make_config, tmp_path):
    import json

    from kraken.train import train

    config = make_config(max_steps=4, validate_every=2)
    out = tmp_path / "run"
    train(config, out, stop_at=2, stream=io.StringIO())
    train(config, out, resume=True, stream=io.StringIO())
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    scalars = _scalars(out / "tensorboard")
    train_loss = [(r["step"], r["loss"]) for r in records if r["kind"] == "train"]
    assert [s for s, _ in scalars["train/loss"]] == [s for s, _ in train_loss] == [1, 2, 3, 4]
    assert [v for _, v in scalars["train/loss"]] == pytest.approx([v for _, v in train_loss], rel=1e-6)
    val = [(r["step"], r["min_ade"]) for r in records if r["kind"] == "val"]
    assert [s for s, _ in scalars["val/min_ade"]] == [s for s, _ in val] == [2, 4]


def test_kraken_plot_writes_a_png(make_config, tmp_path, capsys):
    from kraken.cli import main
    from kraken.train import train

    out = tmp_path / "run"
    train(make_config(max_steps=2, validate_every=1), out, stream=io.StringIO())
    assert main(["plot", str(out), "--title", "tiny"]) == 0
    png = out / "curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["plot", str(tmp_path / "nothing")]) == 2
    assert "metrics.jsonl" in capsys.readouterr().err
