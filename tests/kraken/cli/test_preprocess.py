"""`kraken preprocess`: the pipeline as a kraken subcommand, its --config, and the geometry in
the shards it writes and in `kraken inspect show`."""

from __future__ import annotations

import json
import tarfile
from pathlib import Path

import pytest

from kraken.cli import main

pytestmark = pytest.mark.etl

REPO_ROOT = Path(__file__).resolve().parents[3]
CONFIG_200 = REPO_ROOT / "configs" / "featurize" / "200px.toml"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    from kraken.synth.writer import write_files

    out = tmp_path_factory.mktemp("synth")
    write_files(str(out), num_files=1, scenes_per_file=3, seed=2, workers=1)
    return out


@pytest.fixture(scope="module")
def output_200px(inputs, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pre") / "out"
    # Beam's own options (--direct_num_workers) pass through the kraken CLI to the pipeline.
    assert (
        main(
            [
                "preprocess",
                "--input",
                str(inputs / "*"),
                "--output",
                str(out),
                "--config",
                str(CONFIG_200),
                "--scenes-per-shard",
                "2",
                "--direct_num_workers=1",
            ]
        )
        == 0
    )
    return out


def test_the_config_decides_the_shards_geometry(output_200px):
    from kraken.features.config import load_featurize_config
    from kraken.format import RasterGeometry, decode_members
    from kraken.format.zarr_store import ZarrShard

    manifest = json.loads((output_200px / "manifest.json").read_text())
    config = load_featurize_config(CONFIG_200)
    assert manifest["config_hash"] == config.config_hash() and manifest["config"]["raster"]["size"] == 200
    samples = []
    for entry in manifest["shards"]:
        with tarfile.open(output_200px / "shards" / f"{entry['name']}.tar") as tar:
            members: dict = {}
            for m in tar.getmembers():
                key, suffix = m.name.split(".", 1)
                members.setdefault(key, {})[suffix] = tar.extractfile(m).read()
        samples += [decode_members(m) for m in members.values()]
        samples += list(ZarrShard(str(output_200px / "shards" / f"{entry['name']}.zarr")))
    assert len(samples) == 6  # 3 scenes, tar and Zarr
    for s in samples:
        assert s.geometry == RasterGeometry(200, 0.75, True)
        assert s.dense().raster_map.shape == (11, 200, 200)
        assert s.meta["config_hash"] == config.config_hash()


def test_show_reports_the_geometry(output_200px, capsys):
    with tarfile.open(next((output_200px / "shards").glob("*.tar"))) as tar:
        scenario_id = tar.getnames()[0].split(".", 1)[0]
    capsys.readouterr()
    assert main(["inspect", "show", str(output_200px), scenario_id]) == 0
    assert "raster: 200 px x 0.75 m/px (150 m, rotated to the SDC heading)" in capsys.readouterr().out
    assert main(["inspect", "show", str(output_200px), scenario_id, "--json"]) == 0
    meta = json.loads(capsys.readouterr().out)["meta"]
    assert (meta["raster_size"], meta["raster_resolution"], meta["raster_rotate_to_sdc"]) == (200, 0.75, True)


def test_another_config_into_the_same_output_is_refused(output_200px, inputs, capsys):
    before = sorted(p.name for p in (output_200px / "shards").iterdir())
    capsys.readouterr()
    assert (
        main(
            [
                "preprocess",
                "--input",
                str(inputs / "*"),
                "--output",
                str(output_200px),
                "--scenes-per-shard",
                "2",
                "--direct_num_workers=1",
            ]
        )
        == 2
    )
    assert "refused" in capsys.readouterr().err
    assert sorted(p.name for p in (output_200px / "shards").iterdir()) == before


@pytest.mark.parametrize(
    "text, message",
    [
        ("[raster]\nsize = 200.5\n", "raster.size should be an integer, got 200.5"),
        ("[raster]\nrotate = true\n", "unknown field(s) raster.rotate"),
    ],
)
def test_a_bad_config_exits_2_naming_file_and_field_and_writes_nothing(inputs, tmp_path, capsys, text, message):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    out = tmp_path / "out"
    assert main(["preprocess", "--input", str(inputs / "*"), "--output", str(out), "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert f"preprocess: {config}: {message}" in err
    assert not out.exists()


def test_a_missing_config_exits_2(inputs, tmp_path, capsys):
    assert (
        main(
            [
                "preprocess",
                "--input",
                str(inputs / "*"),
                "--output",
                str(tmp_path / "out"),
                "--config",
                str(tmp_path / "nope.toml"),
            ]
        )
        == 2
    )
    assert "nope.toml" in capsys.readouterr().err


def test_other_subcommands_still_refuse_unknown_arguments(capsys):
    with pytest.raises(SystemExit) as info:
        main(["inspect", "ls", "somewhere", "--runner=FnApiRunner"])
    assert info.value.code == 2 and "unrecognized arguments: --runner=FnApiRunner" in capsys.readouterr().err


def test_render_raw_featurizes_with_the_config(inputs, tmp_path, capsys):
    record = next(inputs.iterdir())
    capsys.readouterr()
    assert (
        main(
            [
                "inspect",
                "render-raw",
                str(record),
                "--config",
                str(CONFIG_200),
                "--scale",
                "1",
                "-o",
                str(tmp_path / "r.png"),
                "--json",
            ]
        )
        == 0
    )
    r = json.loads(capsys.readouterr().out)
    assert r["height"] == 200  # the picture is the raster, once enlarged
