"""Checkpoints: atomic writes, weights_only loading, RNG state round trip."""

from __future__ import annotations

import random

import numpy as np
import pytest

pytestmark = pytest.mark.train


def test_round_trip_weights_only(tmp_path):
    import torch

    from kraken.train import CHECKPOINT_VERSION, load_checkpoint, save_checkpoint

    state = {"version": CHECKPOINT_VERSION, "step": 3, "w": torch.arange(4.0), "nested": {"a": [1, 2.5, "x", None]}}
    save_checkpoint(tmp_path / "c.pt", state)
    back = load_checkpoint(tmp_path / "c.pt")
    assert back["step"] == 3 and back["nested"] == state["nested"] and torch.equal(back["w"], state["w"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]


def test_failed_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    import torch

    from kraken.train import CHECKPOINT_VERSION, load_checkpoint, save_checkpoint

    path = tmp_path / "c.pt"
    save_checkpoint(path, {"version": CHECKPOINT_VERSION, "step": 1})

    def dies_half_way(obj, f, *args, **kwargs):
        f.write(b"PK\x03\x04 half a checkpoint")
        raise KeyboardInterrupt("killed while writing")

    monkeypatch.setattr(torch, "save", dies_half_way)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"version": CHECKPOINT_VERSION, "step": 2})
    monkeypatch.undo()
    assert load_checkpoint(path)["step"] == 1  # the old one, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]  # no temporary left behind


def test_rejects_other_files(tmp_path):
    import torch

    from kraken.train import load_checkpoint

    # 1: a checkpoint from before the raster geometry was recorded; 99: from the future.
    for version in (1, 99):
        torch.save({"version": version}, tmp_path / "other.pt")
        with pytest.raises(ValueError, match=f"version 2, got version {version}"):
            load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")


def test_rng_state_round_trip(tmp_path):
    import torch

    from kraken.train import CHECKPOINT_VERSION, load_checkpoint, rng_state, save_checkpoint, set_rng_state

    random.seed(1), np.random.seed(2), torch.manual_seed(3)
    save_checkpoint(tmp_path / "r.pt", {"version": CHECKPOINT_VERSION, "rng": rng_state()})
    first = (random.random(), np.random.rand(3).tolist(), torch.rand(3).tolist())
    set_rng_state(load_checkpoint(tmp_path / "r.pt")["rng"])
    assert (random.random(), np.random.rand(3).tolist(), torch.rand(3).tolist()) == first
