"""Small real shards for the kraken.data tests: synthetic scenes, 64 px rasters, tar and Zarr."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import pytest

NUM_SCENES = 16
SCENES_PER_SHARD = 2
RASTER_SIZE = 64


def write_tar(path: Path, samples, extra: dict[str, bytes] | None = None, members=None) -> Path:
    """A WebDataset tar as the pipeline writes it: `<key>.<suffix>` members, fixed headers.

    Args:
      samples: Samples, encoded with kraken.format.encode_members.
      extra: more members, name -> bytes, appended after the samples.
      members: {key: {suffix: bytes}} to write instead of encoding samples.
    """
    from kraken.format import encode_members

    if members is None:
        members = {s.scenario_id: encode_members(s) for s in samples}
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tar:
        entries = [
            (f"{key}.{suffix}", data) for key in sorted(members) for suffix, data in sorted(members[key].items())
        ]
        for name, data in entries + sorted((extra or {}).items()):
            info = tarfile.TarInfo(name)
            info.size, info.mtime, info.mode = len(data), 0, 0o644
            tar.addfile(info, io.BytesIO(data))
    return path


def make_samples(n: int, split: str = "training", seed: int = 5):
    from kraken.features import FeaturizeConfig, sample_from_scene
    from kraken.raster import RasterConfig
    from kraken.synth import generate_scene

    config = FeaturizeConfig(raster=RasterConfig(size=RASTER_SIZE))
    return [
        sample_from_scene(generate_scene(seed, split, 0, i), config, source="synth", record=i, split=split)
        for i in range(n)
    ]


@pytest.fixture(scope="session")
def samples():
    return make_samples(NUM_SCENES)


@pytest.fixture(scope="session")
def shard_dir(samples, tmp_path_factory) -> Path:
    """NUM_SCENES scenes in tar and Zarr shards of SCENES_PER_SHARD, plus a pipeline-style manifest.

    Layout as pipelines/write.py and pipelines/manifest.py leave it: OUT/manifest.json,
    OUT/shards/training-%06d.tar and .zarr.
    """
    from kraken.format import CONTRACT_VERSION
    from kraken.format.zarr_store import write_zarr_shard

    out = tmp_path_factory.mktemp("shards")
    (out / "shards").mkdir()
    entries = []
    for k in range(0, NUM_SCENES, SCENES_PER_SHARD):
        name = f"training-{k // SCENES_PER_SHARD:06d}"
        part = sorted(samples[k : k + SCENES_PER_SHARD], key=lambda s: s.scenario_id)
        write_tar(out / "shards" / f"{name}.tar", part)
        write_zarr_shard(str(out / "shards" / f"{name}.zarr"), part, {"split": "training"})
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
    return out


@pytest.fixture(scope="session")
def tar_paths(shard_dir) -> list[str]:
    return sorted(str(p) for p in (shard_dir / "shards").glob("*.tar"))


@pytest.fixture(scope="session")
def predict_counts(samples) -> dict[str, int]:
    return {s.scenario_id: int(s.is_predict.sum()) for s in samples}
