"""`kraken inspect raw` through the real command line."""

from __future__ import annotations

import json
import subprocess
import sys

from kraken.womd.tfrecord import read_records, record_frame, write_records


def _kraken(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "kraken", *args], capture_output=True, text=True, timeout=120, cwd=cwd)


def test_raw_summarises_the_real_fixture(womd_fixture_path):
    done = _kraken("inspect", "raw", str(womd_fixture_path), "--json")
    assert done.returncode == 0, done.stderr
    (line,) = done.stdout.splitlines()
    row = json.loads(line)
    assert row["scenario_id"] == "637f20cafde22ff8" and row["record"] == 0
    assert row["steps"] == 91 and row["current_time_index"] == 10 and row["sdc_track_index"] == 82
    assert row["tracks_by_type"] == {"vehicle": 70, "pedestrian": 10, "cyclist": 3}
    assert row["map_features_by_kind"] == {
        "lane": 199,
        "road_line": 59,
        "road_edge": 28,
        "stop_sign": 8,
        "crosswalk": 4,
        "speed_bump": 3,
    }
    assert row["tracks_to_predict"] == [
        {"track_index": 72, "difficulty": "level_1"},
        {"track_index": 43, "difficulty": "level_1"},
        {"track_index": 42, "difficulty": "level_2"},
    ]
    assert row["objects_of_interest"] == [] and row["record_bytes"] == 952_947 and row["crc_ok"] is True
    text = _kraken("inspect", "raw", str(womd_fixture_path))
    assert "637f20cafde22ff8 steps=91" in text.stdout and "crc=ok" in text.stdout


def test_raw_reports_bad_records_and_keeps_going(tmp_path):
    synth = _kraken("synth", "--out", str(tmp_path / "s"), "--files", "1", "--scenes-per-file", "3", "--seed", "4")
    assert synth.returncode == 0, synth.stderr
    (path,) = sorted((tmp_path / "s").iterdir())
    records = [r.data for r in read_records(path)]
    bad = tmp_path / "bad.tfrecord"
    write_records(bad, [records[0], b"not a scenario at all", records[2]])
    data = bytearray(bad.read_bytes())
    data[len(record_frame(records[0])) + len(record_frame(b"not a scenario at all")) + 40] ^= 0xFF
    bad.write_bytes(bytes(data))  # record 2: data CRC wrong
    done = _kraken("inspect", "raw", str(bad), str(tmp_path / "missing.tfrecord"), "--json")
    assert done.returncode == 1
    rows = [json.loads(line) for line in done.stdout.splitlines()]
    assert [r.get("record") for r in rows] == [0, 1, 2, None]
    assert "error" not in rows[0] and rows[0]["crc_ok"] is True
    assert rows[1]["error"] == "not_a_scenario" and "record 1" in rows[1]["message"]
    assert rows[2]["crc_ok"] is False  # shown, flagged
    assert rows[3]["error"] == "unreadable" and "missing.tfrecord" in rows[3]["message"]


def test_cli_errors_are_one_line_without_traceback(tmp_path):
    # A bad value for a valid argument: exit status 2 (README: "2 for bad arguments"), one line
    # naming the verb and the argument, no usage dump and no traceback.
    done = _kraken("synth", "--out", str(tmp_path), "--files", "0", "--scenes-per-file", "1", "--seed", "0")
    assert done.returncode == 2
    (line,) = done.stderr.splitlines()
    assert line.startswith("kraken synth: error: files should be >= 1") and line.endswith("got 0, 1, 0")
    # Bad files: exit status 1, one line per problem naming the file, the record and the kind.
    garbage = tmp_path / "garbage.tfrecord"
    garbage.write_bytes(b"these bytes are not a TFRecord frame")
    missing = tmp_path / "missing.tfrecord"
    done = _kraken("inspect", "raw", str(garbage), str(missing))
    assert done.returncode == 1 and "Traceback" not in done.stderr
    first, second = done.stdout.splitlines()
    assert first.startswith(f"{garbage}#0 ERROR {garbage}: record 0: ") and first.endswith("[bad_crc]")
    assert second.startswith(f"{missing}#- ERROR {missing}: cannot open") and second.endswith("[unreadable]")


def test_raw_and_render_raw_read_tf_example_files(tmp_path):
    made = _kraken(
        "synth",
        "--out",
        str(tmp_path / "t"),
        "--files",
        "1",
        "--scenes-per-file",
        "2",
        "--seed",
        "5",
        "--format",
        "tf_example",
    )
    assert made.returncode == 0, made.stderr
    made = _kraken("synth", "--out", str(tmp_path / "s"), "--files", "1", "--scenes-per-file", "2", "--seed", "5")
    assert made.returncode == 0, made.stderr
    (tfex,) = sorted((tmp_path / "t").iterdir())
    (scen,) = sorted((tmp_path / "s").iterdir())
    rows = [json.loads(line) for line in _kraken("inspect", "raw", str(tfex), "--json").stdout.splitlines()]
    want = [json.loads(line) for line in _kraken("inspect", "raw", str(scen), "--json").stdout.splitlines()]
    assert [r["format"] for r in rows] == ["tf_example"] * 2 and [r["format"] for r in want] == ["scenario"] * 2
    assert [r["scenario_id"] for r in rows] == [r["scenario_id"] for r in want]
    assert [r["steps"] for r in rows] == [91, 91]
    assert [r["map_features"] for r in rows] == [r["map_features"] for r in want]
    assert all(r["tracks"] == min(128, w["tracks"]) for r, w in zip(rows, want))
    # Read as the wrong format: every record is refused, saying what it is.
    wrong = _kraken("inspect", "raw", str(tfex), "--input-format", "scenario", "--json")
    assert wrong.returncode == 1
    assert all("is a tf.Example, not a Scenario" in json.loads(line)["message"] for line in wrong.stdout.splitlines())
    out = tmp_path / "tfex.png"
    drawn = _kraken("inspect", "render-raw", str(tfex), "--record", "1", "-o", str(out), "--json")
    assert drawn.returncode == 0, drawn.stderr
    report = json.loads(drawn.stdout)
    assert report["input_format"] == "tf_example" and report["absent_channels"] == ["lane_speed_limit"]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
