"""TrainConfig: checks, TOML loading, every field documented in the shipped configs."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

pytestmark = pytest.mark.train

CONFIGS = sorted((Path(__file__).resolve().parents[3] / "configs").glob("*.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_configs_load_and_document_every_field(path):
    from kraken.train import DataConfig, OptimConfig, TrainConfig, load_config

    config = load_config(path)
    assert isinstance(config, TrainConfig)
    text = path.read_text()
    for cls, table in ((TrainConfig, None), (DataConfig, "data"), (OptimConfig, "optim")):
        for field in dataclasses.fields(cls):
            if field.name in ("model", "data", "optim"):
                continue
            # Each field is set explicitly, right after a comment line saying what it is.
            match = re.search(rf"((?:^#.*\n)+)(?:^\w+ = .*\n)*^{field.name} = ", text, re.M)
            assert match, f"{path.name}: {table or 'top level'} field {field.name} is not set below a comment"


def test_overrides_and_unknown_fields(tmp_path):
    from kraken.train import load_config

    path = tmp_path / "c.toml"
    path.write_text('max_steps = 3\n[data]\ntrain = "x.tar"\n[model]\npreset = "tiny"\n[model.loss]\npower = 1.2\n')
    config = load_config(path, {"data": {"batch_size": 5}, "epochs": 2})
    assert (config.max_steps, config.epochs, config.data.batch_size, config.data.train) == (3, 2, 5, "x.tar")
    assert config.model.unet_channels == (8, 16) and config.model.loss.power == 1.2
    path.write_text('[data]\ntrain = "x.tar"\nbatchsize = 3\n')
    with pytest.raises(ValueError, match="data: unknown field.*batchsize"):
        load_config(path)
    with pytest.raises(FileNotFoundError, match="nope.toml"):
        load_config(tmp_path / "nope.toml")


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"data": {"view": "map"}}, "data.view should be one of"),
        ({"data": {"batch_size": 0}}, "data.batch_size should be an int >= 1, got 0"),
        ({"data": {"num_workers": 2}, "validate_every": 3}, "validate_every should be a multiple of data.num_workers"),
        ({"optim": {"plateau_factor": 1.5}}, "optim.plateau_factor should be in"),
        ({"device": "tpu"}, "device should be one of"),
        ({"epochs": 0}, "epochs should be an int >= 1"),
    ],
)
def test_checks_name_the_field(changes, message):
    from kraken.train import config_from_dict

    data = {"data": {"train": "x.tar"}, "model": {"preset": "tiny"}}
    for key, value in changes.items():
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    with pytest.raises(ValueError, match=message):
        config_from_dict(data)


def test_dict_round_trip_and_hash():
    from kraken.model import SMALL, TINY
    from kraken.train import config_from_dict, config_to_dict, model_config_hash
    from kraken.train.config import DataConfig, TrainConfig

    config = TrainConfig(model=TINY, data=DataConfig(train="x.tar"))
    assert config_from_dict(config_to_dict(config)) == config
    assert model_config_hash(TINY) == model_config_hash(config_from_dict(config_to_dict(config)).model)
    assert model_config_hash(TINY) != model_config_hash(SMALL)


def test_the_paper_config_is_the_papers_model_and_schedule(repo_root):
    from kraken.model import PAPER
    from kraken.train import load_config

    config = load_config(repo_root / "configs" / "paper.toml")
    assert config.model == PAPER
    # Adam; x0.1 when the validation loss has not improved by 1e-3 (absolute) in 10 validations.
    o = config.optim
    assert (o.plateau_factor, o.plateau_threshold, o.plateau_patience, o.weight_decay, o.grad_clip) == (
        0.1,
        1e-3,
        10,
        0,
        0,
    )
