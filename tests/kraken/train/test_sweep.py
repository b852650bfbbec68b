"""kraken/train/sweep.py (`kraken sweep-sigma`'s pure parts): the per-type pick and the config it writes."""

from __future__ import annotations

import tomllib

import pytest

pytestmark = pytest.mark.train


@pytest.fixture(scope="module")
def sweep():
    from kraken.train import sweep

    return sweep


def test_each_type_takes_its_best_value(sweep):
    scores = {
        0.25: {"TYPE_VEHICLE": 0.2, "TYPE_PEDESTRIAN": 0.9},
        0.5: {"TYPE_VEHICLE": 0.3, "TYPE_PEDESTRIAN": 0.9, "TYPE_CYCLIST": 0.1},
        1.0: {"TYPE_VEHICLE": 0.25, "TYPE_PEDESTRIAN": 0.8, "TYPE_CYCLIST": 0.4},
    }
    # Pedestrians tie at 0.25 and 0.5: the smaller wins.
    assert sweep.pick(scores) == {"TYPE_VEHICLE": 0.5, "TYPE_PEDESTRIAN": 0.25, "TYPE_CYCLIST": 1.0}


@pytest.mark.parametrize("mode", ["waymo", "constant"])
def test_written_config_loads_with_the_tuned_values(sweep, repo_root, tmp_path, mode):
    from kraken.train import load_config

    base = (repo_root / "configs" / "cpu-small.toml").read_text()
    text = sweep.write_config(base, mode, (0.7, 0.3, 1.5), "tuned in a test")
    path = tmp_path / "tuned.toml"
    path.write_text(text)
    config = load_config(path)
    cov = config.model.loss.covariance
    assert cov.mode == mode
    assert getattr(cov, sweep.FIELD[mode]) == (0.7, 0.3, 1.5)
    # Everything else is the base config's.
    base_config = load_config(repo_root / "configs" / "cpu-small.toml")
    assert config.model.replace(loss=base_config.model.loss) == base_config.model
    assert config.data == base_config.data and config.optim == base_config.optim
    assert tomllib.loads(text)["model"]["loss"]["covariance"]["mode"] == mode
