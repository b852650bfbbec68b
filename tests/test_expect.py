"""Golden outputs (tests/expect/): what the toolkit makes of one synthetic scene and the real WOMD record.

Each case is one raw record featurized as the pipeline does it, and then:
    meta.json      the sample's meta, pretty-printed (the readable diff)
    members.json   every tar member's size and sha256, and every decoded array's dtype, shape
                   and sha256 (which field moved, when a member's bytes do)
    tar.json       the one-sample tar shard kraken.format.tar writes: size and sha256
    zarr.json      the one-sample Zarr store: files, bytes, tree_sha256 (ETL env: zarr 2.18,
                   the pipeline's; zarr 3 writes other metadata files)
    render.png     `kraken inspect render-raw --scale 1` (ETL env: the pixels depend on the
                   OpenCV version, and the two environments pin different ones)
    metrics.json   `kraken predict --baseline constant-velocity` then `kraken eval` on that tar
                   (train env: the baseline is torch)
A change of output bytes fails here with the file and field. When the change is meant (a new
contract, a featurizer fix), regenerate and commit the diff:

    make golden          # EXPECTTEST_ACCEPT=1 in both environments, then checks them again

The real record's case skips where the record is absent (licensed, never committed; tests/conftest.py
says where it is looked for).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from kraken.cli import main as kraken_main
from kraken.features import FeaturizeConfig, sample_from_scene
from kraken.format import encode_members
from kraken.format.bundle import decode_bundle
from kraken.format.tar import TarShardWriter
from kraken.womd.records import absent_channels, resolve_format, scene_from_record
from kraken.womd.tfrecord import read_records

EXPECT = Path(__file__).resolve().parent / "expect"
ACCEPT = os.environ.get("EXPECTTEST_ACCEPT") == "1"
CASES = ("synth-seed0", "womd-fixture")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.fixture(scope="module")
def synth_record(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    assert kraken_main(["synth", "--out", str(out), "--files", "1", "--scenes-per-file", "1", "--seed", "0"]) == 0
    (path,) = out.glob("training.tfrecord-*")
    return path


@pytest.fixture(params=CASES)
def case(request, synth_record) -> tuple[str, Path]:
    if request.param == "womd-fixture":
        return request.param, request.getfixturevalue("womd_fixture_path")
    return request.param, synth_record


def featurize(path: Path):
    """Record 0 of `path` as pipelines.featurize.featurize_record makes it (source: the file's name,
    so that the meta does not hold a temporary path)."""
    fmt = resolve_format("auto", str(path))
    record = next(iter(read_records(str(path))))
    scene = scene_from_record(record.data, fmt, path=path.name, record=0, auto=True)
    return sample_from_scene(
        scene,
        FeaturizeConfig(),
        source=path.name,
        record=0,
        split="training",
        input_format=fmt,
        absent_channels=absent_channels(fmt),
    )


def _flat(obj, prefix: str = "") -> dict:
    if isinstance(obj, dict):
        return {k: v for key, value in obj.items() for k, v in _flat(value, f"{prefix}{key}.").items()}
    return {prefix.rstrip("."): obj}


def check(name: str, case_name: str, got: str | bytes) -> None:
    """Compares with tests/expect/<case>/<name>, or writes it under EXPECTTEST_ACCEPT=1; a JSON
    file's message names the fields that differ."""
    path = EXPECT / case_name / name
    if ACCEPT:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(got if isinstance(got, bytes) else got.encode())
        return
    assert path.exists(), f"{path} is missing: run `make golden` and commit it"
    want = path.read_bytes() if isinstance(got, bytes) else path.read_text()
    if got == want:
        return
    where = f"{case_name}: the output differs from {path.relative_to(EXPECT.parent.parent)}"
    if name.endswith(".json"):
        a, b = _flat(json.loads(want)), _flat(json.loads(got))
        fields = [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        where += " in " + "; ".join(fields[:8]) + (f" (and {len(fields) - 8} more)" if len(fields) > 8 else "")
    pytest.fail(f"{where}. If the change is meant, run `make golden` and commit the diff", pytrace=False)


def _json(obj) -> str:
    return json.dumps(obj, sort_keys=True, indent=1) + "\n"


def _rounded(obj):
    """Floats to 7 significant digits: a change of the metrics shows, the last bits of a
    float sum (which differ between CPUs' vector paths) do not."""
    if isinstance(obj, float):
        return float(f"{obj:.7g}")
    if isinstance(obj, dict):
        return {k: _rounded(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_rounded(v) for v in obj]
    return obj


def _members_report(members: dict[str, bytes]) -> dict:
    report = {"members": {k: {"bytes": len(v), "sha256": _sha256(v)} for k, v in sorted(members.items())}, "arrays": {}}
    for suffix in ("agents.ktb", "raster.ktb"):
        for name, array in decode_bundle(members[suffix], where=suffix).items():
            report["arrays"][f"{suffix}:{name}"] = {
                "dtype": array.dtype.str,
                "shape": list(array.shape),
                "sha256": _sha256(np.ascontiguousarray(array).tobytes()),
            }
    return report


def test_sample_bytes_match_expect(case):
    name, path = case
    members = encode_members(featurize(path))
    check("meta.json", name, _json(json.loads(members["meta.json"])))
    check("members.json", name, _json(_members_report(members)))


def _tar(path: Path, out: Path) -> Path:
    sample = featurize(path)
    tar = out / "training-000000.tar"
    with TarShardWriter(str(tar)) as writer:
        writer.write(sample.scenario_id, encode_members(sample))
    return tar


def test_tar_shard_matches_expect(case, tmp_path):
    name, path = case
    data = _tar(path, tmp_path).read_bytes()
    check("tar.json", name, _json({"bytes": len(data), "sha256": _sha256(data)}))


@pytest.mark.etl
def test_zarr_shard_and_the_pipeline_match_expect(case, tmp_path):
    from kraken.format.digest import tree_sha256_of
    from kraken.format.zarr_store import write_zarr_shard
    from pipelines.featurize import featurize_record
    from pipelines.read import ScenarioRecord

    name, path = case
    sample = featurize(path)
    record = next(iter(read_records(str(path))))
    encoded = featurize_record(
        ScenarioRecord(source=path.name, file_index=0, record=0, data=record.data),
        FeaturizeConfig(),
        "training",
        resolve_format("auto", str(path)),
        auto=True,
    )
    assert encoded.members == encode_members(sample)  # what is checked above is what the pipeline writes
    store = tmp_path / "training-000000.zarr"
    write_zarr_shard(str(store), [encoded.members], {"split": "training"})
    digest, files, size = tree_sha256_of(str(store))
    check("zarr.json", name, _json({"bytes": size, "files": files, "tree_sha256": digest}))


@pytest.mark.etl
def test_render_matches_expect(case, tmp_path):
    import cv2

    name, path = case
    png = tmp_path / "render.png"
    assert kraken_main(["inspect", "render-raw", str(path), "--record", "0", "--scale", "1", "-o", str(png)]) == 0
    if ACCEPT:
        check("render.png", name, png.read_bytes())
        return
    want = EXPECT / name / "render.png"
    assert want.exists(), f"{want} is missing: run `make golden` and commit it"
    got, expected = cv2.imread(str(png)), cv2.imread(str(want))
    assert got.shape == expected.shape, f"{name}: render is {got.shape}, {want} is {expected.shape}"
    differ = int((got != expected).any(axis=2).sum())
    assert differ == 0, f"{name}: {differ} pixels differ from {want}; if meant, run `make golden`"


@pytest.mark.train
def test_constant_velocity_metrics_match_expect(case, tmp_path):
    name, path = case
    tar = _tar(path, tmp_path)
    preds, metrics = tmp_path / "cv.ktb", tmp_path / "metrics.json"
    assert kraken_main(["predict", "--baseline", "constant-velocity", "--data", str(tar), "--out", str(preds)]) == 0
    assert kraken_main(["eval", "--predictions", str(preds), "--data", str(tar), "--json", str(metrics)]) == 0
    summary = json.loads(metrics.read_text())
    del summary["run"]["predictions"], summary["run"]["data"]  # temporary paths
    assert summary["run"]["scenarios"] == 1
    check("metrics.json", name, _json(_rounded(summary)))
