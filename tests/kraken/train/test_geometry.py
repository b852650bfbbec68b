"""The raster geometry travels with the data: `kraken preprocess --config` (the real pipeline, in
.venv-etl) writes shards of the configured geometry, the Batch reports it, a model trained on
it records it, and training and prediction refuse data of another geometry."""

from __future__ import annotations

import io
import re
import subprocess
from pathlib import Path

import pytest

pytestmark = [pytest.mark.train, pytest.mark.slow]

REPO_ROOT = Path(__file__).resolve().parents[3]
ETL_PYTHON = REPO_ROOT / ".venv-etl" / "bin" / "python"


@pytest.fixture(scope="module")
def shards_200px(tmp_path_factory) -> Path:
    """Three synthetic scenes through `kraken preprocess --config configs/featurize/200px.toml`."""
    if not ETL_PYTHON.exists():
        pytest.skip(f"{ETL_PYTHON} is absent: the pipeline runs only in the ETL environment (`make setup`)")
    from kraken.synth.writer import write_files

    root = tmp_path_factory.mktemp("geometry")
    write_files(str(root / "in"), num_files=1, scenes_per_file=3, seed=4, workers=1)
    proc = subprocess.run(
        [
            str(ETL_PYTHON),
            "-m",
            "kraken",
            "preprocess",
            "--input",
            str(root / "in" / "*"),
            "--output",
            str(root / "out"),
            "--config",
            "configs/featurize/200px.toml",
            "--formats",
            "wds",
            "--scenes-per-shard",
            "2",
            "--direct_num_workers=1",
        ],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return root / "out"


def _batches(shards: str, batch_size: int = 4):
    from torch.utils.data import DataLoader

    from kraken.data import ShardStream, collate

    ds = ShardStream(shards, view="scene", shuffle_shards=False, shuffle_buffer=0, rank=0, world_size=1)
    return list(DataLoader(ds, batch_size=batch_size, collate_fn=collate))


def test_the_configured_geometry_reaches_the_batch(shards_200px):
    import json

    from kraken.features.config import load_featurize_config
    from kraken.format import RasterGeometry

    manifest = json.loads((shards_200px / "manifest.json").read_text())
    config = load_featurize_config(REPO_ROOT / "configs" / "featurize" / "200px.toml")
    assert manifest["config"]["raster"]["size"] == 200 and manifest["config_hash"] == config.config_hash()
    batches = _batches(str(shards_200px / "manifest.json"))
    assert sum(len(b) for b in batches) == 3
    for batch in batches:
        assert batch.geometry == RasterGeometry(200, 0.75, True)
        raster_map, raster_velocity = batch.rasters()
        assert raster_map.shape[1:] == (11, 200, 200) and raster_velocity.shape[1:] == (6, 200, 200)
        # Rotated to the SDC: each scene's raster angle is its SDC's heading at the current step.
        sdc = batch.is_sdc.nonzero()
        assert len(sdc) == len(batch)
        for i, j in sdc.tolist():
            assert abs(float(batch.raster_angle[i]) - float(batch.current[i, j, 2])) < 1e-5


def test_a_model_refuses_data_of_another_geometry(shards_200px, shards, tmp_path):
    import shutil

    from kraken.model import TINY
    from kraken.train import DataConfig, TrainConfig, load_checkpoint, train
    from kraken.train.predict import load_predictor, predict_batches

    # The training data at a path whose content is later swapped for other data.
    data = tmp_path / "data"
    data.mkdir()
    for n in range(2):
        shutil.copy(shards_200px / "shards" / f"training-{n:06d}.tar", data / f"training-{n:06d}.tar")
    pattern = str(data / "training-{000000..000001}.tar")
    config = TrainConfig(
        model=TINY,
        data=DataConfig(train=pattern, validation="", batch_size=2, raster_pool=2),
        max_steps=1,
        device="cpu",
        threads=1,
    )
    train(config, tmp_path / "run", stream=io.StringIO())
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert state["raster_geometry"] == {"raster_size": 200, "raster_resolution": 0.75, "raster_rotate_to_sdc": True}

    predictor = load_predictor(str(tmp_path / "run" / "checkpoint.pt"))
    predictions, _ = predict_batches(predictor, _batches(str(shards_200px / "manifest.json")))  # its geometry
    assert len(predictions.scenario_ids) == 3
    # The conftest shards: 64 px, global axes. The message names both geometries.
    with pytest.raises(
        ValueError,
        match=r"the data's raster is 64 px x 0.75 m/px \(48 m, global axes\), but the "
        r"model was trained on 200 px x 0.75 m/px \(150 m, rotated",
    ):
        predict_batches(predictor, _batches(shards["train"]))

    # A resume (same config) on data that became another geometry is refused, before a step.
    conftest_tars = sorted(Path(shards["train"].split("{")[0]).parent.glob("*.tar"))
    for n in range(2):
        shutil.copy(conftest_tars[n], data / f"training-{n:06d}.tar")
    longer = TrainConfig(**{**config.__dict__, "max_steps": 2})
    with pytest.raises(ValueError, match=f"{re.escape(pattern)}.*raster is 64 px.*trained on 200 px"):
        train(longer, tmp_path / "run", resume=True, stream=io.StringIO())
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt")["step"] == 1


def test_validation_data_of_another_geometry_is_refused(shards_200px, shards, tmp_path):
    from kraken.model import TINY
    from kraken.train import DataConfig, TrainConfig, train

    config = TrainConfig(
        model=TINY,
        data=DataConfig(train=str(shards_200px / "manifest.json"), validation=shards["validation"], batch_size=2),
        max_steps=1,
        validate_every=1,
        device="cpu",
        threads=1,
    )
    with pytest.raises(ValueError, match=f"{re.escape(shards['validation'])}.*raster is 64 px.*trained on 200 px"):
        train(config, tmp_path / "run", stream=io.StringIO())
