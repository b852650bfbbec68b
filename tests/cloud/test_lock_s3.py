"""The run lock on an S3-compatible server: conditional create, refusal naming the holder, a dead
holder taken over (at once on this machine, after STALE_S elsewhere), one winner of two, heartbeat."""

from __future__ import annotations

import datetime
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time

import pytest

from tests.cloud.conftest import preprocess_argv

pytestmark = pytest.mark.etl

LOCK = ".kraken-run.lock"


@pytest.fixture
def store(s3_server):
    from pipelines.lock import S3Store

    return S3Store(s3_server.client)


def _lock_body(**fields) -> bytes:
    return (json.dumps(fields, sort_keys=True) + "\n").encode()


def _stamp(seconds_ago: float) -> str:
    then = datetime.datetime.now(datetime.UTC) - datetime.timedelta(seconds=seconds_ago)
    return then.isoformat(timespec="seconds")


def test_the_store_calls_are_conditional_on_the_server(store, bucket):
    url = f"s3://{bucket}/out/{LOCK}"
    first = store.create(url, b"one")
    assert first is not None
    assert store.create(url, b"two") is None  # If-None-Match: * on an existing key
    assert store.read(url) == (b"one", first)
    second = store.replace(url, b"three", first)
    assert second is not None and second != first
    assert store.replace(url, b"four", first) is None  # a takeover that lost: If-Match on a stale ETag
    assert store.delete(url, first) is False
    assert store.read(url) == (b"three", second)
    assert store.delete(url, second) is True
    assert store.read(url) is None
    assert store.replace(url, b"five", second) is None


def test_a_second_run_is_refused_naming_the_first_and_a_killed_holder_is_taken_over_at_once(
    s3_server, s3_inputs, s3_reference, bucket, repo_root, capsys
):
    from pipelines.preprocess import run

    output = f"s3://{bucket}/run"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\nfrom apache_beam.options.pipeline_options import PipelineOptions\n"
            "from pipelines.lock import output_lock\n"
            "with output_lock(sys.argv[1], PipelineOptions(sys.argv[2:])):\n    print('locked', flush=True)\n"
            "    time.sleep(600)\n",
            output,
            *s3_server.args,
        ],
        cwd=repo_root,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        capsys.readouterr()
        assert run(preprocess_argv(s3_inputs, output, s3_server)) == 2
        err = capsys.readouterr().err
        assert "being written by another run" in err and f"pid {holder.pid}" in err, err
        assert socket.gethostname() in err and "started 20" in err and f"{output}/{LOCK}" in err, err
        assert "kraken-output.json" not in s3_server.keys(output)  # refused before it claimed anything
    finally:
        os.killpg(holder.pid, signal.SIGKILL)
        holder.wait()
    assert LOCK in s3_server.keys(output)  # the object stays; its holder is gone
    assert run(preprocess_argv(s3_inputs, output, s3_server)) == 0
    err = capsys.readouterr().err
    assert f"took over the run lock of a dead run (pid {holder.pid} on host" in err, err
    assert s3_server.digest(output) == s3_reference  # the lock is removed at the end


@pytest.mark.parametrize("heartbeat_age_s, taken", [(30, False), (3600, True)])
def test_a_lock_from_another_machine_is_taken_over_only_once_its_heartbeat_is_stale(
    heartbeat_age_s, taken, s3_server, s3_inputs, s3_reference, bucket, capsys
):
    from pipelines.preprocess import run

    output = f"s3://{bucket}/run"
    s3_server.client.put_object(
        Bucket=bucket,
        Key=f"run/{LOCK}",
        Body=_lock_body(
            host="elsewhere",
            pid=4242,
            started=_stamp(7200),
            heartbeat=_stamp(heartbeat_age_s),
            boot_id="another-boot",
            pid_ns="pid:[1]",
            process_start=1,
            run="0" * 32,
            beat=7,
        ),
    )
    capsys.readouterr()
    rc = run(preprocess_argv(s3_inputs, output, s3_server))
    err = capsys.readouterr().err
    if not taken:
        assert rc == 2 and "pid 4242 on host elsewhere" in err and re.search(r"heartbeat \d+ s ago", err), err
        assert json.loads(s3_server.read(f"{output}/{LOCK}"))["host"] == "elsewhere"
        return
    assert rc == 0, err
    assert "took over the run lock of a dead run (pid 4242 on host elsewhere" in err and "s old (stale after" in err, (
        err
    )
    assert s3_server.digest(output) == s3_reference


def test_of_two_runs_taking_over_one_dead_lock_one_wins(store, bucket):
    from pipelines.lock import ObjectLock, OutputLocked

    url = f"s3://{bucket}/out/{LOCK}"
    store.create(url, _lock_body(host="elsewhere", pid=1, started=_stamp(9000), heartbeat=_stamp(9000)))
    dead = store.read(url)

    class Slow:
        """The store as the second run sees it: it read the dead lock before the first took it over."""

        def __init__(self):
            self.first = True

        def __getattr__(self, name):
            return getattr(store, name)

        def read(self, url):
            if self.first:
                self.first = False
                return dead
            return store.read(url)

    winner = ObjectLock(store, url, heartbeat_s=3600)
    info = winner.acquire()
    try:
        loser = ObjectLock(Slow(), url, heartbeat_s=3600)
        with pytest.raises(OutputLocked, match=f"pid {os.getpid()} on host"):
            loser.acquire()  # its takeover fails (If-Match on the ETag it read); then it sees the winner, alive
        assert loser.lost() is None and not loser._info.get("took_over")
        assert json.loads(store.read(url)[0])["run"] == info["run"]
    finally:
        assert winner.release() is None
    assert store.read(url) is None


def test_the_heartbeat_advances_and_a_lock_taken_over_meanwhile_is_reported_lost(store, bucket):
    from pipelines.lock import ObjectLock

    url = f"s3://{bucket}/out/{LOCK}"
    lock = ObjectLock(store, url, heartbeat_s=0.2)
    lock.acquire()
    beats = set()
    deadline = time.monotonic() + 30
    while len(beats) < 3 and time.monotonic() < deadline:
        beats.add(json.loads(store.read(url)[0])["beat"])
        time.sleep(0.05)
    assert len(beats) >= 3, beats
    body, token = store.read(url)
    assert store.replace(url, _lock_body(host="elsewhere", pid=1), token) is not None  # someone takes it over
    while lock.lost() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert "was taken over by another run" in (lock.release() or "")
    assert json.loads(store.read(url)[0])["host"] == "elsewhere"  # not deleted: it is not ours
