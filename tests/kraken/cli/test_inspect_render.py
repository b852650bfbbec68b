"""`kraken inspect render --vectors` in-process, on samples featurized here (the pipeline-built
outputs of test_inspect_output.py cover reading them from shards)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from kraken.cli import main
from kraken.features import ContentsConfig, FeaturizeConfig, sample_from_scene
from kraken.inspect.draw import VECTOR_COLORS
from tests.helpers import make_scene


class _OneSample:
    """Stands for an Output holding one sample."""

    def __init__(self, sample):
        self._sample = sample

    def sample(self, scenario_id):
        assert scenario_id == self._sample.scenario_id
        return self._sample, None, {"name": "training-000000"}


@pytest.fixture
def render(monkeypatch, tmp_path, capsys):
    def run(sample, *flags):
        monkeypatch.setattr("kraken.cli.inspect.render.open_output", lambda path: _OneSample(sample))
        out = tmp_path / "scene.png"
        rc = main(["inspect", "render", "OUTPUT", sample.scenario_id, "-o", str(out), "--json", *flags])
        captured = capsys.readouterr()
        if rc:
            return rc, captured.err, None
        image = cv2.imread(str(out))[:, :, ::-1]
        return rc, json.loads(captured.out), image[:, : image.shape[0]]

    return run


def _vector_pixels(image) -> int:
    return sum(int((image == np.array(c, np.uint8)).all(-1).sum()) for c in VECTOR_COLORS.values())


def test_vectors_draws_the_vector_map_over_the_raster(render):
    sample = sample_from_scene(make_scene())
    rc, report, plain = render(sample)
    assert rc == 0 and report["vectors"] is False and _vector_pixels(plain) == 0
    rc, report, drawn = render(sample, "--vectors")
    assert rc == 0 and report["vectors"] is True and _vector_pixels(drawn) > 100


def test_vectors_of_a_sample_without_a_vector_map_is_refused(render):
    sample = sample_from_scene(make_scene(), FeaturizeConfig(contents=ContentsConfig(vectors=False)))
    rc, err, _ = render(sample, "--vectors")
    assert rc == 2 and "--vectors" in err and "rasters only" in err and "Traceback" not in err


def test_render_raw_draws_the_vector_map_of_a_raw_record_too(tmp_path, capsys):
    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.tfrecord import write_records

    path = tmp_path / "one.tfrecord"
    write_records(str(path), [scenario_bytes_from_scene(make_scene())])
    pixels = {}
    for flags in ((), ("--vectors",)):
        out = tmp_path / f"raw{len(flags)}.png"
        assert main(["inspect", "render-raw", str(path), "-o", str(out), "--json", *flags]) == 0
        assert json.loads(capsys.readouterr().out)["vectors"] is bool(flags)
        image = cv2.imread(str(out))[:, :, ::-1]
        pixels[bool(flags)] = _vector_pixels(image[:, : image.shape[0]])
    assert pixels[False] == 0 and pixels[True] > 100
