"""`kraken inspect` ls / show / stats / render / render-raw / validate / diff through the real CLI,
on real pipeline outputs (pipelines.preprocess run in .venv-etl)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kraken.format import CONTRACT_VERSION

REPO_ROOT = Path(__file__).resolve().parents[3]
ETL_PYTHON = REPO_ROOT / ".venv-etl" / "bin" / "python"
REAL_ID = "637f20cafde22ff8"


def _kraken(*args):
    return subprocess.run(
        [sys.executable, "-m", "kraken", "inspect", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO_ROOT,
    )


def _json(*args, rc=0):
    done = _kraken(*args, "--json")
    assert done.returncode == rc, done.stderr[-2000:] + done.stdout[-2000:]
    return json.loads(done.stdout)


def _etl(*args):
    done = subprocess.run(
        [str(ETL_PYTHON), *map(str, args)], cwd=REPO_ROOT, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]


def _preprocess(inputs: list, output: Path):
    argv = [a for p in inputs for a in ("--input", p)]
    _etl("-m", "pipelines.preprocess", *argv, "--output", output, "--runner=FnApiRunner", "--scenes-per-shard", "4")


@pytest.fixture(scope="module")
def outputs(tmp_path_factory, womd_fixture_path):
    """Two pipeline outputs: A (9 synthetic scenes, seed 1, and the real scenario) and B (seed 2)."""
    if not ETL_PYTHON.exists():
        pytest.skip(f"{ETL_PYTHON} is absent: pipeline outputs are built by the ETL environment (`make setup`)")
    root = tmp_path_factory.mktemp("inspect")
    for seed in (1, 2):
        _etl(
            "-m",
            "kraken",
            "synth",
            "--out",
            root / f"in{seed}",
            "--files",
            "1",
            "--scenes-per-file",
            "9",
            "--seed",
            seed,
        )
    _preprocess([str(root / "in1" / "*"), str(womd_fixture_path)], root / "a")
    _preprocess([str(root / "in2" / "*")], root / "b")
    return root / "a", root / "b"


def _keys(output: Path) -> list[str]:
    return [k for p in sorted((output / "shards").glob("*.summary.json")) for k in json.loads(p.read_text())["keys"]]


def test_ls_lists_the_manifest_and_flags_damaged_shards(outputs, tmp_path):
    a, _ = outputs
    r = _json("ls", a)
    assert r["scenes"] == 10 and r["num_shards"] == 3 and [s["scenes"] for s in r["shards"]] == [4, 4, 2]
    assert r["contract_version"] == CONTRACT_VERSION and r["split"] == "training" and r["formats"] == ["wds", "zarr"]
    assert r["config"]["raster"]["size"] == 400 and len(r["config_hash"]) == 16
    assert all(s["status"] == "ok" for s in r["shards"]) and r["problems"] == []
    text = _kraken("ls", a)
    assert text.returncode == 0 and "training-000000" in text.stdout and f"contract v{CONTRACT_VERSION}" in text.stdout
    broken = tmp_path / "broken"
    shutil.copytree(a, broken)
    (broken / "shards" / "training-000001.tar").unlink()
    with open(broken / "shards" / "training-000002.tar", "ab") as f:
        f.write(b"\0" * 512)
    r = _json("ls", broken, rc=1)
    assert "missing" in r["shards"][1]["status"] and "bytes" in r["shards"][2]["status"]
    assert r["shards"][0]["status"] == "ok" and len(r["problems"]) == 2


def test_show_the_real_scene(outputs):
    a, _ = outputs
    r = _json("show", a, REAL_ID)
    assert r["scenario_id"] == REAL_ID and r["meta"]["contract_version"] == CONTRACT_VERSION
    vm = r["vector_map"]  # the real record's whole map, in 11 history steps of signals
    assert (vm["features"], vm["points"], vm["signal_steps"], vm["absent"]) == (301, 19636, 11, [])
    assert vm["by_kind"] == {
        "lane": 199,
        "road_line": 59,
        "road_edge": 28,
        "stop_sign": 8,
        "crosswalk": 4,
        "speed_bump": 3,
    }
    assert set(r["bytes"]) == {"meta.json", "raster.ktb", "agents.ktb", "map.ktb"} and r["total_bytes"] == sum(
        r["bytes"].values()
    )
    agents = r["agents"]
    assert len(agents) == r["masks"]["agents"] == 50
    assert [a["track_index"] for a in agents if "sdc" in a["flags"]] == [82]
    predict = sorted((a["track_index"], f) for a in agents for f in a["flags"] if f.startswith("predict"))
    assert predict == [(42, "predict:2"), (43, "predict:1"), (72, "predict:1")]
    sdc = next(a for a in agents if "sdc" in a["flags"])
    assert abs(sdc["x"]) < 1e-3 and abs(sdc["y"]) < 1e-3  # the scene frame's origin
    assert all(0 <= a["history_valid"] <= 11 and a["speed"] >= 0 for a in agents)
    text = _kraken("show", a, REAL_ID)
    assert text.returncode == 0 and "predict:2" in text.stdout and "agents.ktb" in text.stdout
    missing = _kraken("show", a, "nosuchscene00000")
    assert missing.returncode == 2 and "SCENARIO_ID" in missing.stderr and "Traceback" not in missing.stderr


def test_stats_counts_and_histograms(outputs):
    a, _ = outputs
    r = _json("stats", a)
    shown = [_json("show", a, k) for k in _keys(a)]
    assert r["scenes"] == 10 == r["stats_json_scenes"] and r["scenes_by_split"] == {"training": 10}
    by_type: dict = {}
    for s in shown:
        for ag in s["agents"]:
            by_type[ag["type"]] = by_type.get(ag["type"], 0) + 1
    assert r["agents_by_type"] == dict(sorted(by_type.items()))
    assert {t: sum(h.values()) for t, h in r["speed_histogram_m_s"].items()} == r["agents_by_type"]
    assert {t: sum(h.values()) for t, h in r["history_valid_histogram"].items()} == r["agents_by_type"]
    ttp = sum(n for by in r["tracks_to_predict_by_type_and_difficulty"].values() for n in by.values())
    assert ttp == sum(s["masks"]["is_predict"] for s in shown)
    assert set(r["raster_channels"]) >= {"lane", "road_area", "vehicle_vx"} and r["errors"] == 0
    assert _kraken("stats", a).returncode == 0


def test_validate_passes_a_good_output_and_lists_what_is_wrong(outputs, tmp_path):
    a, _ = outputs
    r = _json("validate", a)
    assert r["ok"] and r["scenes_decoded"] == 10 and r["problems"] == []
    bad = tmp_path / "bad"
    shutil.copytree(a, bad)
    tar = bad / "shards" / "training-000000.tar"
    data = bytearray(tar.read_bytes())
    start = data.index(b"KTB1")  # the first bundle: break its zstd frame
    data[start + 200 : start + 260] = b"\xff" * 60
    tar.write_bytes(bytes(data))
    with open(bad / "dead_letter.jsonl", "a") as f:
        f.write('{"kind": "bad_crc", "source": "x", "record": 0}\n')
    r = _json("validate", bad, rc=1)
    problems = "\n".join(r["problems"])
    assert "training-000000.tar: sha256" in problems
    assert "does not decode" in problems
    assert "dead_letter.jsonl: 1 entries" in problems
    text = _kraken("validate", bad)
    assert text.returncode == 1 and "problem(s)" in text.stdout and "Traceback" not in text.stderr


def test_validate_names_a_scenario_in_two_shards_and_a_failed_one_that_was_kept(outputs, tmp_path):
    a, _ = outputs
    copy = tmp_path / "copy"
    shutil.copytree(a, copy)
    shards = copy / "shards"
    first = json.loads((shards / "training-000000.summary.json").read_text())["keys"]
    shutil.copy(shards / "training-000000.tar", shards / "training-000001.tar")
    with open(copy / "dead_letter.jsonl", "a") as f:
        f.write(json.dumps({"kind": "bad_crc", "source": "x", "record": 0, "scenario_id": REAL_ID}) + "\n")
    problems = "\n".join(_json("validate", copy, rc=1)["problems"])
    for sid in first:
        assert f"training-000001.tar: scenario id {sid} also in training-000000.tar" in problems
    real_shard = next(
        p.name.split(".")[0] for p in shards.glob("*.summary.json") if REAL_ID in json.loads(p.read_text())["keys"]
    )
    assert f"scenario {REAL_ID} failed but is in {real_shard}.tar" in problems


def test_diff_same_other_and_changed(outputs, tmp_path):
    a, b = outputs
    same = _json("diff", a, a)
    assert same["same"] and same["identical"] == 10
    other = _json("diff", a, b, rc=1)
    assert len(other["only_in_a"]) == 10 and len(other["only_in_b"]) == 9 and other["common"] == 0
    changed = tmp_path / "changed"
    shutil.copytree(a, changed)
    target = _rewrite_one_scene(changed / "shards" / "training-000001.tar")
    r = _json("diff", a, changed, rc=1)
    assert r["common"] == 10 and r["identical"] == 9 and not r["only_in_a"] and not r["only_in_b"]
    (d,) = r["differ"]
    assert d["scenario_id"] == target
    fields = {f["field"]: f for f in d["fields"]}
    assert fields["current"]["elements_differ"] == 1 and abs(fields["current"]["max_abs_diff"] - 1.0) < 1e-4
    assert "raster_map" not in fields and "id" not in fields
    text = _kraken("diff", a, changed)
    assert text.returncode == 1 and target in text.stdout and "current" in text.stdout


def _rewrite_one_scene(tar_path: Path) -> str:
    """Moves agent 0 of the tar's first scene 1 m along x (current only); returns its id."""
    import dataclasses
    import io
    import tarfile

    from kraken.format import decode_members, encode_members
    from kraken.inspect.output import iter_tar_members

    samples = list(iter_tar_members(str(tar_path)))
    key, members = samples[0]
    sample = decode_members(members)
    current = sample.current.copy()
    current[0, 0] += 1.0
    samples[0] = (key, {**members, **encode_members(dataclasses.replace(sample, current=current))})
    with tarfile.open(tar_path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for k, m in samples:
            for suffix in sorted(m):
                info = tarfile.TarInfo(f"{k}.{suffix}")
                info.size = len(m[suffix])
                tar.addfile(info, io.BytesIO(m[suffix]))
    return key


def _png(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None, path
    return image[:, :, ::-1]


def _boxes_on_raster(image: np.ndarray, sample, scale: int) -> float:
    """Fraction of vehicles whose box centre is the vehicle colour in the PNG and set in the
    raster's vehicle channel at that pixel (docs/FORMAT.md: u = x / 0.75 + 200, v = 200 - y / 0.75)."""
    from kraken.inspect.draw import AGENT_COLORS

    hits = total = 0
    for i in np.flatnonzero(sample.type == 1):
        x, y = (float(v) for v in sample.current[i, :2])
        u, v = x / 0.75 + 200, 200 - y / 0.75
        if not (1 <= u < 399 and 1 <= v < 399) or sample.current[i, 5] < 3:
            continue
        total += 1
        on_raster = sample.raster_map[8, int(v), int(u)] > 0
        colour = image[int(v * scale), int(u * scale)].astype(int)
        hits += bool(on_raster and np.abs(colour - AGENT_COLORS[1]).max() <= 40)
    assert total >= 5
    return hits / total


def _write_predictions(path: Path, sample):
    from kraken.format.predictions import Predictions, write_predictions

    rows = np.flatnonzero(sample.is_predict)
    p, k, t = len(rows), 6, 80
    steps = np.arange(1, t + 1) * 0.1
    traj = np.zeros((p, k, t, 2), np.float32)
    for n, i in enumerate(rows):
        x, y, h = (float(v) for v in sample.current[i, :3])
        for m in range(k):
            speed, turn = 2.0 + 2.0 * m, (m - 2.5) * 0.1
            traj[n, m, :, 0] = x + speed * steps * np.cos(h + turn * steps)
            traj[n, m, :, 1] = y + speed * steps * np.sin(h + turn * steps)
    prob = np.tile(np.array([0.4, 0.25, 0.15, 0.1, 0.06, 0.04], np.float32), (p, 1))
    write_predictions(
        str(path),
        Predictions(
            scenario_ids=(sample.scenario_id,),
            scenario_index=np.zeros(p, np.int32),
            object_id=sample.id[rows],
            object_type=sample.type[rows],
            origin=np.array([sample.meta["origin"]], np.float64),
            trajectory=traj,
            probability=prob,
            sigma=np.ones((p, k, t, 3), np.float32),
            heading=sample.current[rows, 2].copy(),
            model={"name": "test"},
        ),
    )
    return traj


def test_render_the_real_scene_from_an_output_with_predictions(outputs, tmp_path):
    from kraken.inspect import Output
    from kraken.inspect.draw import LEGEND_WIDTH, MODE_COLORS, scene_to_pixel

    a, _ = outputs
    sample, _, _ = Output(str(a)).sample(REAL_ID)
    r = _json("render", a, REAL_ID, "-o", tmp_path / "scene.png")
    image = _png(tmp_path / "scene.png")
    assert image.shape == (800, 800 + LEGEND_WIDTH, 3) and (r["width"], r["height"]) == (800 + LEGEND_WIDTH, 800)
    assert _boxes_on_raster(image, sample, 2) >= 0.9
    traj = _write_predictions(tmp_path / "preds.ktb", sample)
    r = _json(
        "render", a, REAL_ID, "-o", tmp_path / "pred.png", "--predictions", tmp_path / "preds.ktb", "--scale", "3"
    )
    assert r["predicted_agents"] == 3
    image = _png(tmp_path / "pred.png")
    assert image.shape == (1200, 1200 + LEGEND_WIDTH, 3)
    # The most likely mode of each agent is drawn on top, in the first mode colour, at its end point.
    for n in range(3):
        u, v = scene_to_pixel(traj[n, 0, -1], 0.0, 0.75, 400, 3)
        patch = image[int(v) - 2 : int(v) + 3, int(u) - 2 : int(u) + 3].reshape(-1, 3).astype(int)
        assert (np.abs(patch - MODE_COLORS[0]).max(axis=1) <= 40).any()
    bad = _kraken("render", a, REAL_ID, "-o", tmp_path / "x.png", "--channels", "lane,nope")
    assert bad.returncode == 2 and "--channels should be" in bad.stderr


def test_render_raw_the_real_record_and_a_synthetic_scene(womd_fixture_path, tmp_path):
    from kraken.features import FeaturizeConfig, sample_from_scene
    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.tfrecord import write_records
    from tests.helpers import make_scene

    r = _json("render-raw", womd_fixture_path, "--record", "0", "-o", tmp_path / "real.png", "--scale", "1")
    assert r["scenario_id"] == REAL_ID and r["agents"] == 50
    assert _png(tmp_path / "real.png").shape[:2] == (400, 400 + 240)
    scene = make_scene()
    write_records(str(tmp_path / "synth.tfrecord"), [scenario_bytes_from_scene(scene)])
    r = _json(
        "render-raw",
        tmp_path / "synth.tfrecord",
        "-o",
        tmp_path / "synth.png",
        "--channels",
        "road_area,lane_direction,vehicle,pedestrian,cyclist",
    )
    image = _png(tmp_path / "synth.png")
    assert image.shape[:2] == (800, 1040) and r["agents"] == scene.tracks.num_tracks
    sample = sample_from_scene(scene, FeaturizeConfig())
    from kraken.inspect.draw import AGENT_COLORS

    for i in range(sample.num_agents):  # each agent's box centre: its type's colour, on its raster channel
        u, v = sample.current[i, 0] / 0.75 + 200, 200 - sample.current[i, 1] / 0.75
        t = int(sample.type[i])
        assert sample.raster_map[7 + t, int(v), int(u)] > 0
        assert np.abs(image[int(v * 2), int(u * 2)].astype(int) - AGENT_COLORS[t]).max() <= 40
    past = _kraken("render-raw", tmp_path / "synth.tfrecord", "--record", "5", "-o", tmp_path / "n.png")
    assert past.returncode == 2 and "--record should be" in past.stderr
