"""The training loop: reproducible curves, exact resume (mid-epoch and across epochs), logs."""

from __future__ import annotations

import io
import json

import pytest

pytestmark = pytest.mark.train


def _curve(summary):
    return [loss for _, loss in summary["train_losses"]]


@pytest.fixture(scope="module")
def reference(shards, tmp_path_factory):
    """One uninterrupted 7-step run (4 steps an epoch: it crosses an epoch end), validating every 2 steps."""
    from kraken.model import TINY
    from kraken.train import DataConfig, TrainConfig, train

    config = TrainConfig(
        model=TINY,
        data=DataConfig(
            train=shards["train"], validation=shards["validation"], batch_size=2, val_batch_size=4, shuffle_buffer=4
        ),
        seed=3,
        epochs=3,
        max_steps=7,
        validate_every=2,
        log_every=1,
        device="cpu",
        threads=1,
    )
    out = tmp_path_factory.mktemp("reference")
    return config, out, train(config, out, stream=io.StringIO())


def test_loss_curve_is_finite_and_logged(reference):
    _, out, summary = reference
    assert summary["step"] == 7 and len(_curve(summary)) == 7
    assert all(loss == loss and loss < 1e9 for loss in _curve(summary))
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    kinds = [r["kind"] for r in records]
    assert kinds[0] == "start" and kinds[-1] == "end" and kinds.count("train") == 7
    assert records[0]["num_parameters"] == summary["num_parameters"] > 0
    val = [r for r in records if r["kind"] == "val"]
    # Every 2 steps; the end of epoch 0 (step 4) coincides with one, so it is not validated twice.
    assert [r["step"] for r in val] == [2, 4, 6]
    assert all(r["agents"] > 0 and r["min_ade"] > 0 for r in val)
    assert {"loss", "lr", "samples_per_s"} <= set(records[1])
    assert (out / "checkpoint.pt").is_file() and (out / "best.pt").is_file()


def test_same_seed_same_curve(reference, tmp_path):
    from kraken.train import train

    config, _, summary = reference
    again = train(config, tmp_path, stream=io.StringIO())
    assert _curve(again) == _curve(summary)
    assert [r["loss"] for r in again["val"]] == [r["loss"] for r in summary["val"]]


@pytest.mark.parametrize("stop", [3, 4])  # mid-epoch (a data position), and right at the epoch's end
def test_stop_and_resume_continues_the_curve_exactly(reference, tmp_path, stop):
    from kraken.train import train

    config, _, summary = reference
    first = train(config, tmp_path, stop_at=stop, stream=io.StringIO())
    assert first["step"] == stop
    rest = train(config, tmp_path, resume=True, stream=io.StringIO())
    assert _curve(first) + _curve(rest) == _curve(summary)
    assert rest["step"] == 7
    # The log holds one continuous curve.
    steps = [
        json.loads(line)["step"]
        for line in (tmp_path / "metrics.jsonl").read_text().splitlines()
        if json.loads(line)["kind"] == "train"
    ]
    assert steps == list(range(1, 8))


def test_resume_refuses_another_config(reference, tmp_path):
    import dataclasses

    from kraken.train import OptimConfig, train

    config, _, _ = reference
    train(config, tmp_path, stop_at=1, stream=io.StringIO())
    other = dataclasses.replace(config, optim=OptimConfig(lr=0.5))
    with pytest.raises(ValueError, match="optim"):
        train(other, tmp_path, resume=True, stream=io.StringIO())
    with pytest.raises(FileNotFoundError):
        train(config, tmp_path / "empty", resume=True, stream=io.StringIO())


def test_raster_pool_and_size_check(make_config, tmp_path):
    from kraken.train import train

    # 64 px data pooled 2x: the model sees 32 px at twice the resolution, derived from the data.
    pooled = make_config(data={"raster_pool": 2, "validation": ""}, max_steps=2)
    assert train(pooled, tmp_path / "pooled", stream=io.StringIO())["step"] == 2
    odd = make_config(data={"raster_pool": 3, "validation": ""}, max_steps=1)
    with pytest.raises(ValueError, match="raster size 64 px should be divisible by data.raster_pool \\(3\\)"):
        train(odd, tmp_path / "odd", stream=io.StringIO())
    tiny = make_config(data={"raster_pool": 64, "validation": ""}, max_steps=1)
    with pytest.raises(ValueError, match="at least 2\\*\\*\\(levels - 1\\) = 2 px .* got 1 px"):
        train(tiny, tmp_path / "tiny", stream=io.StringIO())


def test_workers_resume(make_config, tmp_path):
    """Two DataLoader workers: stop at an even step, resume, same curve as without stopping."""
    from kraken.train import train

    config = make_config(data={"num_workers": 2, "validation": ""}, max_steps=6, checkpoint_every=2)
    whole = train(config, tmp_path / "whole", stream=io.StringIO())
    train(config, tmp_path / "cut", stop_at=2, stream=io.StringIO())
    rest = train(config, tmp_path / "cut", resume=True, stream=io.StringIO())
    assert _curve(whole)[2:] == _curve(rest)


@pytest.mark.slow
def test_kill_and_resume(make_config, tmp_path):
    """SIGKILL a `kraken train` process at a random moment (a checkpoint every step), resume it:
    the metrics log continues the uninterrupted run's curve exactly."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    from kraken.train import train
    from tests.kraken.train.conftest import write_toml

    config = make_config(max_steps=10, checkpoint_every=1, data={"validation": ""})
    whole = _curve(train(config, tmp_path / "whole", stream=io.StringIO()))
    root = Path(__file__).resolve().parents[3]
    toml = write_toml(config, tmp_path / "c.toml")
    cmd = [sys.executable, "-m", "kraken", "train", "--config", str(toml), "--out", str(tmp_path / "run")]
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
    log = tmp_path / "run" / "metrics.jsonl"
    proc = subprocess.Popen(cmd, cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if log.exists() and log.read_text().count('"train"') >= 4:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be killed: " + proc.stderr.read().decode()[-2000:]
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    resumed = subprocess.run(cmd + ["--resume"], cwd=root, env=env, capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["loss"] for r in records if r["kind"] == "train"] == whole
    assert any(r["kind"] == "start" and r["resume"] for r in records)


def test_plateau_threshold_is_absolute():
    # The paper's "does not improve by 1e-3", on a negative NLL: from -100, -99.95 is worse and
    # -100.0005 too small a gain; neither may reset the patience (a relative threshold took the
    # first as an improvement). -100.01 is one.
    import torch

    from kraken.train import OptimConfig
    from kraken.train.loop import plateau_scheduler

    def lr_after(losses):
        opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
        sched = plateau_scheduler(opt, OptimConfig(lr=1.0, plateau_patience=2, plateau_threshold=1e-3))
        for loss in losses:
            sched.step(loss)
        return opt.param_groups[0]["lr"]

    assert lr_after([-100.0, -99.95, -99.95, -99.95]) == pytest.approx(0.1)
    assert lr_after([-100.0, -100.0005, -100.0009, -100.0009]) == pytest.approx(0.1)
    assert lr_after([-100.0, -100.01, -100.02, -100.03]) == 1.0


def test_time_budget_stops_and_validates_the_last_weights(make_config, tmp_path):
    from kraken.train import train

    # A budget already spent after the first step: the run stops there, validates, keeps best.pt.
    config = make_config(max_minutes=1e-9, validate_every=5)
    summary = train(config, tmp_path / "budget", stream=io.StringIO())
    assert summary["step"] == 1 and summary["epoch"] == 0
    assert [r["step"] for r in summary["val"]] == [1]
    assert (tmp_path / "budget" / "best.pt").is_file()
