"""End to end: the preprocessing pipeline on real Beam runners over small synthetic inputs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import pytest

from kraken.format import CONTRACT_VERSION
from tests.pipelines.conftest import (
    NUM_FILES,
    SCENES_PER_FILE,
    SCENES_PER_SHARD,
    hooked_env,
    run_preprocess,
    tree_digest,
    write_bad_inputs,
)

pytestmark = pytest.mark.etl

NUM_SCENES = NUM_FILES * SCENES_PER_FILE
NUM_SHARDS = -(-NUM_SCENES // SCENES_PER_SHARD)


def _tar_keys(path: Path) -> list[str]:
    with tarfile.open(path) as tar:
        return sorted({m.name.split(".", 1)[0] for m in tar.getmembers()})


def test_outputs_are_complete_and_described(reference, synth_inputs):
    manifest = json.loads((reference / "manifest.json").read_text())
    assert manifest["totals"]["records_in"] == NUM_SCENES
    assert manifest["totals"]["scenes_out"] == NUM_SCENES
    assert manifest["totals"]["errors"] == 0
    assert [s["name"] for s in manifest["shards"]] == [f"training-{i:06d}" for i in range(NUM_SHARDS)]
    assert [i["path"] for i in manifest["inputs"]] == sorted(str(p) for p in synth_inputs.iterdir())
    assert (
        manifest["config_hash"]
        and manifest["contract_version"] == CONTRACT_VERSION
        and "kraken" in manifest["code_version"]
    )
    stats = json.loads((reference / "stats.json").read_text())
    assert stats["scenes"] == NUM_SCENES and sum(stats["agents_by_type"].values()) > NUM_SCENES
    assert (reference / "dead_letter.jsonl").read_text() == ""

    from kraken.format import decode_members
    from kraken.format.zarr_store import ZarrShard

    shards = reference / "shards"
    seen = []
    for entry in manifest["shards"]:
        tar_path = shards / f"{entry['name']}.tar"
        with tarfile.open(tar_path) as tar:
            members = tar.getmembers()
            names = [m.name.split(".", 1) for m in members]  # (key, suffix): a sample's suffixes sorted
            assert names == sorted(names, key=lambda n: ([k for k, _ in names].index(n[0]), n[1]))
            assert all(
                m.mtime == 0 and m.uid == 0 and m.gid == 0 and m.uname == "" and m.gname == "" and m.mode == 0o644
                for m in members
            )
            by_key: dict = {}
            for m in members:
                key, suffix = m.name.split(".", 1)
                by_key.setdefault(key, {})[suffix] = tar.extractfile(m).read()
        zarr = ZarrShard(str(shards / f"{entry['name']}.zarr"))
        assert len(zarr) == entry["scenes"] == len(by_key)
        assert zarr.scenario_ids == list(by_key)  # the same samples in the same order
        for i, key in enumerate(zarr.scenario_ids):
            sample = decode_members(by_key[key])
            assert sample.meta["record"] >= 0 and sample.meta["source"].startswith(str(synth_inputs))
            assert (zarr[i].raster_map == sample.raster_map).all()
        seen += by_key
        # Contiguous blocks of the input, in input order, samples too.
        starts, total = {}, 0
        for i in manifest["inputs"]:
            starts[i["path"]], total = total, total + i["records"]
        metas = [decode_members(m).meta for m in by_key.values()]
        first = entry["shard"] * SCENES_PER_SHARD
        assert entry["first_record"] == first
        assert [starts[m["source"]] + m["record"] for m in metas] == list(range(first, first + entry["scenes"]))
    assert len(seen) == len(set(seen)) == NUM_SCENES


def test_two_runs_and_one_or_two_workers_give_identical_bytes(reference, synth_inputs, tmp_path):
    again = tmp_path / "again"
    single = tmp_path / "single"
    assert run_preprocess(synth_inputs / "*", again, workers=2) == 0
    assert run_preprocess(synth_inputs / "*", single, workers=1) == 0
    expected = tree_digest(reference)
    assert "manifest.json" in expected and any(p.endswith(".tar") for p in expected)
    assert tree_digest(again) == expected
    assert tree_digest(single) == expected


def test_bad_records_and_files_go_to_the_dead_letter_output(synth_inputs, tmp_path):
    expected = write_bad_inputs(tmp_path / "bad")
    out = tmp_path / "out"
    assert run_preprocess([tmp_path / "bad" / "*", synth_inputs / "*"], out) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    dead = [json.loads(line) for line in (out / "dead_letter.jsonl").read_text().splitlines()]
    kinds: dict = {}
    for entry in dead:
        kinds[entry["kind"]] = kinds.get(entry["kind"], 0) + 1
        assert entry["message"] and entry["source"]
    assert kinds == expected["kinds"]
    assert manifest["totals"]["errors_by_kind"] == expected["kinds"]
    assert json.loads((out / "stats.json").read_text())["errors_by_kind"] == expected["kinds"]
    by_kind = {e["kind"]: e for e in dead}
    assert by_kind["bad_crc"]["record"] == 5 and by_kind["bad_crc"]["source"].endswith("bad.tfrecord")
    assert by_kind["non_finite"]["scenario_id"] == "nan0000000000000"
    assert "tracks[1].states[50].center_x" in by_kind["non_finite"]["message"]
    assert by_kind["empty"]["scenario_id"] == "emptymap00000000"
    assert by_kind["truncated"]["record"] == 1
    assert by_kind["unreadable"]["record"] is None and by_kind["unreadable"]["source"].endswith(".gz")
    assert dead == sorted(dead, key=lambda e: (e["source"], -1 if e["record"] is None else e["record"]))
    # docs/FORMAT.md: records in = scenes out + the dead letters of a record (null: a whole file)
    assert manifest["totals"]["records_in"] == manifest["totals"]["scenes_out"] + sum(
        e["record"] is not None for e in dead
    )

    keys = [
        k for s in manifest["shards"] for k in (_tar_keys(out / "shards" / f"{s['name']}.tar") if s["scenes"] else [])
    ]
    assert manifest["totals"]["scenes_out"] == len(keys) == NUM_SCENES + len(expected["good_ids"])
    assert set(expected["good_ids"]) <= set(keys)


_SLOW_RUN = """
import sys, time
import pipelines.write as write

original = write._staged_files

def slow(*args, **kwargs):
    time.sleep(0.5)  # so that the test can kill the run between two shards
    return original(*args, **kwargs)

write._staged_files = slow
from pipelines.preprocess import main
main(sys.argv[1:])
"""


def test_a_killed_run_resumes_to_identical_bytes(reference, synth_inputs, tmp_path, repo_root):
    out = tmp_path / "out"
    script = tmp_path / "slow_run.py"
    script.write_text(_SLOW_RUN)
    args = [
        sys.executable,
        str(script),
        "--input",
        str(synth_inputs / "*"),
        "--output",
        str(out),
        "--scenes-per-shard",
        str(SCENES_PER_SHARD),
        "--direct_num_workers=1",
    ]
    proc = subprocess.Popen(
        args, cwd=repo_root, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    shards = out / "shards"
    deadline = time.monotonic() + 120
    try:
        while len(list(shards.glob("*.summary.json"))) < 2:
            assert proc.poll() is None, "the run ended before it could be killed"
            assert time.monotonic() < deadline, "no shard was written in time"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    done = sorted(p.name for p in shards.glob("*.summary.json"))
    assert 2 <= len(done) < NUM_SHARDS and not (out / "manifest.json").exists()
    # Whatever carries a shard's final name is whole; the rest is hidden in .staging.
    from kraken.format.zarr_store import ZarrShard

    for tar_path in shards.glob("*.tar"):
        with tarfile.open(tar_path) as tar:
            assert len(tar.getmembers()) % 3 == 0
    for zarr_path in shards.glob("*.zarr"):
        assert len(ZarrShard(str(zarr_path))) > 0
    before = {p: (shards / p).read_bytes() for p in done}

    assert run_preprocess(synth_inputs / "*", out) == 0
    assert tree_digest(out) == tree_digest(reference)
    assert {p: (shards / p).read_bytes() for p in done} == before
    assert not (shards / ".staging").exists()


def test_rerun_of_a_finished_output_skips_every_shard(reference, synth_inputs, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_preprocess(synth_inputs / "*", out) == 0
    mtimes = {p: p.stat().st_mtime_ns for p in (out / "shards").glob("*.tar")}
    capsys.readouterr()
    assert run_preprocess(synth_inputs / "*", out) == 0
    assert f"{NUM_SHARDS} shards already complete" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in (out / "shards").glob("*.tar")} == mtimes
    assert tree_digest(out) == tree_digest(reference)


def test_an_output_of_another_configuration_is_refused(reference, synth_inputs, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    for path in reference.iterdir():
        if path.is_file():
            (out / path.name).write_bytes(path.read_bytes())
    before = tree_digest(out)
    capsys.readouterr()
    assert run_preprocess(synth_inputs / "*", out, "--formats", "wds") == 2
    err = capsys.readouterr().err
    assert "refused" in err and "formats" in err and str(out) in err
    assert run_preprocess(synth_inputs / "*", out, "--split", "validation") == 2
    assert "split" in capsys.readouterr().err
    assert tree_digest(out) == before

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    assert run_preprocess(synth_inputs / "*", foreign) == 2
    assert "non-empty folder" in capsys.readouterr().err


def test_a_pattern_matching_nothing_is_a_clear_error(tmp_path, capsys):
    assert run_preprocess(tmp_path / "nothing-*.tfrecord", tmp_path / "out") == 2
    assert "matches no file" in capsys.readouterr().err


def test_the_pipeline_imports_no_tensorflow(synth_inputs, repo_root):
    code = (
        "import sys, glob\n"
        "import pipelines.preprocess, pipelines.job\n"
        "from pipelines.read import ScenarioRecord\n"
        "from pipelines.featurize import featurize_record\n"
        "from kraken.features import FeaturizeConfig\n"
        "from kraken.womd.tfrecord import read_records\n"
        f"rec = next(read_records(sorted(glob.glob('{synth_inputs}/*'))[0]))\n"
        "featurize_record(ScenarioRecord(rec.path, 0, 0, rec.data), FeaturizeConfig(), 'training')\n"
        "assert 'tensorflow' not in sys.modules, 'tensorflow was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=repo_root, check=True)


def test_the_dask_runner_on_a_local_cluster_spreads_the_shards_and_writes_the_same_bytes(
    reference, synth_inputs, tmp_path, monkeypatch
):
    distributed = pytest.importorskip("distributed", minversion="2024.4.2", reason="Beam's DaskRunner needs it")

    # The workers record which of them commit each shard (and take 0.5 s a commit).
    pids = tmp_path / "pids"
    for key, value in hooked_env(tmp_path, slow_s=0.5, pids=pids).items():
        monkeypatch.setenv(key, value)
    out = tmp_path / "out"
    with (
        distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster,
        distributed.Client(cluster) as client,
    ):
        workers = set(client.run(os.getpid).values())
        assert (
            run_preprocess(
                synth_inputs / "*",
                out,
                "--runner=DaskRunner",
                f"--dask_client_address={cluster.scheduler_address}",
                workers=1,
            )
            == 0
        )
    assert tree_digest(out) == tree_digest(reference)
    shards = {int(p.name): len(p.read_text().split()) for p in pids.iterdir()}
    # Every shard built on a worker, and both workers built some (Beam's Dask runner repartitions
    # nothing: tasks made inside the pipeline would all sit in one partition, on one worker).
    assert set(shards) == workers and sum(shards.values()) == len(
        json.loads((out / "manifest.json").read_text())["shards"]
    )


def test_bad_inputs_on_the_dask_runner_give_the_local_runners_bytes(tmp_path):
    """The launcher-side plan (Dask) meets every kind of bad file as the in-pipeline one does."""
    distributed = pytest.importorskip("distributed", minversion="2024.4.2", reason="Beam's DaskRunner needs it")

    write_bad_inputs(tmp_path / "bad")
    local, dask = tmp_path / "local", tmp_path / "dask"
    assert run_preprocess(tmp_path / "bad" / "*", local) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        assert (
            run_preprocess(
                tmp_path / "bad" / "*",
                dask,
                "--runner=DaskRunner",
                f"--dask_client_address={cluster.scheduler_address}",
                workers=1,
            )
            == 0
        )
    assert tree_digest(dask) == tree_digest(local)
    assert len(json.loads((local / "manifest.json").read_text())["totals"]["errors_by_kind"]) >= 5


_PEAK_RSS_RUN = """
import resource, sys
from pipelines.preprocess import run
assert run(sys.argv[1:]) == 0
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024)
"""


def test_memory_stays_flat_as_the_input_grows(synth_inputs, tmp_path, repo_root):
    """One in-process worker (launcher and worker are one process): its peak RSS must not grow
    with the input. Holding every encoded sample until a grouping step would add ~48 MiB here."""
    from kraken.womd.tfrecord import read_records, write_records

    records = [r.data for path in sorted(synth_inputs.glob("*")) for r in read_records(str(path))]

    def peak_rss_mib(copies: int) -> int:
        name = f"x{copies}"
        write_records(str(tmp_path / f"{name}.tfrecord"), records * copies)  # repeated ids are fine here
        args = [
            "--input",
            str(tmp_path / f"{name}.tfrecord"),
            "--output",
            str(tmp_path / name),
            "--formats",
            "wds",
            "--scenes-per-shard",
            "8",
            "--direct_num_workers=1",
        ]
        done = subprocess.run(
            [sys.executable, "-c", _PEAK_RSS_RUN, *args], cwd=repo_root, capture_output=True, text=True, check=True
        )
        return int(done.stdout.split()[-1])

    small, large = peak_rss_mib(3), peak_rss_mib(30)
    assert large - small < 16, (
        f"peak RSS {small} MiB for {3 * len(records)} scenes, {large} MiB for {30 * len(records)}"
    )


@pytest.mark.parametrize("layout", ["descending", "shuffled"])
def test_any_byte_layout_gives_the_same_samples_and_no_slow_decodes(reference, tmp_path, layout, capsys):
    """The same scenes written in another valid layout: the same samples, all decoded on the
    vectorised path (the manifest and the summary count slow decodes)."""
    from kraken.synth.writer import write_files

    write_files(str(tmp_path / "in"), num_files=NUM_FILES, scenes_per_file=2, seed=0, workers=1, layout=layout)
    out = tmp_path / "out"
    assert run_preprocess(tmp_path / "in" / "*", out, workers=1) == 0
    assert "decode: 0 of 4 scenes took the slow pure-Python path" in capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["scenes_out"] == 4 and manifest["totals"]["slow_decodes"] == 0
    assert json.loads((out / "stats.json").read_text())["slow_decodes"] == 0

    def samples(root):
        found = {}
        for tar_path in sorted((root / "shards").glob("*.tar")):
            with tarfile.open(tar_path) as tar:
                members: dict = {}
                for m in tar.getmembers():
                    key, suffix = m.name.split(".", 1)
                    members.setdefault(key, {})[suffix] = tar.extractfile(m).read()
            for key, sample_members in members.items():
                found[key] = {s: b for s, b in sample_members.items() if "meta" not in s}
        return found

    got, expected = samples(out), samples(reference)
    assert len(got) == 4 and all(got[key] == expected[key] for key in got)
