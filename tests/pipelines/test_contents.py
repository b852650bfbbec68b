"""What a sample holds: rasters and vectors (default), vectors only, rasters only; each
output holds exactly its members, the same bytes for what it shares with the default, and reads
back through the tar and the Zarr store alike."""

from __future__ import annotations

import json
import tarfile
from pathlib import Path

import pytest

from tests.helpers import assert_scenes_equal
from tests.pipelines.conftest import run_preprocess

pytestmark = pytest.mark.etl


def _members(out: Path) -> dict[str, dict[str, bytes]]:
    """key -> suffix -> bytes, over every tar of an output."""
    found: dict[str, dict[str, bytes]] = {}
    for path in sorted((out / "shards").glob("*.tar")):
        with tarfile.open(path) as tar:
            for m in tar.getmembers():
                key, suffix = m.name.split(".", 1)
                found.setdefault(key, {})[suffix] = tar.extractfile(m).read()
    return found


@pytest.mark.parametrize("contents", [("rasters",), ("vectors",)])
def test_an_output_of_rasters_or_vectors_only_holds_only_their_members(synth_inputs, reference, tmp_path, contents):
    from kraken.format import decode_members
    from kraken.format.zarr_store import ZarrShard
    from kraken.inspect.check import validate_output
    from kraken.inspect.output import Output

    config = tmp_path / "contents.toml"
    config.write_text(
        f"[contents]\nrasters = {str('rasters' in contents).lower()}\nvectors = {str('vectors' in contents).lower()}\n"
    )
    out = tmp_path / "out"
    assert run_preprocess(synth_inputs / "*", out, "--config", str(config)) == 0
    assert validate_output(Output(str(out)))["problems"] == []
    both, only = _members(reference), _members(out)
    assert only.keys() == both.keys()
    left_out = "map.ktb" if contents == ("rasters",) else "raster.ktb"
    for key, members in only.items():
        assert set(members) == set(both[key]) - {"meta.json", left_out} | {"meta.json"}
        for suffix in set(members) - {"meta.json"}:
            assert members[suffix] == both[key][suffix], (key, suffix)  # the same work, the same bytes
        sample = decode_members(members, where=key)
        assert (
            sample.contents == contents and sample.meta["config_hash"] != decode_members(both[key]).meta["config_hash"]
        )
    stores = sorted((out / "shards").glob("*.zarr"))
    for store in stores:
        shard = ZarrShard(str(store))
        arrays = {p.name for p in store.iterdir() if p.is_dir()}
        assert shard.attrs["contents"] == list(contents)
        assert ("raster_map_index" in arrays, "map_points" in arrays) == (
            contents == ("rasters",),
            contents == ("vectors",),
        )
        for i, sid in enumerate(shard.scenario_ids):
            assert_scenes_equal(shard[i], decode_members(only[sid], where=sid))
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["totals"]["bytes_per_scene"]) == {"wds", "zarr"}


def test_the_default_output_holds_every_map_feature_of_its_scenes(synth_inputs, reference):
    from kraken.features import FeaturizeConfig, sample_from_scene
    from kraken.format import decode_members
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.tfrecord import read_records

    members = _members(reference)
    stats = json.loads((reference / "stats.json").read_text())
    points = 0
    for path in sorted(synth_inputs.iterdir()):
        for rec in read_records(str(path)):
            scene = scene_from_scenario_bytes(rec.data)
            sample = decode_members(members[scene.scenario_id], where=scene.scenario_id)
            expected = sample_from_scene(scene, FeaturizeConfig(), source=str(path), record=rec.index)
            assert_scenes_equal(sample.roadgraph, expected.roadgraph)
            assert_scenes_equal(sample.signals, expected.signals)
            assert sample.roadgraph.num_features == scene.roadgraph.num_features
            points += scene.roadgraph.num_points
    assert stats["map_points"] == points
