"""The real pipeline's output (pipelines.preprocess in .venv-etl) read by ShardStream and ZarrScenes."""

from __future__ import annotations

import subprocess
from collections import Counter
from pathlib import Path

import pytest

pytestmark = [pytest.mark.train, pytest.mark.slow]

REPO_ROOT = Path(__file__).resolve().parents[3]
ETL_PYTHON = REPO_ROOT / ".venv-etl" / "bin" / "python"


@pytest.fixture(scope="module")
def pipeline_output(tmp_path_factory) -> Path:
    if not ETL_PYTHON.exists():
        pytest.skip(f"{ETL_PYTHON} is absent: the pipeline runs only in the ETL environment (`make setup`)")
    if not (REPO_ROOT / "pipelines" / "preprocess.py").exists():
        pytest.skip("pipelines/preprocess.py is absent")
    from kraken.synth.writer import write_files

    root = tmp_path_factory.mktemp("pipeline")
    write_files(str(root / "in"), num_files=1, scenes_per_file=5, seed=1, workers=1)
    proc = subprocess.run(
        [
            str(ETL_PYTHON),
            "-m",
            "pipelines.preprocess",
            "--input",
            str(root / "in" / "*"),
            "--output",
            str(root / "out"),
            "--scenes-per-shard",
            "2",
            "--direct_num_workers=1",
        ],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return root / "out"


def test_stream_and_zarr_read_the_pipeline_output(pipeline_output):
    import torch

    from kraken.data import ShardStream, ZarrScenes, collate, shards_from_manifest

    manifest = str(pipeline_output / "manifest.json")
    shards = shards_from_manifest(manifest)
    assert len(shards) == 3 and [s.scenes for s in shards] == [2, 2, 1]
    items = list(ShardStream(manifest, view="agent", seed=0, shuffle_buffer=4))
    zarr = ZarrScenes(str(pipeline_output), view="agent")
    assert len(items) == len(zarr) > 0
    assert Counter((it.sample.scenario_id, it.target) for it in items).most_common(1)[0][1] == 1
    for item in items:
        a = collate([item]).dense().tensors()
        b = collate([zarr[zarr.index_of(item.sample.scenario_id, item.target)]]).dense().tensors()
        assert "raster_map" in a and set(a) == set(b)
        for name in a:
            if name != "stream":
                assert torch.equal(a[name], b[name]), name
    assert items[0].sample.raster_size == 400  # the pipeline's default raster
