"""sample_from_scene: unusable scenes are refused with the reason; the config hash is stable."""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from kraken.errors import RecordError
from kraken.features import FeaturizeConfig, sample_from_scene
from kraken.raster import RasterConfig
from kraken.scene import ROADGRAPH_LINKS
from tests.helpers import make_scene, replace


def test_empty_map_is_refused():
    scene = make_scene()
    rg = scene.roadgraph
    keep = np.zeros(rg.num_features, bool)
    empty = type(rg)(
        id=rg.id[keep],
        kind=rg.kind[keep],
        type=rg.type[keep],
        points=type(rg.points)(np.zeros(1, np.int64), rg.points.values[:0]),
        speed_limit_mph=rg.speed_limit_mph[keep],
        interpolating=rg.interpolating[keep],
        **{n: type(rg.points)(np.zeros(1, np.int64), getattr(rg, n).values[:0]) for n in ROADGRAPH_LINKS},
    )
    with pytest.raises(RecordError) as info:
        sample_from_scene(replace(scene, roadgraph=empty), source="f.tfrecord", record=3)
    assert info.value.kind == "empty" and "f.tfrecord" in str(info.value) and "record 3" in str(info.value)


def test_sdc_invalid_at_the_current_step_is_refused():
    scene = make_scene()
    valid = scene.tracks.valid.copy()
    valid[scene.sdc_track_index, scene.current_time_index] = False
    with pytest.raises(RecordError) as info:
        sample_from_scene(replace(scene, tracks=replace(scene.tracks, valid=valid)))
    assert info.value.kind == "missing_field"


def _changed(value):
    if isinstance(value, bool):
        return not value
    if isinstance(value, (int, float)):
        return value * 2
    return value[:-1]  # a tuple of options: one fewer


@pytest.mark.parametrize(
    "part, name",
    [(part, f.name) for part in ("raster", "agents") for f in dataclasses.fields(getattr(FeaturizeConfig(), part))],
)
def test_config_hash_tracks_every_field(part, name):
    base = FeaturizeConfig()
    sub = getattr(base, part)
    changed = dataclasses.replace(base, **{part: dataclasses.replace(sub, **{name: _changed(getattr(sub, name))})})
    assert changed.config_hash() != base.config_hash()
    assert re.fullmatch(r"[0-9a-f]{16}", changed.config_hash())


def test_config_hash_is_the_same_in_another_process():
    # Shards written by one run are checked against the hash of another: it must not depend on
    # the process (builtin hash() would, through PYTHONHASHSEED).
    config = FeaturizeConfig(raster=RasterConfig(rotate_to_sdc=True))
    code = (
        "from kraken.features import FeaturizeConfig; from kraken.raster import RasterConfig; "
        "print(FeaturizeConfig(raster=RasterConfig(rotate_to_sdc=True)).config_hash())"
    )
    hashes = {
        subprocess.run(
            [sys.executable, "-c", code],
            env={**os.environ, "PYTHONHASHSEED": seed},
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        for seed in ("1", "2")
    }
    assert hashes == {config.config_hash()}


def test_same_scene_same_sample():
    a, b = sample_from_scene(make_scene()), sample_from_scene(make_scene())
    assert a.raster_map.tobytes() == b.raster_map.tobytes() and a.history.tobytes() == b.history.tobytes()
