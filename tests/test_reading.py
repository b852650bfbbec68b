"""A pipeline output read without Kraken: plain zarr (both environments), xarray (train),
dask.array (ETL), plain webdataset with Kraken's handler, numpy with zstandard; and the
examples of docs/READING.md, run as they are written. Every value is compared with Kraken's
Sample of the same scene, on the real WOMD record and on synthetic scenes."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kraken.format import decode_members
from kraken.format.sample import AGENT_ARRAYS
from kraken.format.tar import read_tar_file, tar_samples

REPO_ROOT = Path(__file__).resolve().parents[1]
READING = REPO_ROOT / "docs" / "READING.md"
AGENT_FIELDS = tuple(AGENT_ARRAYS)  # every per-agent array of a Sample


def _has(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


@pytest.fixture(scope="module")
def output(tmp_path_factory, womd_fixture_path) -> Path:
    """A pipeline run over the real record and 2 x 5 synthetic scenes (seed 4), 4 scenes a
    shard; in the train environment, run by the ETL environment's interpreter."""
    root = tmp_path_factory.mktemp("reading")
    script = (
        "import sys\n"
        "from kraken.synth.writer import write_files\n"
        "from pipelines.preprocess import run\n"
        "inputs, out, real = sys.argv[1:4]\n"
        "write_files(inputs, num_files=2, scenes_per_file=5, seed=4, workers=1)\n"
        "sys.exit(run(['--input', inputs + '/*', '--input', real, '--output', out, '--scenes-per-shard', '4',"
        " '--direct_num_workers=1']))\n"
    )
    python = sys.executable if _has("apache_beam") else str(REPO_ROOT / ".venv-etl" / "bin" / "python")
    if not Path(python).exists():
        pytest.skip(f"{python} is absent: `make setup` builds the ETL environment that runs the pipeline")
    (root / "synth").mkdir()
    done = subprocess.run(
        [python, "-c", script, str(root / "synth"), str(root / "out"), str(womd_fixture_path)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env={"PATH": "/usr/bin:/bin", "CUDA_VISIBLE_DEVICES": "", "PYTHONPATH": str(REPO_ROOT)},
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return root / "out"


@pytest.fixture(scope="module")
def samples(output) -> dict:
    """scenario id -> Kraken's Sample, from the tars."""
    out = {}
    for tar in sorted((output / "shards").glob("*.tar")):
        for key, members in tar_samples(read_tar_file(str(tar))):
            out[key] = decode_members(members, where=f"{tar.name}:{key}", sparse=True)
    assert len(out) == 11
    return out


def _stores(output) -> list[Path]:
    stores = sorted((output / "shards").glob("*.zarr"))
    assert stores
    return stores


def _assert_agents(got: dict, sample, where: str) -> None:
    for name in AGENT_FIELDS:
        want = getattr(sample, name)
        assert got[name].dtype == want.dtype, f"{where} {name}: {got[name].dtype} vs {want.dtype}"
        np.testing.assert_array_equal(got[name], want, err_msg=f"{where} {name}")


def _raster_and_map(get, i: int, sample, where: str) -> None:
    """The sparse raster's entries and the map's points, through get(name) -> array."""
    k, v = int(get("raster_map_count")[i]), int(get("raster_velocity_count")[i])
    raster = sample.sparse_raster
    for name, count, want in (
        ("raster_map_index", k, raster.map_index),
        ("raster_map_value", k, raster.map_value),
        ("raster_velocity_index", v, raster.velocity_index),
        ("raster_velocity_value", v, raster.velocity_value),
    ):
        np.testing.assert_array_equal(np.asarray(get(name)[i])[:count], want, err_msg=f"{where} {name}")
    m = int(get("map_feature_count")[i])
    rg = sample.roadgraph
    counts = np.asarray(get("map_point_count")[i])[:m]
    np.testing.assert_array_equal(counts, rg.points.lengths)
    np.testing.assert_array_equal(
        np.asarray(get("map_points")[i])[:, : counts.sum()].T, rg.points.values, err_msg=f"{where} map_points"
    )
    for name in ("id", "kind", "type", "speed_limit_mph", "interpolating"):
        np.testing.assert_array_equal(np.asarray(get(f"map_{name}")[i])[:m], getattr(rg, name), err_msg=name)
    for name in ("entry_lanes", "left_neighbors", "right_boundaries"):
        ragged = getattr(rg, name)
        np.testing.assert_array_equal(np.asarray(get(f"map_{name}_count")[i])[:m], ragged.lengths)
        np.testing.assert_array_equal(np.asarray(get(f"map_{name}")[i])[: len(ragged.values)], ragged.values)
    stop = sample.signals.stop_point
    np.testing.assert_array_equal(np.asarray(get("signal_stop_point")[i])[: len(stop)], stop)


def test_plain_zarr_gives_every_sample(output, samples):
    import zarr

    seen = 0
    for path in _stores(output):
        group = zarr.open_group(str(path), mode="r")
        for i, sid in enumerate(group["scenario_id"][:]):
            sample, where = samples[str(sid)], f"{path.name}[{i}]"
            a = int(group["num_agents"][i])
            assert not group["id"][i, a:].any()  # padding
            got = {name: group[name][i, :a] for name in AGENT_FIELDS}
            got["history"] = got["history"].transpose(0, 2, 1)
            got["future"] = got["future"].transpose(0, 2, 1)
            _assert_agents(got, sample, where)
            _raster_and_map(lambda name: group[name], i, sample, where)
            seen += 1
    assert seen == len(samples)


@pytest.mark.skipif(not _has("xarray"), reason="xarray is in the train environment")
def test_xarray_gives_every_sample(output, samples):
    import xarray as xr

    seen = 0
    for path in _stores(output):
        ds = xr.open_zarr(str(path))
        assert ds.history.dims == ("sample", "agent", "history_field", "history_step")
        assert list(ds.history_field.values) == ["x", "y", "heading", "vx", "vy"]
        assert ds.future.attrs["units"] == "m, m, rad"
        for i in range(ds.sizes["sample"]):
            row = ds.isel(sample=i)
            sample = samples[str(row.scenario_id.values)]
            a = int(row.num_agents)
            got = {name: row[name].isel(agent=slice(0, a)).values for name in AGENT_FIELDS}
            got["history"] = (
                row.history.isel(agent=slice(0, a)).transpose("agent", "history_step", "history_field").values
            )
            got["future"] = row.future.isel(agent=slice(0, a)).transpose("agent", "future_step", "future_field").values
            _assert_agents(got, sample, f"{path.name}[{i}]")
            _raster_and_map(lambda name: ds[name].values, i, sample, f"{path.name}[{i}]")
            seen += 1
    assert seen == len(samples)


@pytest.mark.skipif(not _has("dask"), reason="dask is in the ETL environment")
def test_dask_array_gives_every_sample(output, samples):
    import dask.array as da

    seen = 0
    for path in _stores(output):
        ids = da.from_zarr(str(path), component="scenario_id").compute()
        arrays = {name: da.from_zarr(str(path), component=name) for name in (*AGENT_FIELDS, "num_agents")}
        num_agents = arrays["num_agents"].compute()
        for i, sid in enumerate(ids):
            a = int(num_agents[i])
            got = {name: arrays[name][i, :a].compute() for name in AGENT_FIELDS}
            got["history"] = got["history"].transpose(0, 2, 1)
            got["future"] = got["future"].transpose(0, 2, 1)
            _assert_agents(got, samples[str(sid)], f"{path.name}[{i}]")
            _raster_and_map(
                lambda name: da.from_zarr(str(path), component=name).compute(),
                i,
                samples[str(sid)],
                f"{path.name}[{i}]",
            )
            seen += 1
    assert seen == len(samples)


def test_webdataset_with_the_handler_gives_every_sample(output, samples):
    import webdataset as wds

    from kraken.format import wds_decoder

    urls = [str(p) for p in sorted((output / "shards").glob("*.tar"))]
    seen = 0
    for item in wds.WebDataset(urls, shardshuffle=False).decode(wds_decoder):
        sample = samples[item["__key__"]]
        _assert_agents(item["agents.ktb"], sample, item["__key__"])
        dense = sample.dense()
        np.testing.assert_array_equal(item["raster.ktb"]["raster_map"], dense.raster_map)
        np.testing.assert_array_equal(item["raster.ktb"]["raster_velocity"], dense.raster_velocity)
        np.testing.assert_array_equal(item["map.ktb"]["points"], sample.roadgraph.points.values)
        np.testing.assert_array_equal(item["map.ktb"]["signal_stop_point"], sample.signals.stop_point)
        assert item["meta.json"] == sample.meta
        seen += 1
    assert seen == len(samples)


def _examples() -> dict[str, str]:
    text = READING.read_text()
    found = dict(re.findall(r"<!-- example: (\w+) -->\s*```python\n(.*?)```", text, flags=re.S))
    assert set(found) == {"zarr", "xarray", "dask", "webdataset", "numpy"}, sorted(found)
    return found


@pytest.mark.parametrize("name", ["zarr", "xarray", "dask", "webdataset", "numpy"])
def test_the_reading_examples_run_and_read_the_samples(name, output, samples):
    needs = {"xarray": "xarray", "dask": "dask", "zarr": "zarr", "webdataset": "webdataset"}.get(name)
    if needs and not _has(needs):
        pytest.skip(f"{needs} is not in this environment")
    code = _examples()[name]
    assert 'output = "data/shards"' in code
    scope: dict = {}
    exec(
        compile(code.replace('output = "data/shards"', f"output = {str(output)!r}"), f"READING.md:{name}", "exec"),
        scope,
    )
    sample = samples[scope["scenario_id"]]
    for field in ("history", "future"):
        if field in scope:
            np.testing.assert_array_equal(scope[field], getattr(sample, field), err_msg=field)
    if "raster_map" in scope:
        np.testing.assert_array_equal(scope["raster_map"], sample.dense().raster_map)
    if "points" in scope:
        np.testing.assert_array_equal(scope["points"], sample.roadgraph.points.values)
    assert "history" in scope or "future" in scope
