"""Synthetic TFRecord files: WOMD names, parse with the official proto and the decoder, deterministic."""

import hashlib
import os
import subprocess
import sys

import numpy as np
import pytest

from kraken.cli import main
from kraken.synth import generate_scene
from kraken.synth.writer import file_name, scenario_records, write_files
from kraken.womd.decode import scene_from_scenario_bytes
from kraken.womd.encode import scenario_bytes_from_scene
from kraken.womd.tfrecord import read_records
from tests.helpers import assert_scenes_equal


def _file_bytes(directory):
    return {name: open(os.path.join(directory, name), "rb").read() for name in sorted(os.listdir(directory))}


def test_file_names_follow_womd():
    assert file_name("training", 3, 1000) == "training.tfrecord-00003-of-01000"


def test_same_seed_same_bytes_whatever_the_workers(tmp_path):
    one, two, again = tmp_path / "one", tmp_path / "two", tmp_path / "again"
    write_files(str(one), num_files=2, scenes_per_file=2, seed=5, workers=1)
    write_files(str(two), num_files=2, scenes_per_file=2, seed=5, workers=2)
    write_files(str(again), num_files=2, scenes_per_file=2, seed=5, workers=1)
    assert _file_bytes(one) == _file_bytes(two) == _file_bytes(again)
    write_files(str(tmp_path / "other"), num_files=2, scenes_per_file=2, seed=6, workers=1)
    assert _file_bytes(one) != _file_bytes(tmp_path / "other")


def test_files_decode_to_the_generated_scenes(tmp_path):
    (result,) = write_files(str(tmp_path), num_files=1, scenes_per_file=2, seed=1, split="validation")
    records = list(read_records(result.path))
    assert [r.index for r in records] == [0, 1]
    for r in records:
        decoded = scene_from_scenario_bytes(r.data, path=result.path, record=r.index)
        original = generate_scene(1, "validation", 0, r.index)
        assert decoded.scenario_id == original.scenario_id
        np.testing.assert_array_equal(decoded.tracks.valid, original.tracks.valid)
        np.testing.assert_array_equal(decoded.tracks.x, original.tracks.x)
        np.testing.assert_array_equal(decoded.roadgraph.id, original.roadgraph.id)
        np.testing.assert_array_equal(decoded.signals.state, original.signals.state)
        np.testing.assert_array_equal(decoded.tracks_to_predict, original.tracks_to_predict)


def test_gzip_files_read_back(tmp_path):
    (result,) = write_files(str(tmp_path), num_files=1, scenes_per_file=1, seed=2, compression="GZIP")
    assert open(result.path, "rb").read(2) == b"\x1f\x8b"
    assert len(list(read_records(result.path))) == 1


@pytest.mark.etl
def test_official_scenario_proto_parses_synth_records():
    scenario_pb2 = pytest.importorskip("waymo_open_dataset.protos.scenario_pb2")
    for split, steps in (("training", 91), ("testing", 11)):
        scene = generate_scene(4, split, 0, 0)
        proto = scenario_pb2.Scenario()
        proto.ParseFromString(scenario_bytes_from_scene(scene))
        assert proto.scenario_id == scene.scenario_id
        assert len(proto.timestamps_seconds) == steps and proto.current_time_index == 10
        assert len(proto.tracks) == scene.tracks.num_tracks
        assert all(len(t.states) == steps for t in proto.tracks)
        assert proto.tracks[proto.sdc_track_index].id == scene.tracks.id[scene.sdc_track_index]
        assert len(proto.map_features) == scene.roadgraph.num_features
        assert len(proto.dynamic_map_states) == steps
        assert len(proto.tracks_to_predict) == len(scene.tracks_to_predict)
        kinds = {f.WhichOneof("feature_data") for f in proto.map_features}
        assert {"lane", "road_line", "road_edge", "crosswalk"} <= kinds or {
            "lane",
            "road_line",
            "road_edge",
            "stop_sign",
        } <= kinds
        invalid = [s for t in proto.tracks for s in t.states if not s.valid]
        assert invalid and all(s.center_x == 0.0 and s.length == 0.0 for s in invalid)


def test_cli_writes_files_and_prints_a_summary(tmp_path, capsys):
    out = tmp_path / "synth"
    code = main(
        [
            "synth",
            "--out",
            str(out),
            "--files",
            "2",
            "--scenes-per-file",
            "1",
            "--seed",
            "0",
            "--split",
            "testing",
            "--workers",
            "1",
        ]
    )
    assert code == 0
    assert sorted(os.listdir(out)) == ["testing.tfrecord-00000-of-00002", "testing.tfrecord-00001-of-00002"]
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "2 files, 2 scenes" in line and "bytes" in line
    scene = scene_from_scenario_bytes(next(read_records(str(out / "testing.tfrecord-00001-of-00002"))).data)
    assert scene.num_steps == 11


def test_cli_rejects_a_bad_count(tmp_path, capsys):
    code = main(["synth", "--out", str(tmp_path), "--files", "0", "--scenes-per-file", "1", "--seed", "0"])
    assert code == 2
    assert "files should be >= 1" in capsys.readouterr().err


def test_record_sizes_like_womd():
    sizes = [len(r) for r in scenario_records(7, "training", 0, 8)]
    assert 600_000 <= np.median(sizes) <= 1_300_000, "real WOMD: about 1 MB per scenario"


ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
DIGEST = (
    "import hashlib, sys; from kraken.synth.writer import scenario_records; "
    "print(hashlib.sha256(b''.join(scenario_records(3, sys.argv[1], 0, 3))).hexdigest())"
)


@pytest.mark.parametrize("split", ["training", "testing"])
def test_same_bytes_under_the_other_numpy(split):
    """The ETL venv (numpy 1.x) and the training venv (numpy 2.x) write the same bytes."""
    here = os.path.basename(sys.prefix)
    other = {".venv-etl": ".venv-train", ".venv-train": ".venv-etl"}.get(here)
    python = os.path.join(ROOT, other, "bin", "python") if other else None
    if python is None or not os.path.exists(python):
        pytest.skip(f"needs the other environment (.venv-etl / .venv-train) next to this one; running in {sys.prefix}")
    env = dict(os.environ, PYTHONPATH=ROOT)
    result = subprocess.run(
        [python, "-c", DIGEST, split], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr
    mine = hashlib.sha256(b"".join(scenario_records(3, split, 0, 3))).hexdigest()
    assert result.stdout.strip() == mine, f"bytes differ between numpy {np.__version__} and {other}"


@pytest.mark.parametrize("layout", ["descending", "shuffled"])
def test_synth_layouts_hold_the_same_scenes_in_other_bytes(tmp_path, layout):
    assert (
        main(
            [
                "synth",
                "--out",
                str(tmp_path / "asc"),
                "--files",
                "1",
                "--scenes-per-file",
                "1",
                "--seed",
                "4",
                "--workers",
                "1",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "synth",
                "--out",
                str(tmp_path / layout),
                "--files",
                "1",
                "--scenes-per-file",
                "1",
                "--seed",
                "4",
                "--workers",
                "1",
                "--layout",
                layout,
            ]
        )
        == 0
    )
    name = file_name("training", 0, 1)
    (asc,) = [r.data for r in read_records(str(tmp_path / "asc" / name))]
    (other,) = [r.data for r in read_records(str(tmp_path / layout / name))]
    assert other != asc
    stats = {}
    decoded = scene_from_scenario_bytes(other, stats=stats)
    assert stats["slow_messages"] == 0
    assert_scenes_equal(decoded, generate_scene(4, "training", 0, 0))
    again = tmp_path / "again"
    write_files(str(again), num_files=1, scenes_per_file=1, seed=4, workers=1, layout=layout)
    assert (again / name).read_bytes() == (tmp_path / layout / name).read_bytes()
    with pytest.raises(ValueError, match="layout"):
        write_files(str(tmp_path / "bad"), num_files=1, scenes_per_file=1, seed=4, layout="random")


@pytest.mark.etl
def test_official_scenario_proto_parses_every_layout(tmp_path):
    scenario_pb2 = pytest.importorskip("waymo_open_dataset.protos.scenario_pb2")
    protos = []
    for layout in ("ascending", "descending", "shuffled"):
        (result,) = write_files(
            str(tmp_path / layout), num_files=1, scenes_per_file=1, seed=2, workers=1, layout=layout
        )
        proto = scenario_pb2.Scenario.FromString(next(read_records(result.path)).data)
        proto.DiscardUnknownFields()
        protos.append(proto)
    assert protos[0] == protos[1] == protos[2]
