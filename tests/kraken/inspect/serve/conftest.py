"""A real pipeline output (synthetic records and the real WOMD scenario), two prediction files
for it, and a running `kraken inspect serve` app, shared by the HTTP and browser tests."""

from __future__ import annotations

import subprocess
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import WOMD_FIXTURE

REPO_ROOT = Path(__file__).resolve().parents[4]
ETL_PYTHON = REPO_ROOT / ".venv-etl" / "bin" / "python"


def scene_ids(output: Path) -> list[str]:
    import json

    return [k for p in sorted((output / "shards").glob("*.summary.json")) for k in json.loads(p.read_text())["keys"]]


def _etl(*args):
    done = subprocess.run(
        [str(ETL_PYTHON), *map(str, args)], cwd=REPO_ROOT, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]


def write_prediction_file(path: Path, output: Path, name: str, exact: bool) -> None:
    """Six modes for every tracks_to_predict agent of every scene. `exact`: mode 0 is the
    ground-truth future (probability 0.5), so its minADE is ~0; otherwise constant velocity
    at six speeds (a baseline that misses turns)."""
    from kraken.format.predictions import Predictions, write_predictions
    from kraken.inspect.output import Output

    out = Output(str(output))
    sids, rows = [], []
    for _, key, _ in out.iter_members():
        sample, _, _ = out.sample(key)
        sids.append(key)
        for i in np.flatnonzero(sample.is_predict):
            x, y, h, vx, vy = (float(v) for v in sample.current[i, :5])
            steps = np.arange(1, 81) * 0.1
            traj = np.zeros((6, 80, 2), np.float32)
            for m in range(6):
                scale = 0.5 + 0.2 * m
                traj[m, :, 0] = x + vx * scale * steps
                traj[m, :, 1] = y + vy * scale * steps
            prob = np.full(6, 1 / 6, np.float32)
            if exact:
                fut, ok = sample.future[i, :, :2], sample.future_valid[i]
                traj[0] = np.where(ok[:, None], fut, traj[0])
                prob = np.array([0.5, 0.1, 0.1, 0.1, 0.1, 0.1], np.float32)
            rows.append(
                (
                    len(sids) - 1,
                    int(sample.id[i]),
                    int(sample.type[i]),
                    traj,
                    prob,
                    h,
                    np.asarray(sample.meta["origin"], np.float64),
                )
            )
    origin = np.zeros((len(sids), 2))
    for r in rows:
        origin[r[0]] = r[6]
    p = len(rows)
    write_predictions(
        str(path),
        Predictions(
            scenario_ids=tuple(sids),
            scenario_index=np.array([r[0] for r in rows], np.int32),
            object_id=np.array([r[1] for r in rows], np.int32),
            object_type=np.array([r[2] for r in rows], np.int8),
            origin=origin,
            trajectory=np.stack([r[3] for r in rows]).astype(np.float32),
            probability=np.stack([r[4] for r in rows]).astype(np.float32),
            sigma=np.ones((p, 6, 80, 3), np.float32),
            heading=np.array([r[5] for r in rows], np.float32),
            split="training",
            model={"name": name, "num_parameters": 0, "config_hash": "test"},
        ),
    )


@pytest.fixture(scope="session")
def served_output(tmp_path_factory):
    """(output folder, raw glob list, [model.ktb, baseline.ktb]): 9 synthetic scenes (seed 3),
    and the real WOMD scenario where it is found (tests/conftest.py), 4 scenes a shard, written by the real
    pipeline in .venv-etl."""
    if not ETL_PYTHON.exists():
        pytest.fail(f"{ETL_PYTHON} is absent: pipeline outputs are built by the ETL environment (`make setup`)")
    root = tmp_path_factory.mktemp("serve")
    _etl("-m", "kraken", "synth", "--out", root / "in", "--files", "1", "--scenes-per-file", "9", "--seed", "3")
    output = root / "out"
    inputs = [str(root / "in" / "*")] + ([str(WOMD_FIXTURE)] if WOMD_FIXTURE.is_file() else [])
    _etl(
        "-m",
        "pipelines.preprocess",
        *(a for i in inputs for a in ("--input", i)),
        "--output",
        output,
        "--runner=FnApiRunner",
        "--scenes-per-shard",
        "4",
    )
    model, baseline = root / "model.ktb", root / "baseline.ktb"
    write_prediction_file(model, output, "oracle-model", exact=True)
    write_prediction_file(baseline, output, "cv-baseline", exact=False)
    return output, inputs, [str(model), str(baseline)]


class Running:
    """A served App on a free loopback port; get() returns (status, headers, body bytes)."""

    def __init__(self, app):
        from kraken.inspect.serve import make_server

        self.app = app
        self.server = make_server(app, "127.0.0.1", 0, quiet=True)
        self.base = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def get(self, path: str, method: str = "GET"):
        request = urllib.request.Request(self.base + path, method=method)
        try:
            with urllib.request.urlopen(request, timeout=30) as r:
                return r.status, dict(r.headers), r.read()
        except urllib.error.HTTPError as err:
            return err.code, dict(err.headers), err.read()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def run_app():
    """Starts Apps on loopback ports; all are stopped after the test."""
    started = []

    def start(*args, **kwargs):
        from kraken.inspect.serve import App

        running = Running(App(*map(str, args), **kwargs))
        started.append(running)
        return running

    yield start
    for running in started:
        running.close()
