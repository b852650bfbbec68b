"""DDP: `kraken train` under torchrun with 2 gloo processes on CPU; the ranks stay in agreement."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.train, pytest.mark.slow]

REPO_ROOT = Path(__file__).resolve().parents[3]


def test_torchrun_two_gloo_ranks(shards, make_config, tmp_path):
    from kraken.train import load_checkpoint, train
    from tests.kraken.train.conftest import write_toml

    config = make_config(max_steps=4, validate_every=2, epochs=2)
    write_toml(config, tmp_path / "ddp.toml")

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO_ROOT)}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "kraken",
        "train",
        "--config",
        str(tmp_path / "ddp.toml"),
        "--out",
        str(tmp_path / "out"),
    ]
    proc = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "world size 2" in proc.stdout

    records = [json.loads(line) for line in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()]
    assert records[0]["world_size"] == 2
    train_records = [r for r in records if r["kind"] == "train"]
    assert [r["step"] for r in train_records] == [1, 2, 3, 4]
    assert all(r["samples"] == 2 * config.data.batch_size for r in train_records)  # both ranks' batches
    # Every checkpoint compared the ranks' parameter fingerprints (a mismatch stops the run).
    state = load_checkpoint(tmp_path / "out" / "checkpoint.pt")
    assert state["step"] == 4 and isinstance(state["param_fingerprint"], float)
    assert sorted({k.split("/")[0] for k in state["data"]["consumed"]}) == ["0", "1"]  # both ranks' streams
    # The ranks end with os._exit (kraken/cli/train.py): the event files are complete all the same.
    from tests.kraken.train.test_log import _scalars

    assert [step for step, _ in _scalars(tmp_path / "out" / "tensorboard")["train/loss"]] == [1, 2, 3, 4]

    # Validation adds up the ranks' shares: the same agents as one process sees.
    val = [r for r in records if r["kind"] == "val"]
    single = train(make_config(max_steps=1, validate_every=1), tmp_path / "single", stream=io.StringIO())
    assert val and all(r["agents"] == single["val"][0]["agents"] for r in val)
