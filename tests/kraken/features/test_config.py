"""Featurizer config files: the shipped ones load and document every field; bad files are refused
with the file and the field named; the default file is the built-in default, hash and all."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from kraken.errors import UserError
from kraken.features import AgentConfig, ContentsConfig, FeaturizeConfig
from kraken.features.config import featurize_config_from_dict, load_featurize_config
from kraken.raster import RasterConfig
from kraken.scene import SignalState

FEATURIZE_DIR = Path(__file__).resolve().parents[3] / "configs" / "featurize"
SHIPPED = sorted(FEATURIZE_DIR.glob("*.toml"))


def test_default_file_is_the_builtin_default():
    config = load_featurize_config(FEATURIZE_DIR / "default.toml")
    assert config == FeaturizeConfig()
    assert config.config_hash() == FeaturizeConfig().config_hash()


def test_200px_file_gives_a_200px_rotated_raster():
    config = load_featurize_config(FEATURIZE_DIR / "200px.toml")
    assert (config.raster.size, config.raster.resolution, config.raster.rotate_to_sdc) == (200, 0.75, True)
    assert config.agents == AgentConfig()
    assert config.config_hash() != FeaturizeConfig().config_hash()


def test_default_file_sets_every_field_below_a_comment():
    text = (FEATURIZE_DIR / "default.toml").read_text()
    for table, cls in (("raster", RasterConfig), ("agents", AgentConfig), ("contents", ContentsConfig)):
        body = text.split(f"[{table}]", 1)[1].split("\n[", 1)[0]
        for field in dataclasses.fields(cls):
            assert re.search(rf"((?:^#.*\n)+)^{field.name} = ", body, re.M), f"[{table}] {field.name}"


def test_the_vectors_only_file_leaves_out_the_rasters_and_a_config_of_neither_is_refused(tmp_path):
    config = load_featurize_config(FEATURIZE_DIR / "vectors-only.toml")
    assert config.contents == ContentsConfig(rasters=False, vectors=True) and config.contents.names == ["vectors"]
    path = tmp_path / "none.toml"
    path.write_text("[contents]\nrasters = false\nvectors = false\n")
    with pytest.raises(UserError, match="rasters and vectors are both false"):
        load_featurize_config(path)


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_files_load(path):
    assert isinstance(load_featurize_config(path), FeaturizeConfig)


def test_fields_left_out_keep_their_defaults_and_an_empty_file_is_the_default(tmp_path):
    path = tmp_path / "f.toml"
    path.write_text("")
    assert load_featurize_config(path) == FeaturizeConfig()
    path.write_text("[agents]\nhistory_steps = 5\nmax_gap = 0\n[raster]\nresolution = 1\n")
    config = load_featurize_config(path)
    assert config.agents == AgentConfig(history_steps=5, max_gap=0)
    # An integer resolution is the same config (and hash) as the float.
    assert config.raster == RasterConfig(resolution=1.0) and isinstance(config.raster.resolution, float)
    assert (
        config.config_hash()
        == FeaturizeConfig(RasterConfig(resolution=1.0), AgentConfig(history_steps=5, max_gap=0)).config_hash()
    )


def test_states_by_name_or_code():
    config = featurize_config_from_dict({"raster": {"unavailable_states": ["FLASHING_STOP", 4]}})
    assert config.raster.unavailable_states == (SignalState.FLASHING_STOP, SignalState.STOP)


@pytest.mark.parametrize(
    "text, message",
    [
        ("[rastr]\nsize = 200\n", r"unknown table\(s\) \['rastr'\]"),
        ("size = 200\n", r"unknown table\(s\) \['size'\]"),
        ("raster = 3\n", r"raster should be a table"),
        ("[raster]\nsise = 200\n", r"unknown field\(s\) raster.sise; known: raster.size, raster.resolution"),
        ("[agents]\nhistory = 3\n", r"unknown field\(s\) agents.history;"),
        ('[raster]\nsize = "200"\n', r"raster.size should be an integer, got '200'"),
        ("[raster]\nsize = 200.0\n", r"raster.size should be an integer, got 200.0"),
        ("[raster]\nsize = true\n", r"raster.size should be an integer, got True"),
        ('[raster]\nresolution = "0.5"\n', r"raster.resolution should be a number, got '0.5'"),
        ("[raster]\nresolution = nan\n", r"raster.resolution should be a number, got nan"),
        ("[raster]\nrotate_to_sdc = 1\n", r"raster.rotate_to_sdc should be true or false, got 1"),
        ('[raster]\nunavailable_states = "STOP"\n', r"raster.unavailable_states should be a list"),
        (
            '[raster]\nunavailable_states = ["RED"]\n',
            r"raster.unavailable_states should hold SignalState names .* got 'RED'",
        ),
        ("[raster]\nunavailable_states = [42]\n", r"raster.unavailable_states should hold SignalState names .* got 42"),
        ("[agents]\nmax_gap = 2.5\n", r"agents.max_gap should be an integer, got 2.5"),
        # Values of the right type that the config's own checks refuse.
        ("[raster]\nsize = 0\n", r"\[raster\] size should be an int in 1..8192, got 0"),
        ("[raster]\nresolution = -1\n", r"\[raster\] resolution should be a finite number > 0"),
        ("[agents]\nhistory_steps = 0\n", r"\[agents\] history_steps should be >= 1, got 0"),
        ("[raster\nsize = 1\n", r"not valid TOML"),
    ],
)
def test_bad_files_name_the_file_and_the_field(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=re.escape(str(path)) + ": .*" + message):
        load_featurize_config(path)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.toml"):
        load_featurize_config(tmp_path / "nope.toml")
