"""Faults during a run: a second writer, a killed holder, a worker killed mid-shard (local
FnApiRunner and a separate dask cluster), an output that is full or unwritable. Each ends in
the bytes of an undisturbed run, at once or after a rerun, and a failure names its cause."""

from __future__ import annotations

import json
import os
import resource
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.pipelines.conftest import SCENES_PER_SHARD, hooked_env, run_preprocess, tree_digest

pytestmark = [pytest.mark.etl, pytest.mark.slow]


def _command(inputs, out, *extra) -> list[str]:
    return [
        sys.executable,
        "-m",
        "pipelines.preprocess",
        "--input",
        str(inputs),
        "--output",
        str(out),
        "--scenes-per-shard",
        str(SCENES_PER_SHARD),
        *extra,
    ]


def _launch(args, env, log: Path, repo_root, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        args, cwd=repo_root, env=env, start_new_session=True, stdout=log.open("w"), stderr=subprocess.STDOUT, **kwargs
    )


def _wait(condition, proc: subprocess.Popen | None, what: str, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert proc is None or proc.poll() is None, f"the run ended before {what}"
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _mid_shard(out: Path):
    """A shard is committed and another is being written (its staging folder exists)."""
    shards = out / "shards"

    def check() -> bool:
        staging = shards / ".staging"
        return (
            shards.is_dir()
            and any(p.name.endswith(".summary.json") for p in shards.iterdir())
            and staging.is_dir()
            and any(staging.iterdir())
        )

    return check


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def _rerun_quietly(synth_inputs, out, repo_root, tmp_path, reference) -> None:
    """The plain command (not a TTY): our lines only, no Beam warnings; then the reference's bytes."""
    done = subprocess.run(
        _command(synth_inputs / "*", out, "--direct_num_workers=2", "--direct_running_mode=multi_processing"),
        cwd=repo_root,
        env=hooked_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stderr == "", done.stderr
    assert all(line.startswith(("preprocess:", "  ")) for line in done.stdout.splitlines()), done.stdout
    assert tree_digest(out) == tree_digest(reference)


def test_a_second_run_is_refused_naming_the_first_and_a_killed_holder_does_not_block(
    synth_inputs, reference, tmp_path, repo_root, capsys
):
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\nfrom pipelines.lock import output_lock\n"
            "with output_lock(sys.argv[1]):\n    print('locked', flush=True)\n    time.sleep(600)\n",
            str(out),
        ],
        cwd=repo_root,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        capsys.readouterr()
        assert run_preprocess(synth_inputs / "*", out) == 2
        err = capsys.readouterr().err
        assert "being written by another run" in err and f"pid {holder.pid}" in err
        assert socket.gethostname() in err and "started 20" in err and str(out) in err
    finally:
        _stop(holder)  # SIGKILL: the lock file stays, the lock does not
    assert (out / ".kraken-run.lock").exists()
    assert run_preprocess(synth_inputs / "*", out) == 0
    assert tree_digest(out) == tree_digest(reference) and not (out / ".kraken-run.lock").exists()


def test_a_local_worker_killed_mid_shard_stops_the_run_clearly_and_the_rerun_matches(
    synth_inputs, reference, tmp_path, repo_root
):
    out = tmp_path / "out"
    log = tmp_path / "run.log"
    proc = _launch(
        _command(synth_inputs / "*", out, "--direct_num_workers=2", "--direct_running_mode=multi_processing"),
        hooked_env(tmp_path, slow_s=1.0),
        log,
        repo_root,
    )
    try:
        _wait(_mid_shard(out), proc, "a shard was being written")
        shells = _children(proc.pid)
        workers = [w for s in shells for w in _children(s)]  # sh -c "python -m pipelines.worker"
        assert len(workers) == 2, (shells, workers)
        os.kill(workers[0], signal.SIGKILL)
        rc = proc.wait(timeout=120)
    finally:
        _stop(proc)
    text = log.read_text()
    if rc != 0:  # Beam's FnApiRunner does not retry a bundle whose worker died: a clear stop
        assert rc == 1 and "preprocess: failed: a worker process ended in the middle of a shard" in text, text
        assert not (out / "manifest.json").exists()
    _rerun_quietly(synth_inputs, out, repo_root, tmp_path, reference)


def test_a_dask_worker_killed_mid_shard_gives_the_same_bytes(synth_inputs, reference, tmp_path, repo_root):
    pytest.importorskip("distributed", minversion="2024.4.2", reason="Beam's DaskRunner needs it")
    import distributed

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    env = hooked_env(tmp_path, slow_s=1.0)
    quiet = {
        "stdout": subprocess.DEVNULL,
        "stderr": subprocess.DEVNULL,
        "start_new_session": True,
        "env": env,
        "cwd": repo_root,
    }
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "distributed.cli.dask_scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--no-dashboard",
            ],
            **quiet,
        )
    ]
    try:
        procs += [
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "distributed.cli.dask_worker",
                    address,
                    "--nthreads",
                    "1",
                    "--no-nanny",
                    "--no-dashboard",
                ],
                **quiet,
            )
            for _ in range(2)
        ]
        with distributed.Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=60)
        out = tmp_path / "out"
        log = tmp_path / "run.log"
        run = _launch(
            _command(synth_inputs / "*", out, "--runner=DaskRunner", f"--dask_client_address={address}"),
            env,
            log,
            repo_root,
        )
        procs.append(run)
        _wait(_mid_shard(out), run, "a shard was being written")
        os.kill(procs[1].pid, signal.SIGKILL)
        rc = run.wait(timeout=180)
        text = log.read_text()
        if rc != 0:
            assert rc == 1 and "preprocess: failed:" in text, text
            with distributed.Client(address, timeout=60):
                pass
            assert (
                run_preprocess(
                    synth_inputs / "*", out, "--runner=DaskRunner", f"--dask_client_address={address}", workers=1
                )
                == 0
            )
        assert tree_digest(out) == tree_digest(reference), text
    finally:
        for proc in procs:
            _stop(proc)


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    return done.returncode == 0


def _assert_nothing_half_committed(out: Path) -> None:
    """Every shard file with its final name belongs to a committed shard; no stray temporaries
    but the hidden staging folders of shards that were being built when the run stopped (a
    worker torn down with the failed run cannot clean up; the next run removes them)."""
    shards = out / "shards"
    committed = {p.name[: -len(".summary.json")] for p in shards.glob("*.summary.json")}
    for path in shards.iterdir():
        if path.name == ".staging":
            for staged in path.iterdir():
                assert staged.is_dir() and staged.name.split("-")[0] == "training", staged
            continue
        assert not path.name.startswith("."), path
        assert path.name.split(".")[0] in committed, f"{path.name} carries its final name without a summary"
    assert not (out / "manifest.json").exists()


@pytest.mark.parametrize("how", ["tmpfs", "ulimit"])
def test_a_full_output_fails_naming_the_path_and_the_rerun_matches(how, synth_inputs, reference, tmp_path, repo_root):
    """A small tmpfs (needs the right to mount; skipped without it) or `ulimit -f` (any user)."""
    mount = tmp_path / "mnt"
    if how == "tmpfs":
        if not _mount_tmpfs(mount, "200k"):
            pytest.skip("cannot mount a tmpfs here (needs CAP_SYS_ADMIN)")
        out = mount / "out"
    else:
        out = tmp_path / "out"
    limit = 48 * 1024  # bytes per file: every shard's tar is larger
    try:
        done = subprocess.run(
            _command(synth_inputs / "*", out, "--direct_num_workers=2", "--direct_running_mode=multi_processing"),
            cwd=repo_root,
            env=hooked_env(tmp_path),
            capture_output=True,
            text=True,
            timeout=300,
            preexec_fn=(lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))) if how == "ulimit" else None,
        )
        assert done.returncode == 1, done.stdout + done.stderr
        (line,) = [x for x in done.stderr.splitlines() if x.startswith("preprocess: failed:")]
        reason = "No space left on device" if how == "tmpfs" else "File too large"
        assert reason in line and f"{out}/shards" in line, line
        assert "Traceback" not in done.stderr
        _assert_nothing_half_committed(out)
        if how == "tmpfs":
            subprocess.run(["mount", "-o", "remount,size=64m", str(mount)], check=True)
        assert run_preprocess(synth_inputs / "*", out) == 0
        assert tree_digest(out) == tree_digest(reference)
        assert not (out / "shards" / ".staging").exists() or not any((out / "shards" / ".staging").iterdir())
    finally:
        if how == "tmpfs":
            subprocess.run(["umount", str(mount)], check=False)


def test_an_unwritable_output_is_refused_naming_it_and_the_rerun_matches(synth_inputs, reference, tmp_path, capsys):
    """Read-only: a read-only tmpfs when this user may mount (root ignores file modes), else chmod."""
    place = tmp_path / "place"
    mounted = os.geteuid() == 0 and _mount_tmpfs(place, "64m")
    if os.geteuid() == 0 and not mounted:
        pytest.skip("root ignores file modes and cannot mount a read-only file system here")
    out = place / "out"
    try:
        if mounted:
            subprocess.run(["mount", "-o", "remount,ro", str(place)], check=True)
        else:
            place.mkdir()
            place.chmod(0o555)
        capsys.readouterr()
        assert run_preprocess(synth_inputs / "*", out) == 2
        err = capsys.readouterr().err
        assert str(out) in err and ("Read-only file system" in err or "Permission denied" in err), err
        if mounted:
            subprocess.run(["mount", "-o", "remount,rw", str(place)], check=True)
        else:
            place.chmod(0o755)
        assert run_preprocess(synth_inputs / "*", out) == 0
        assert tree_digest(out) == tree_digest(reference)
    finally:
        if mounted:
            subprocess.run(["umount", str(place)], check=False)


def test_progress_counts_the_committed_shards(tmp_path):
    import io

    from pipelines.progress import Progress, plan_path

    out = tmp_path / "out"
    (out / "shards").mkdir(parents=True)
    stream = io.StringIO()
    progress = Progress(str(out), "training", stream)
    with progress:
        assert progress._poll().startswith("preprocess: planning")
        Path(plan_path(str(out))).write_text(json.dumps({"shards": 4, "records": 10, "already_complete": 0}))
        for i, (scenes, dead) in enumerate([(3, 0), (2, 1)]):
            (out / "shards" / f"training-{i:06d}.summary.json").write_text(
                json.dumps({"scenes": scenes, "dead_letter": [{}] * dead})
            )
        line = progress._poll()
    assert line.startswith("preprocess: shards 2/4, scenes 5 (1 dead letters), ") and "scenes/s, ETA " in line
    assert stream.getvalue() == ""  # not a terminal: a line only every LOG_INTERVAL_S seconds
