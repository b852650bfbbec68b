"""render() (kraken/raster/render.py), `kraken render-raster` and tools/bench_raster.py."""

import dataclasses
import subprocess
import sys

import cv2
import numpy as np
import pytest

from kraken.raster import CHANNEL_NAMES, raster_from_scene, render
from kraken.raster.render import COLORS, DEFAULT_LAYERS
from kraken.womd.encode import scenario_bytes_from_scene
from kraken.womd.tfrecord import write_records
from tests.helpers import make_scene


@pytest.fixture(scope="module")
def raster():
    return raster_from_scene(make_scene())


PLAIN = ("road_area", "crosswalk", "speed_bump", "stop_sign", "vehicle", "pedestrian", "cyclist")  # one colour each


def _on(raster, name):
    return raster.channel(name) > 0


def test_default_render_colours_each_layer(raster):
    image = render(raster)
    assert image.dtype == np.uint8 and image.shape == (400, 400, 3)
    later = {
        "road_area": ("crosswalk", "speed_bump", "lane", "stop_sign", "vehicle", "pedestrian", "cyclist"),
        "crosswalk": ("speed_bump", "lane", "stop_sign", "vehicle", "pedestrian", "cyclist"),
        "speed_bump": ("lane", "stop_sign", "vehicle", "pedestrian", "cyclist"),
        "stop_sign": ("vehicle", "pedestrian", "cyclist"),
        "vehicle": ("pedestrian", "cyclist"),
        "pedestrian": ("cyclist",),
        "cyclist": (),
    }
    for name in PLAIN:
        # Where the layer is set and no layer drawn over it is: the layer's colour.
        visible = _on(raster, name) & ~np.any([_on(raster, n) for n in later[name]], axis=0)
        assert visible.any() and (image[visible] == COLORS[name]).all(), name
    lane = (
        _on(raster, "lane")
        & _on(raster, "lane_available")
        & ~np.any([_on(raster, n) for n in later["stop_sign"] + ("stop_sign",)], axis=0)
    )
    assert lane.any() and (image[lane] == COLORS["lane"]).all()
    nothing = ~np.any([_on(raster, n) for n in DEFAULT_LAYERS if n != "lane_available"], axis=0)
    assert nothing.any() and (image[nothing] == 0).all()


def test_an_empty_channel_leaves_its_colour_absent(raster):
    i = CHANNEL_NAMES.index("pedestrian")
    without = raster.map.copy()
    without[i] = 0
    image = render(dataclasses.replace(raster, map=without))
    colours = {tuple(c) for c in image.reshape(-1, 3).tolist()}
    assert COLORS["pedestrian"] not in colours and COLORS["vehicle"] in colours
    assert COLORS["pedestrian"] in {tuple(c) for c in render(raster).reshape(-1, 3).tolist()}


@pytest.mark.parametrize("name", CHANNEL_NAMES)
def test_every_channel_renders_alone(raster, name):
    image = render(raster, [name])
    assert image.shape == (400, 400, 3)
    painted = image.any(-1)
    # A channel alone paints exactly its pixels (a velocity channel: its agents' pixels).
    where = _on(raster, name.rsplit("_", 1)[0] if name.endswith(("_vx", "_vy")) else name)
    if name == "lane_available":
        where = _on(raster, "lane")
    assert where.any() and (painted == where).all()
    if name in PLAIN:
        assert (image[where] == COLORS[name]).all()
    if name == "lane_available":
        available = where & _on(raster, "lane_available")
        assert (image[available] == COLORS["lane"]).all() and (image[where & ~available] == COLORS["unavailable"]).all()


def test_unavailable_lanes_are_red():
    import dataclasses

    scene = make_scene()
    after = raster_from_scene(dataclasses.replace(scene, current_time_index=45))  # lane 100 red
    image = render(after)
    red = (image == COLORS["unavailable"]).all(-1)
    assert red.sum() > 20 and (after.channel("lane")[red] == 1).all()


def test_unknown_channel_is_a_clear_error(raster):
    with pytest.raises(ValueError, match="got lanes"):
        render(raster, ["lanes"])


def _record_file(tmp_path):
    path = tmp_path / "scene.tfrecord"
    write_records(str(path), [scenario_bytes_from_scene(make_scene())])
    return path


def test_render_raster_command_writes_a_png(tmp_path, repo_root):
    out = tmp_path / "out.png"
    cmd = [
        sys.executable,
        "-m",
        "kraken",
        "render-raster",
        str(_record_file(tmp_path)),
        "-o",
        str(out),
        "--rotate",
        "--scale",
        "2",
        "--channels",
        "road_area,lane_direction,vehicle",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=repo_root)
    assert done.returncode == 0, done.stderr
    image = cv2.imread(str(out))
    assert image.shape == (800, 800, 3) and image.any()


def test_bench_tool_runs(tmp_path, repo_root):
    cmd = [
        sys.executable,
        str(repo_root / "tools" / "bench_raster.py"),
        str(_record_file(tmp_path)),
        "--records",
        "1",
        "--repeat",
        "1",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=repo_root)
    assert done.returncode == 0, done.stderr
    assert "naive/ours" in done.stdout and "by stage" in done.stdout
