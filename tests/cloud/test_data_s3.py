"""The training side's readers over s3:// (fsspec, s3fs): ShardStream and ZarrScenes read the
shards of a bucket as they read the same shards on local disk."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.train

NUM_SCENES = 6
SCENES_PER_SHARD = 2
RASTER_SIZE = 64


def write_output(out: Path) -> list[str]:
    """A pipeline-shaped OUTPUT (manifest.json, shards/*.tar and *.zarr) of NUM_SCENES synthetic
    scenes, written by kraken.format's writers; returns the scenario ids in shard order."""
    from kraken.features import FeaturizeConfig, sample_from_scene
    from kraken.format import CONTRACT_VERSION, encode_members
    from kraken.format.tar import TarShardWriter
    from kraken.format.zarr_store import write_zarr_shard
    from kraken.raster import RasterConfig
    from kraken.synth import generate_scene

    config = FeaturizeConfig(raster=RasterConfig(size=RASTER_SIZE))
    samples = [
        sample_from_scene(generate_scene(3, "training", 0, i), config, source="synth", record=i, split="training")
        for i in range(NUM_SCENES)
    ]
    (out / "shards").mkdir(parents=True)
    entries = []
    for k in range(0, NUM_SCENES, SCENES_PER_SHARD):
        name = f"training-{k // SCENES_PER_SHARD:06d}"
        part = samples[k : k + SCENES_PER_SHARD]
        with TarShardWriter(str(out / "shards" / f"{name}.tar")) as tar:
            for s in part:
                tar.write(s.scenario_id, encode_members(s))
        write_zarr_shard(
            str(out / "shards" / f"{name}.zarr"),
            (encode_members(s) for s in part),
            {"split": "training", "shard": name},
        )
        entries.append(
            {
                "shard": k // SCENES_PER_SHARD,
                "name": name,
                "scenes": len(part),
                "errors": 0,
                "first_record": k,
                "files": [
                    {"path": f"{name}.tar", "bytes": 0, "sha256": ""},
                    {"path": f"{name}.zarr", "bytes": 0, "files": 0, "tree_sha256": ""},
                ],
            }
        )
    manifest = {
        "kraken_manifest_version": 1,
        "contract_version": CONTRACT_VERSION,
        "files": {"stats": "stats.json", "dead_letter": "dead_letter.jsonl", "shards": "shards/"},
        "shards": entries,
    }
    (out / "manifest.json").write_text(json.dumps(manifest))
    return [s.scenario_id for s in samples]


@pytest.fixture(scope="module")
def outputs(s3_server, tmp_path_factory) -> tuple[Path, str, list[str]]:
    """The same OUTPUT on local disk and in a bucket; the scenario ids."""
    local = tmp_path_factory.mktemp("data-s3") / "out"
    ids = write_output(local)
    url = f"s3://{s3_server.bucket('kdata')}/out"
    s3_server.upload_folder(local, url)
    return local, url, ids


@pytest.fixture
def endpoint(s3_server, monkeypatch):
    """fsspec's s3fs takes the endpoint from the environment (as boto3 does)."""
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server.endpoint)


def _same(a, b) -> None:
    assert a.sample.scenario_id == b.sample.scenario_id and a.target == b.target
    for name in ("history", "future", "is_predict", "is_sdc"):
        assert np.array_equal(getattr(a.sample, name), getattr(b.sample, name)), name


def test_shard_stream_reads_a_bucket_as_local_disk(outputs, endpoint):
    from kraken.data import ShardStream

    local, url, ids = outputs
    kwargs = dict(shuffle_shards=False, shuffle_buffer=0, rank=0, world_size=1)
    remote = list(ShardStream(f"{url}/manifest.json", **kwargs))
    here = list(ShardStream(str(local / "manifest.json"), **kwargs))
    assert [i.sample.scenario_id for i in remote] == ids
    for a, b in zip(remote, here):
        _same(a, b)


@pytest.mark.parametrize("where", ["manifest", "folder", "store"])
def test_zarr_scenes_reads_a_bucket_as_local_disk(where, outputs, endpoint):
    from kraken.data import ZarrScenes

    local, url, ids = outputs
    pick = {
        "manifest": lambda root: f"{root}/manifest.json",
        "folder": lambda root: str(root),
        "store": lambda root: f"{root}/shards/training-000001.zarr",
    }[where]
    remote = ZarrScenes(pick(url))
    here = ZarrScenes(pick(local))
    assert len(remote) == len(here) > 0
    assert remote.scenario_ids == here.scenario_ids
    for i in range(len(here)):
        _same(remote[i], here[i])
