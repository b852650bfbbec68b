"""Small tar shards (64 px rasters, the TINY preset's size) and TINY training configs for kraken.train tests."""

from __future__ import annotations

from pathlib import Path

import pytest

TRAIN_SCENES = 8
VAL_SCENES = 4
SCENES_PER_SHARD = 2


def _write_shards(folder: Path, samples, split: str) -> str:
    """Tar shards of SCENES_PER_SHARD scenes; returns their brace pattern."""
    from tests.kraken.data.conftest import write_tar

    folder.mkdir(parents=True, exist_ok=True)
    n = 0
    for n, k in enumerate(range(0, len(samples), SCENES_PER_SHARD)):
        part = sorted(samples[k : k + SCENES_PER_SHARD], key=lambda s: s.scenario_id)
        write_tar(folder / f"{split}-{n:06d}.tar", part)
    return str(folder / f"{split}-{{000000..{n:06d}}}.tar")


@pytest.fixture(scope="session")
def shards(tmp_path_factory) -> dict[str, str]:
    """{"train": pattern, "validation": pattern}: synthetic scenes of different seeds."""
    from tests.kraken.data.conftest import make_samples

    root = tmp_path_factory.mktemp("train-shards")
    return {
        "train": _write_shards(root / "train", make_samples(TRAIN_SCENES, "training", seed=31), "training"),
        "validation": _write_shards(root / "val", make_samples(VAL_SCENES, "validation", seed=47), "validation"),
    }


@pytest.fixture
def make_config(shards):
    """A factory of TINY TrainConfigs over the test shards; keyword arguments override fields
    (data fields through data={...})."""
    from kraken.model import TINY
    from kraken.train import DataConfig, TrainConfig

    def make(data: dict | None = None, **fields):
        d = {
            "train": shards["train"],
            "validation": shards["validation"],
            "batch_size": 2,
            "val_batch_size": 4,
            "shuffle_buffer": 4,
            **(data or {}),
        }
        base = {
            "model": TINY,
            "data": DataConfig(**d),
            "seed": 3,
            "epochs": 3,
            "log_every": 1,
            "device": "cpu",
            "threads": 1,
        }
        return TrainConfig(**{**base, **fields})

    return make


def write_toml(config, path: Path) -> Path:
    """A TrainConfig over the TINY preset as a TOML file, as a user would give it to `kraken train`."""
    import json

    from kraken.model import TINY
    from kraken.train import config_to_dict

    if config.model != TINY:
        raise ValueError("write_toml writes the TINY preset only, got another model config")
    data = config_to_dict(config)
    lines = [f"{key} = {json.dumps(value)}" for key, value in data.items() if not isinstance(value, dict)]
    for table in ("data", "optim"):
        lines.append(f"[{table}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in data[table].items()]
    lines += ["[model]", 'preset = "tiny"']
    path.write_text("\n".join(lines) + "\n")
    return path
