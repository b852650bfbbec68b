"""`kraken preprocess` from and to an S3-compatible server: the bytes of a local run, resumed
after a SIGKILL, what a killed run leaves behind removed, and a server that goes down mid-run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.cloud.conftest import (
    INPUT_BUCKET,
    INPUT_PREFIX,
    copy_output,
    local_digest,
    preprocess_argv,
    preprocess_command,
    uncommitted,
)

pytestmark = [pytest.mark.etl, pytest.mark.slow]


def _hooked_env(tmp_path: Path, slow_s: float | None = None, pids: Path | None = None) -> dict:
    from tests.pipelines.conftest import hooked_env

    return hooked_env(tmp_path, slow_s=slow_s, pids=pids)


# For a process started with `_copy_hooked_env`: each shard's first server-side copy (its
# uploads to the staging prefix are done, nothing has its final name yet) writes the shard's
# name to KRAKEN_TEST_COPYING and waits KRAKEN_TEST_SLOW_COPY_S seconds; every shard that
# reaches its commit adds a line to the file of its process in KRAKEN_TEST_SHARD_PIDS.
_COPY_HOOKS = """
import os, time
if os.environ.get("KRAKEN_TEST_SLOW_COPY_S"):
    import pipelines.write as write
    _staged, _copy, _slowed = write._staged_files, write._copy_objects, set()
    def _staged_hook(*args, **kwargs):
        with open(os.path.join(os.environ["KRAKEN_TEST_SHARD_PIDS"], str(os.getpid())), "a") as f:
            f.write("shard\\n")
        return _staged(*args, **kwargs)
    def _copy_hook(pairs):
        name = pairs[0][1].rsplit("/shards/", 1)[1].split(".")[0]
        if name not in _slowed:
            _slowed.add(name)
            with open(os.environ["KRAKEN_TEST_COPYING"], "a") as f:
                f.write(name + "\\n")
            time.sleep(float(os.environ["KRAKEN_TEST_SLOW_COPY_S"]))
        return _copy(pairs)
    write._staged_files, write._copy_objects = _staged_hook, _copy_hook
"""


def _copy_hooked_env(tmp_path: Path, slow_s: float, pids: Path, copying: Path) -> dict:
    site = tmp_path / "copy-site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(_COPY_HOOKS)
    pids.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(site), os.environ.get("PYTHONPATH")])))
    env.update(KRAKEN_TEST_SLOW_COPY_S=str(slow_s), KRAKEN_TEST_SHARD_PIDS=str(pids), KRAKEN_TEST_COPYING=str(copying))
    return env


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def _shards_built(pids: Path) -> int:
    """Shards that reached their commit in the runs hooked with `pids` (one line each)."""
    return sum(len(p.read_text().splitlines()) for p in pids.iterdir()) if pids.is_dir() else 0


def _wait(condition, proc: subprocess.Popen, what: str, timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert proc.poll() is None, f"the run ended before {what}"
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _kill(proc: subprocess.Popen) -> None:
    """SIGKILL the launcher and its workers (its process group)."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def _summaries(s3, output: str) -> int:
    return sum(k.endswith(".summary.json") and "/" not in k for k in s3.keys(f"{output}/shards"))


def test_s3_to_s3_writes_the_bytes_of_a_local_run_object_by_object(s3_server, s3_run, s3_reference):
    """The endpoint reaches matching, lock, progress, writer and workers through --s3_endpoint_url
    alone (no AWS_ENDPOINT_URL here: a step without the options would go to AWS and fail)."""
    assert "AWS_ENDPOINT_URL" not in os.environ
    assert s3_server.digest(s3_run) == s3_reference
    assert len([k for k in s3_reference if k.endswith(".summary.json")]) == 4


def test_a_rerun_into_a_finished_output_removes_what_a_killed_run_left_and_keeps_the_bytes(
    s3_server, s3_run, s3_reference, s3_inputs, bucket, capsys
):
    from pipelines.preprocess import run

    output = f"s3://{bucket}/run"
    copy_output(s3_server, s3_run, output)
    # What a run killed while committing shard 7 leaves (its files, no summary), and a staging
    # object of an upload cut short. No shard 7 is planned: only the sweep can remove them.
    for key in (
        "run/shards/training-000007.tar",
        "run/shards/training-000007.zarr/.zgroup",
        "run/shards/.staging/training-000002-0123456789ab/training-000002.tar",
    ):
        s3_server.client.put_object(Bucket=bucket, Key=key, Body=b"left by a killed run")
    assert uncommitted(s3_server, output) == ["training-000007.tar", "training-000007.zarr/.zgroup"]
    capsys.readouterr()
    assert run(preprocess_argv(s3_inputs, output, s3_server)) == 0
    assert "4 shards already complete" in capsys.readouterr().out
    assert s3_server.digest(output) == s3_reference


def test_a_run_killed_mid_shard_resumes_skipping_finished_shards_and_matches(
    s3_server, s3_inputs, s3_reference, bucket, tmp_path, repo_root
):
    """SIGKILL of the launcher and its worker when a shard's objects are uploaded to the staging
    prefix and not yet copied to their final names: nothing carries a final name without its
    summary; the rerun takes the lock over at once (its process is gone), removes the staged
    objects, builds only the unfinished shards, and writes an undisturbed run's bytes."""
    output = f"s3://{bucket}/run"
    pids, copying, log = tmp_path / "pids", tmp_path / "copying", tmp_path / "run.log"
    # One worker process: the one shard in flight is the one waiting before its first copy.
    proc = subprocess.Popen(
        preprocess_command(s3_inputs, output, s3_server, "--direct_running_mode=multi_processing", workers=1),
        cwd=repo_root,
        env=_copy_hooked_env(tmp_path, 5.0, pids, copying),
        start_new_session=True,
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
    )
    try:
        _wait(
            lambda: len(_lines(copying)) >= 2 and len(_lines(copying)) == _summaries(s3_server, output) + 1,
            proc,
            "a shard was committed and the next one was uploaded to the staging prefix",
        )
        committed = _summaries(s3_server, output)
    finally:
        _kill(proc)
    in_flight = _lines(copying)[-1]
    keys = s3_server.keys(output)
    assert _summaries(s3_server, output) == committed, log.read_text()
    assert any(k.startswith(f"shards/.staging/{in_flight}-") for k in keys), keys  # its uploads were done
    assert uncommitted(s3_server, output) == [], "an object carries its final name without a summary"
    assert "manifest.json" not in keys
    assert ".kraken-run.lock" in keys  # nothing removes an object when its writer dies

    again = tmp_path / "pids-again"
    done = subprocess.run(
        preprocess_command(s3_inputs, output, s3_server),
        cwd=repo_root,
        env=_hooked_env(tmp_path, pids=again),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "took over the run lock of a dead run" in done.stderr and "has ended" in done.stderr, done.stderr
    assert f"{committed} shards already complete" in done.stdout, done.stdout
    assert _shards_built(again) == 4 - committed  # the finished shards are not built again
    assert s3_server.digest(output) == s3_reference


def test_a_server_that_goes_down_mid_run_fails_it_naming_the_object_and_the_rerun_matches(
    restartable_s3, synth_folder, s3_reference, tmp_path, repo_root
):
    s3 = restartable_s3
    s3.upload_folder(synth_folder, f"s3://{INPUT_BUCKET}/{INPUT_PREFIX}")  # the same URLs: the same bytes
    inputs = f"s3://{INPUT_BUCKET}/{INPUT_PREFIX}/*"
    output = f"s3://{s3.bucket('kout')}/run"
    pids = tmp_path / "pids"
    log = tmp_path / "run.log"
    proc = subprocess.Popen(
        preprocess_command(inputs, output, s3, workers=1),
        cwd=repo_root,
        env=_hooked_env(tmp_path, slow_s=3.0, pids=pids),
        start_new_session=True,
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
    )
    try:
        _wait(
            lambda: _summaries(s3, output) >= 1 and _shards_built(pids) == _summaries(s3, output) + 1,
            proc,
            "a shard was committed and the next one was being written",
        )
        s3.stop()  # while that shard waits to be uploaded
        rc = proc.wait(timeout=300)
    finally:
        _kill(proc)
    text = log.read_text()
    failed = [line for line in text.splitlines() if line.startswith("preprocess: failed:")]
    assert rc == 1 and len(failed) == 1, text
    assert f"{output}/shards" in failed[0] and "s3://kout/run/shards/.staging/training-" in failed[0], failed[0]
    assert "Traceback" not in text, text
    s3.start()
    assert uncommitted(s3, output) == [], "an object carries its final name without a summary"
    done = subprocess.run(
        preprocess_command(inputs, output, s3),
        cwd=repo_root,
        env=_hooked_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert s3.digest(output) == s3_reference


def test_an_s3_prefix_holding_other_objects_is_refused_naming_one(s3_server, s3_inputs, bucket, capsys):
    from pipelines.preprocess import run

    s3_server.client.put_object(Bucket=bucket, Key="run/notes.txt", Body=b"someone else's")
    capsys.readouterr()
    assert run(preprocess_argv(s3_inputs, f"s3://{bucket}/run", s3_server)) == 2
    err = capsys.readouterr().err
    assert "is a non-empty prefix without kraken-output.json (it holds notes.txt)" in err, err
    assert sorted(s3_server.keys(f"s3://{bucket}/run")) == ["notes.txt"]  # nothing written, the lock removed


def test_progress_on_s3_counts_the_committed_shards(s3_server, bucket, monkeypatch):
    import io
    import json

    from apache_beam.io.filesystems import FileSystems
    from apache_beam.options.pipeline_options import PipelineOptions

    from pipelines.progress import Progress, plan_path

    # What the launcher gives Beam's filesystems (FileSystems.set_options), undone after the test.
    monkeypatch.setattr(FileSystems, "_pipeline_options", PipelineOptions(s3_server.args))
    output = f"s3://{bucket}/run"
    progress = Progress(output, "training", io.StringIO(), interval_s=3600)
    with progress:
        assert progress._poll().startswith("preprocess: planning")
        s3_server.client.put_object(
            Bucket=bucket,
            Key=plan_path("run"),
            Body=json.dumps({"shards": 4, "records": 10, "already_complete": 0}).encode(),
        )
        for i, (scenes, dead) in enumerate([(3, 0), (2, 1)]):
            s3_server.client.put_object(
                Bucket=bucket,
                Key=f"run/shards/training-{i:06d}.summary.json",
                Body=json.dumps({"scenes": scenes, "dead_letter": [{}] * dead}).encode(),
            )
        s3_server.client.put_object(Bucket=bucket, Key="run/shards/training-000002.tar", Body=b"not committed")
        line = progress._poll()
    assert line.startswith("preprocess: shards 2/4, scenes 5 (1 dead letters), ") and "scenes/s, ETA " in line


def test_the_reported_command_on_one_real_record_writes_the_bytes_of_a_local_run(
    s3_server, womd_fixture_path, bucket, tmp_path, repo_root
):
    """`make preprocess INPUT='s3://.../womd/*' OUTPUT=s3://... WORKERS=1 PREPROCESS_ARGS=--s3_endpoint_url=EP`,
    as make runs it (`python -m kraken preprocess`, the endpoint in AWS_ENDPOINT_URL as well)."""
    inputs = f"s3://{s3_server.bucket(bucket + '-in')}/womd"
    s3_server.client.upload_file(str(womd_fixture_path), bucket + "-in", f"womd/{womd_fixture_path.name}")

    def make_preprocess(output: str) -> None:
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "kraken",
                "preprocess",
                "--input",
                f"{inputs}/*",
                "--output",
                output,
                "--config",
                "configs/featurize/default.toml",
                "--scenes-per-shard",
                "32",
                "--runner=FnApiRunner",
                "--direct_num_workers=1",
                *s3_server.args,
            ],
            cwd=repo_root,
            env=dict(os.environ, AWS_ENDPOINT_URL=s3_server.endpoint, CUDA_VISIBLE_DEVICES=""),
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert done.returncode == 0 and "preprocess: done" in done.stdout, done.stdout + done.stderr

    make_preprocess(f"s3://{bucket}/run")
    make_preprocess(str(tmp_path / "local"))
    assert s3_server.digest(f"s3://{bucket}/run") == local_digest(tmp_path / "local")
