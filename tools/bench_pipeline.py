"""Benchmark of the preprocessing pipeline end to end; prints markdown tables for docs/BENCHMARKS.md.

    .venv-etl/bin/python tools/bench_pipeline.py                    # 200 and 2000 scenes, 1 and 2 workers
    .venv-etl/bin/python tools/bench_pipeline.py --sizes 200 --workers 2 --profile 20
    .venv-etl/bin/python tools/bench_pipeline.py --scale-inputs data/bench/clones10k --workers 2 \
        --scenes-per-shard 256 --small-files 4 --kill-at 0.5          # scale: 10k realistic
    .venv-etl/bin/python tools/bench_pipeline.py --clone-from 'data/bench/small/*' --clone-files 100 \
        --scenes-per-file 1000 --scenes-per-shard 1000 --small-files 10 --workers 2 --inspect  # 100k small
    .venv-etl/bin/python tools/bench_pipeline.py --scale-inputs data/bench/small100k --workers 2 \
        --scenes-per-shard 1000 --small-files 10 --dask        # the same on a dask scheduler + 2 workers
    .venv-etl/bin/python tools/bench_pipeline.py --layouts 300 --rounds 2 --workers 2  # per byte layout

Measures, on synthetic WOMD scenes (kraken synth, seed 0, realistic size ~0.9 MB/scene):
- end-to-end wall time of `python -m pipelines.preprocess` (launcher start included) and the
  marginal rate (scenes between two sizes over the time between them: no fixed costs);
- bytes per scene per format, from the manifest;
- peak RSS of the launcher and of each worker process (VmHWM from /proc, polled);
- where the time of one scene goes, in-process (decode, featurize, encode, stats, tar, zarr);
- a cost table for all of WOMD (487k + 44k + 45k scenes) on N Dataflow workers from the measured
  per-scene CPU cost (prices are list prices; check yours).
Inputs are cached under data/bench/ (generation takes ~50 ms a scene).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from kraken.timing import children_cpu_s, synth_scenes

REPO = Path(__file__).resolve().parent.parent
WOMD_SCENES = {"training": 487_000, "validation": 44_000, "testing": 45_000}
# Dataflow batch list prices, us-central1 (https://cloud.google.com/dataflow/pricing), per hour.
PRICE_VCPU_H = 0.056
PRICE_GB_H = 0.003557
PRICE_PD_GB_H = 0.000054
MACHINE_VCPU, MACHINE_GB, DISK_GB = 4, 16, 50  # n2-standard-4, 50 GB persistent disk per worker


def synth_inputs(scenes: int, files: int) -> Path:
    out = REPO / "data" / "bench" / f"in-{scenes}"
    if len(list(out.glob("*.tfrecord-*"))) != files:
        shutil.rmtree(out, ignore_errors=True)
        synth_scenes(out, files, scenes // files, cwd=REPO)
    return out


def _tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        # Children are listed per thread: the runner starts its workers from a thread pool.
        for children in Path(f"/proc/{p}/task").glob("*/children"):
            try:
                todo += [int(c) for c in children.read_text().split()]
            except OSError:
                pass
    return out


def _hwm_kib(pid: int) -> tuple[int, str] | None:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return None
    for line in status.splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]), cmd
    return None


def _committed(out: Path) -> tuple[int, int | None]:
    """(shards committed, shards planned or None) of a running output."""
    try:
        done = sum(1 for n in os.listdir(out / "shards") if n.endswith(".summary.json"))
    except OSError:
        done = 0
    try:
        planned = json.loads((out / ".kraken-plan.json").read_text())["shards"]
    except (OSError, ValueError):
        planned = None
    return done, planned


def run_pipeline(
    inputs: Path,
    workers: int,
    scenes_per_shard: int,
    out: Path | None = None,
    keep: bool = False,
    kill_at: float | None = None,
    dask: DaskCluster | None = None,
) -> dict:
    """One `python -m pipelines.preprocess` run; with kill_at, SIGKILLs the whole run once that
    fraction of its shards is committed (the result then says how many). With `dask`, the run
    goes to that cluster, and the result has its scheduler's and workers' peaks too."""
    out = out or REPO / "data" / "bench" / f"out-{inputs.name}-w{workers}"
    if kill_at is None and not keep:
        shutil.rmtree(out, ignore_errors=True)
    if dask:
        runner = ["--runner=DaskRunner", f"--dask_client_address={dask.address}"]
    else:
        mode = ["--direct_running_mode=multi_processing"] if workers > 1 else []
        runner = ["--runner=FnApiRunner", f"--direct_num_workers={workers}", *mode]
    cmd = [
        sys.executable,
        "-m",
        "pipelines.preprocess",
        "--input",
        str(inputs / "*"),
        "--output",
        str(out),
        "--scenes-per-shard",
        str(scenes_per_shard),
        *runner,
    ]
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}
    start = time.perf_counter()
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True
    )
    peaks: dict[int, tuple[int, str]] = {}
    killed: list[int] = []

    def poll():
        while proc.poll() is None:
            for pid in _tree(proc.pid) + (dask.pids if dask else []):
                got = _hwm_kib(pid)
                if got and got[0] >= peaks.get(pid, (0, ""))[0]:
                    peaks[pid] = got
            if kill_at is not None and not killed:
                done, planned = _committed(out)
                if planned and done >= kill_at * planned:
                    os.killpg(proc.pid, 9)
                    killed.append(done)
            time.sleep(0.1)

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    stdout, _ = proc.communicate()
    seconds = time.perf_counter() - start
    thread.join()
    if killed:
        return {"seconds": seconds, "killed_after_shards": killed[0], "planned": _committed(out)[1]}
    if proc.returncode:
        raise SystemExit(f"pipeline failed ({proc.returncode}):\n{stdout}")
    manifest = json.loads((out / "manifest.json").read_text())
    launcher = peaks.get(proc.pid, (0, ""))[0]
    worker_peaks = sorted(
        (
            kib
            for pid, (kib, cmd) in peaks.items()
            if ("sdk_worker_main" in cmd or "pipelines.worker" in cmd) and not cmd.startswith("/bin/sh")
        ),
        reverse=True,
    )
    result = {
        "seconds": seconds,
        "scenes": manifest["totals"]["scenes_out"],
        "launcher_mib": launcher / 1024,
        "worker_mib": [k / 1024 for k in worker_peaks],
        "bytes_per_scene": manifest["totals"]["bytes_per_scene"],
        "bytes_on_disk": sum(f.stat().st_size for f in out.rglob("*") if f.is_file()),
        "skipped": int(re.search(r"(\d+) shards already complete", stdout).group(1)),
    }
    if dask:
        result["scheduler_mib"] = peaks.get(dask.pids[0], (0, ""))[0] / 1024
        result["worker_mib"] = sorted((peaks.get(pid, (0, ""))[0] / 1024 for pid in dask.pids[1:]), reverse=True)
    if not keep:
        shutil.rmtree(out, ignore_errors=True)
    return result


def _first_files(inputs: Path, count: int) -> Path:
    """A folder of symlinks to the first `count` input files (the RSS baseline's inputs)."""
    subset = REPO / "data" / "bench" / f"{inputs.name}-first{count}"
    shutil.rmtree(subset, ignore_errors=True)
    subset.mkdir(parents=True)
    for f in sorted(inputs.glob("*.tfrecord-*"))[:count]:
        (subset / f.name).symlink_to(f.resolve())
    return subset


class DaskCluster:
    """A `dask scheduler` and `workers` single-threaded `dask worker` processes on this machine,
    each its own process as on a real cluster (the README's set-up). A fresh cluster for each
    run: VmHWM is a lifetime peak."""

    def __init__(self, workers: int, profile: bool = True):
        import socket

        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        self.address = f"tcp://127.0.0.1:{port}"
        # profile=False: the workers' statistical profiler off, as the README advises (it keeps a
        # stack sample history of every task, growing for ~17 minutes of run).
        env = {**os.environ, **({} if profile else {"DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False"})}
        quiet = {
            "stdout": subprocess.DEVNULL,
            "stderr": subprocess.DEVNULL,
            "start_new_session": True,
            "cwd": REPO,
            "env": env,
        }
        self.procs = [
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
        self.procs += [
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "distributed.cli.dask_worker",
                    self.address,
                    "--nthreads",
                    "1",
                    "--no-nanny",
                    "--no-dashboard",
                ],
                **quiet,
            )
            for _ in range(workers)
        ]
        import distributed

        with distributed.Client(self.address, timeout=60) as client:
            client.wait_for_workers(workers, timeout=60)

    @property
    def pids(self) -> list[int]:
        """The scheduler's, then the workers'."""
        return [p.pid for p in self.procs]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for proc in self.procs:
            proc.kill()
            proc.wait()


def dask_peaks(inputs: Path, workers: int, scenes_per_shard: int, small_files: int, profile: bool) -> None:
    """The scale runs' peak RSS on a `dask scheduler` + `dask worker` cluster: the first
    `small_files` files, then all of them, each on a fresh cluster (workers profiling or not)."""
    load_before = os.getloadavg()[0]
    subset = _first_files(inputs, small_files)
    print("| run | scenes | wall s | scenes/s | launcher peak RSS MiB | scheduler peak RSS MiB | worker peak RSS MiB |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, folder in (("subset", subset), ("full", inputs)):
        with DaskCluster(workers, profile) as cluster:
            r = run_pipeline(
                folder, workers, scenes_per_shard, out=REPO / "data" / "bench" / f"out-{inputs.name}-dask", dask=cluster
            )
        print(
            f"| {name} | {r['scenes']} | {r['seconds']:.1f} | {r['scenes'] / r['seconds']:.1f} | "
            f"{r['launcher_mib']:.0f} | {r['scheduler_mib']:.0f} | {', '.join(f'{m:.0f}' for m in r['worker_mib'])} |",
            flush=True,
        )
    shutil.rmtree(subset)
    print(
        f"\nMachine: {os.cpu_count()} cores, 1-minute load average {load_before:.1f} before and "
        f"{os.getloadavg()[0]:.1f} after; DaskRunner on a dask scheduler + {workers} dask worker processes "
        f"(--nthreads 1 --no-nanny{'' if profile else ', profiler off'}), --scenes-per-shard {scenes_per_shard}."
    )


def clone_inputs(sources: str, files: int, scenes_per_file: int, seed: int) -> Path:
    """files x scenes_per_file clones (kraken synth --clone-from) of the scenarios in `sources`, cached."""
    out = REPO / "data" / "bench" / f"clones-{files}x{scenes_per_file}-s{seed}"
    if len(list(out.glob("*.tfrecord-*"))) != files:
        shutil.rmtree(out, ignore_errors=True)
        synth_scenes(out, files, scenes_per_file, "--clone-from", sources, "--seed", str(seed), cwd=REPO)
    return out


def _digest(root: Path) -> dict[str, str]:
    """relative path -> sha256 of every file (hidden ones excluded, like the tests' tree_digest)."""
    out = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = path.relative_to(root)
        if any(part.startswith(".") for part in rel.parts):
            continue
        h = hashlib.sha256()
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 22), b""):
                h.update(block)
        out[str(rel)] = h.hexdigest()
    return out


def _timed(cmd: list[str]) -> tuple[float, str]:
    seconds, out, _ = _timed_with_peak(cmd)
    return seconds, out


def _timed_with_peak(cmd: list[str]) -> tuple[float, str, float]:
    """Wall seconds, stdout and peak RSS (MiB, GNU time's %M) of one command."""
    with tempfile.NamedTemporaryFile("r") as peak:
        start = time.perf_counter()
        done = subprocess.run(
            ["/usr/bin/time", "-q", "-f", "%M", "-o", peak.name, *cmd], cwd=REPO, capture_output=True, text=True
        )
        seconds = time.perf_counter() - start
        if done.returncode:
            raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stdout}{done.stderr}")
        return seconds, done.stdout, int(peak.read().split()[-1]) / 1024


_EPOCH = """
import sys, time
from kraken.data import ShardStream
start = time.perf_counter()
n = sum(1 for _ in ShardStream(sys.argv[1], shuffle_buffer=0))
print(n, time.perf_counter() - start)
"""


def scale(inputs: Path, workers: int, scenes_per_shard: int, small_files: int, kill_at: float, inspect: bool) -> None:
    """The scale runs: a subset run (RSS baseline), the full run, a run SIGKILLed at
    kill_at and its resume (bytes compared), and optionally inspect / ShardStream timings."""
    load_before = os.getloadavg()[0]
    rows = []
    if small_files:
        subset = _first_files(inputs, small_files)
        subset_out = REPO / "data" / "bench" / f"out-{inputs.name}-first{small_files}"
        shutil.rmtree(subset_out, ignore_errors=True)
        r = run_pipeline(subset, workers, scenes_per_shard, out=subset_out, keep=True)
        rows.append(("subset", r))
        shutil.rmtree(subset)
    full_out = REPO / "data" / "bench" / f"out-{inputs.name}-full"
    shutil.rmtree(full_out, ignore_errors=True)
    r = run_pipeline(inputs, workers, scenes_per_shard, out=full_out, keep=True)
    rows.append(("full", r))
    print("| run | scenes | wall s | scenes/s | launcher peak RSS MiB | worker peak RSS MiB | bytes on disk |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, r in rows:
        print(
            f"| {name} | {r['scenes']} | {r['seconds']:.1f} | {r['scenes'] / r['seconds']:.1f} | {r['launcher_mib']:.0f} | "
            f"{', '.join(f'{m:.0f}' for m in r['worker_mib'])} | {r['bytes_on_disk'] / 1e6:.1f} MB |",
            flush=True,
        )
    manifest_kb = (full_out / "manifest.json").stat().st_size / 1024
    stats_kb = (full_out / "stats.json").stat().st_size / 1024
    print(f"\nmanifest.json {manifest_kb:.0f} KiB, stats.json {stats_kb:.0f} KiB", flush=True)

    resumed_out = REPO / "data" / "bench" / f"out-{inputs.name}-resumed"
    shutil.rmtree(resumed_out, ignore_errors=True)
    k = run_pipeline(inputs, workers, scenes_per_shard, out=resumed_out, kill_at=kill_at)
    again = run_pipeline(inputs, workers, scenes_per_shard, out=resumed_out, keep=True)
    mine, theirs = _digest(resumed_out), _digest(full_out)
    differ = sorted(p for p in set(mine) | set(theirs) if mine.get(p) != theirs.get(p))
    print(
        f"\nSIGKILL after {k['seconds']:.1f} s with {k['killed_after_shards']} of {k['planned']} shards committed; "
        f"the rerun skipped {again['skipped']} shards, took {again['seconds']:.1f} s, and its output is "
        f"{'byte-identical to' if not differ else 'DIFFERENT from'} the uninterrupted run's ({len(mine)} files"
        f"{'; differing: ' + ', '.join(differ[:5]) if differ else ''}; commit nothing between the runs: the "
        "manifest records `git describe`)",
        flush=True,
    )
    shutil.rmtree(resumed_out, ignore_errors=True)

    if inspect:
        manifest = json.loads((full_out / "manifest.json").read_text())
        sid = json.loads((full_out / "shards" / f"{manifest['shards'][-1]['name']}.summary.json").read_text())["keys"][
            -1
        ]
        kraken = [sys.executable, "-m", "kraken", "inspect"]
        t_ls, _ = _timed([*kraken, "ls", str(full_out)])
        t_show, _ = _timed([*kraken, "show", str(full_out), sid])
        t_val, text, val_mib = _timed_with_peak([*kraken, "validate", str(full_out)])
        print(
            f"\nkraken inspect: ls {t_ls:.2f} s, show (last scene) {t_show:.2f} s, validate {t_val:.1f} s "
            f"({manifest['totals']['scenes_out'] / t_val:.0f} scenes/s, peak RSS {val_mib:.0f} MiB); validate says: "
            f"{text.strip().splitlines()[-1] if text.strip() else '-'}",
            flush=True,
        )
        if small_files:  # validate streams: its memory should not grow with the output
            t_sub, _, sub_mib = _timed_with_peak([*kraken, "validate", str(subset_out)])
            print(f"validate of the subset output: {t_sub:.1f} s, peak RSS {sub_mib:.0f} MiB", flush=True)
        train_py = REPO / ".venv-train" / "bin" / "python"
        if train_py.exists():
            t, out = _timed([str(train_py), "-c", _EPOCH, str(full_out / "manifest.json")])
            n, inner = out.split()
            print(
                f"ShardStream epoch: {n} scenes in {float(inner):.1f} s ({int(n) / float(inner):.0f} scenes/s; "
                f"{t:.1f} s with start-up)",
                flush=True,
            )
    shutil.rmtree(full_out, ignore_errors=True)
    if small_files:
        shutil.rmtree(subset_out, ignore_errors=True)
    print(
        f"\nMachine: {os.cpu_count()} cores, 1-minute load average {load_before:.1f} before and "
        f"{os.getloadavg()[0]:.1f} after (shared with other users' jobs); runner FnApiRunner, {workers} workers, "
        f"--scenes-per-shard {scenes_per_shard}."
    )


def plan_peak(inputs: Path, workers: int, scenes_per_shard: int, repeats: int) -> None:
    """The launcher's peak RSS of runs that only plan and write the manifest: reruns into an
    output whose every shard is complete. On the local runner the planner's per-record data
    (each file's framing) passes through the launcher, and this is where its cost shows: a
    full run's launcher peak is reached there."""
    out = REPO / "data" / "bench" / f"out-{inputs.name}-plan"
    shutil.rmtree(out, ignore_errors=True)
    built = run_pipeline(inputs, workers, scenes_per_shard, out=out, keep=True)
    print(
        f"built {built['scenes']} scenes in {built['seconds']:.1f} s, launcher peak {built['launcher_mib']:.0f} MiB",
        flush=True,
    )
    for _ in range(repeats):
        r = run_pipeline(inputs, workers, scenes_per_shard, out=out, keep=True)
        print(
            f"rerun, every shard complete: {r['seconds']:.1f} s, launcher peak {r['launcher_mib']:.0f} MiB", flush=True
        )
    shutil.rmtree(out, ignore_errors=True)


def bad_records(count: int, workers: int) -> None:
    """An input of `count` bad records (TFRecord framing right, the data no protobuf), 1,000 a
    file: every one becomes a dead letter. Prints the run's peak RSS: what the bookkeeping of
    bad records costs the launcher and the worker that writes dead_letter.jsonl."""
    from kraken.womd.tfrecord import write_records

    inputs = REPO / "data" / "bench" / f"bad-{count}"
    shutil.rmtree(inputs, ignore_errors=True)
    inputs.mkdir(parents=True)
    for f in range(-(-count // 1000)):
        write_records(
            str(inputs / f"junk.tfrecord-{f:05d}"),
            [b"\xff\xff\xff\xff not a scenario %d" % r for r in range(f * 1000, min(count, (f + 1) * 1000))],
        )
    r = run_pipeline(inputs, workers, 1000)
    shutil.rmtree(inputs, ignore_errors=True)
    print(
        f"{count} bad records, {workers} workers: {r['seconds']:.1f} s, launcher peak {r['launcher_mib']:.0f} MiB, "
        f"workers {', '.join(f'{m:.0f}' for m in r['worker_mib'])} MiB"
    )


def scan_cost(inputs: Path, repeats: int = 3) -> None:
    """The planner's framing scan with the scenario-id walk, against the scan alone and against
    reading every record whole to take its id (the naive way), interleaved A/B/C."""
    import pipelines.read as read
    from kraken.womd import records
    from kraken.womd.tfrecord import read_records

    files = read.match_inputs([str(inputs / "*.tfrecord-*")])
    walk = records.peek_scenario_id_at

    def with_ids():
        return sum(len(read.scan_framing(f)[0].scenario_ids()) for f in files)

    def framing_only():
        records.peek_scenario_id_at = lambda raw, start, length: None
        try:
            return sum(read.scan_framing(f)[0].slots for f in files)
        finally:
            records.peek_scenario_id_at = walk

    def whole_records():
        return sum(1 for f in files for rec in read_records(f.path, verify=False) if records.peek_scenario_id(rec.data))

    times = {"framing only": [], "framing + id walk (the planner)": [], "whole records + id": []}
    for _ in range(repeats):
        for name, fn in zip(times, (framing_only, with_ids, whole_records)):
            start = time.perf_counter()
            n = fn()
            times[name].append(time.perf_counter() - start)
    base = min(times["framing + id walk (the planner)"])
    print(
        f"\nPlanner scan of {n} records in {len(files)} files ({sum(f.size for f in files) / 1e9:.2f} GB, page cache "
        f"warm), best of {repeats}, interleaved\n"
    )
    print("| scan | seconds | records/s | ratio to the planner |")
    print("| --- | --- | --- | --- |")
    for name, ts in times.items():
        print(f"| {name} | {min(ts):.2f} | {n / min(ts):,.0f} | {min(ts) / base:.2f} |")


def profile(inputs: Path, n: int) -> dict:
    """Milliseconds per scene of each step, in this process, on the first n scenes."""
    import glob

    from kraken.features import FeaturizeConfig, sample_from_scene
    from kraken.format import encode_members
    from kraken.format.tar import TarShardWriter
    from kraken.format.zarr_store import write_zarr_shard
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.tfrecord import read_records
    from pipelines.stats import sample_stats

    config = FeaturizeConfig()
    times = dict.fromkeys(("read", "decode", "featurize", "encode", "stats", "tar", "zarr"), 0.0)
    encoded = []
    t = time.perf_counter()
    records = []
    for path in sorted(glob.glob(str(inputs / "*"))):
        for rec in read_records(path):
            records.append(rec)
            if len(records) == n:
                break
        if len(records) == n:
            break
    times["read"] = time.perf_counter() - t
    for rec in records:
        t0 = time.perf_counter()
        scene = scene_from_scenario_bytes(rec.data)
        t1 = time.perf_counter()
        sample = sample_from_scene(scene, config, source=rec.path, record=rec.index, split="training").sparse()
        t2 = time.perf_counter()
        members = encode_members(sample)
        t3 = time.perf_counter()
        sample_stats(sample, members)
        t4 = time.perf_counter()
        times["decode"] += t1 - t0
        times["featurize"] += t2 - t1
        times["encode"] += t3 - t2
        times["stats"] += t4 - t3
        encoded.append((sample, members))
    import zarr  # noqa: F401  (imported once per worker, not a per-scene cost)

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        with TarShardWriter(f"{tmp}/x.tar") as tar:
            for sample, members in encoded:
                tar.write(sample.scenario_id, members)
        t1 = time.perf_counter()
        write_zarr_shard(f"{tmp}/x.zarr", (sample for sample, _ in encoded), {})
        t2 = time.perf_counter()
    times["tar"], times["zarr"] = t1 - t0, t2 - t1
    return {k: 1000 * v / len(records) for k, v in times.items()}


def bench_pipeline_layouts(scenes: int, workers: int, rounds: int) -> None:
    """Whole-pipeline scenes/s on the same synthetic scenes in each layout."""
    from kraken.womd.encode import LAYOUTS

    inputs = {}
    files = max(1, scenes // 100)
    for layout in LAYOUTS:
        out = REPO / "data" / "bench" / f"layout-{layout}-{scenes}"
        if len(list(out.glob("*.tfrecord-*"))) != files:
            synth_scenes(out, files, scenes // files, "--layout", layout, cwd=REPO)
        inputs[layout] = out
    load_before = os.getloadavg()[0]
    rates = {layout: [] for layout in LAYOUTS}
    cpu = {layout: [] for layout in LAYOUTS}  # CPU ms a scene, all processes of the run
    for _ in range(rounds):
        for layout in LAYOUTS:
            before = children_cpu_s()
            r = run_pipeline(inputs[layout], workers, 128)
            rates[layout].append(r["scenes"] / r["seconds"])
            cpu[layout].append((children_cpu_s() - before) / r["scenes"] * 1e3)
            print(f"  {layout}: {r['scenes']} scenes in {r['seconds']:.1f} s", file=sys.stderr, flush=True)
    print(
        f"\nPipeline end to end, {scenes} synthetic scenes per layout, {workers} workers, FnApiRunner, "
        f"layouts interleaved {rounds}x; load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after\n"
    )
    print(
        "| layout | input bytes | scenes/s (each run) | best | best / ascending best "
        "| CPU ms a scene (each run) | ascending best / best (CPU) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    best_asc, cpu_asc = max(rates["ascending"]), min(cpu["ascending"])
    for layout in LAYOUTS:
        size = sum(f.stat().st_size for f in inputs[layout].glob("*.tfrecord-*"))
        runs = ", ".join(f"{r:.1f}" for r in rates[layout])
        cpus = ", ".join(f"{c:.0f}" for c in cpu[layout])
        print(
            f"| {layout} | {size:,} | {runs} | {max(rates[layout]):.1f} | {max(rates[layout]) / best_asc:.3f} "
            f"| {cpus} | {cpu_asc / min(cpu[layout]):.3f} |"
        )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[200, 2000])
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--scenes-per-file", type=int, default=100, help="input file size (WOMD: ~490)")
    parser.add_argument("--scenes-per-shard", type=int, default=128)
    parser.add_argument("--profile", type=int, default=50, help="scenes to profile in-process (0: skip)")
    parser.add_argument(
        "--layouts",
        type=int,
        default=0,
        metavar="N",
        help="only the layout comparison: N synthetic scenes in each byte layout, "
        "interleaved --rounds times, scenes/s and CPU ms a scene",
    )
    parser.add_argument("--rounds", type=int, default=2, help="runs per layout (--layouts)")
    scale_args = parser.add_argument_group("scale runs")
    scale_args.add_argument("--scale-inputs", type=Path, help="run the scale benchmark on this folder's files")
    scale_args.add_argument("--clone-from", help="make the scale inputs: clones of these files' scenarios")
    scale_args.add_argument("--clone-files", type=int, default=40)
    scale_args.add_argument("--clone-seed", type=int, default=1)
    scale_args.add_argument("--small-files", type=int, default=0, help="also run on the first K files (RSS baseline)")
    scale_args.add_argument("--kill-at", type=float, default=0.5, help="SIGKILL the second run at this fraction")
    scale_args.add_argument("--inspect", action="store_true", help="time kraken inspect and a ShardStream epoch")
    scale_args.add_argument("--scan-only", action="store_true", help="only time the planner's scan of the inputs")
    scale_args.add_argument(
        "--bad-records",
        type=int,
        default=0,
        metavar="N",
        help="only a run on N bad records (every one a dead letter): peak RSS",
    )
    scale_args.add_argument(
        "--dask",
        action="store_true",
        help="only peak RSS of the subset and full runs on a dask scheduler + dask worker cluster",
    )
    scale_args.add_argument(
        "--dask-profile",
        choices=("on", "off"),
        default="off",
        help="--dask: the workers' statistical profiler (dask's default: on)",
    )
    scale_args.add_argument(
        "--plan-peak",
        type=int,
        default=0,
        metavar="N",
        help="only the launcher's peak RSS of N reruns into a finished output (planning and "
        "manifest; it builds the output first)",
    )
    args = parser.parse_args(argv)
    if args.layouts:
        bench_pipeline_layouts(args.layouts, max(args.workers), args.rounds)
        return 0
    if args.scan_only:
        scan_cost(args.scale_inputs)
        return 0
    if args.bad_records:
        bad_records(args.bad_records, max(args.workers))
        return 0
    if args.dask:
        dask_peaks(
            args.scale_inputs, max(args.workers), args.scenes_per_shard, args.small_files, args.dask_profile == "on"
        )
        return 0
    if args.plan_peak:
        plan_peak(args.scale_inputs, max(args.workers), args.scenes_per_shard, args.plan_peak)
        return 0
    if args.clone_from or args.scale_inputs:
        inputs = args.scale_inputs or clone_inputs(
            args.clone_from, args.clone_files, args.scenes_per_file, args.clone_seed
        )
        scale(inputs, max(args.workers), args.scenes_per_shard, args.small_files, args.kill_at, args.inspect)
        return 0

    rows, results = [], {}
    load_before = os.getloadavg()[0]
    for size in args.sizes:
        inputs = synth_inputs(size, max(1, size // args.scenes_per_file))
        for workers in args.workers:
            r = run_pipeline(inputs, workers, args.scenes_per_shard)
            results[(size, workers)] = r
            workers_rss = ", ".join(f"{m:.0f}" for m in r["worker_mib"]) or "(in the launcher)"
            bps = ", ".join(f"{k} {v / 1024:.1f} KiB" for k, v in r["bytes_per_scene"].items())
            rows.append(
                f"| {size} | {workers} | {r['seconds']:.1f} | {r['scenes'] / r['seconds']:.1f} | "
                f"{r['launcher_mib']:.0f} | {workers_rss} | {bps} |"
            )
            print(rows[-1], file=sys.stderr, flush=True)

    print(
        f"Machine: {os.cpu_count()} cores, 1-minute load average {load_before:.1f} before and "
        f"{os.getloadavg()[0]:.1f} after the runs (other users' load shares the cores); inputs: synthetic WOMD, {args.scenes_per_file} scenes per file; "
        f"--scenes-per-shard {args.scenes_per_shard}; runner FnApiRunner.\n"
    )
    print(
        "| scenes | workers | wall s | scenes/s (end to end) | launcher peak RSS MiB | worker peak RSS MiB | bytes/scene |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    print("\n".join(rows))
    marginal = {}
    if len(args.sizes) >= 2:
        lo, hi = min(args.sizes), max(args.sizes)
        print("\nMarginal rate (fixed start-up costs removed): (scenes_hi - scenes_lo) / (wall_hi - wall_lo)\n")
        print("| workers | scenes/s | CPU ms per scene (workers x wall / scenes) |")
        print("| --- | --- | --- |")
        for w in args.workers:
            dt = results[(hi, w)]["seconds"] - results[(lo, w)]["seconds"]
            rate = (hi - lo) / dt if dt > 0 else float("nan")
            marginal[w] = rate
            print(f"| {w} | {rate:.1f} | {1000 * w / rate:.1f} |")

    if args.profile:
        inputs = synth_inputs(min(args.sizes), max(1, min(args.sizes) // args.scenes_per_file))
        prof = profile(inputs, args.profile)
        print(f"\nWhere one scene's time goes (in-process, {args.profile} scenes, ms per scene)\n")
        print("| " + " | ".join(prof) + " | total |")
        print("| " + " | ".join("---" for _ in range(len(prof) + 1)) + " |")
        print("| " + " | ".join(f"{v:.2f}" for v in prof.values()) + f" | {sum(prof.values()):.2f} |")

    if marginal:
        w = max(marginal)
        cpu_s = w / marginal[w]  # vCPU-seconds per scene, measured
        total = sum(WOMD_SCENES.values())
        vcpu_h = total * cpu_s / 3600
        print(
            f"\nFull WOMD ({total:,} scenes) on Dataflow, n2-standard-{MACHINE_VCPU} workers, from "
            f"{cpu_s * 1000:.1f} vCPU-ms per scene measured here ({w} workers), GCS reads not included\n"
        )
        print("| workers | wall hours | vCPU hours | cost USD (vCPU + memory + disk) |")
        print("| --- | --- | --- | --- |")
        for n in (10, 50, 100, 250):
            hours = vcpu_h / (n * MACHINE_VCPU)
            cost = vcpu_h * PRICE_VCPU_H + hours * n * MACHINE_GB * PRICE_GB_H + hours * n * DISK_GB * PRICE_PD_GB_H
            print(f"| {n} | {hours:.2f} | {vcpu_h:.1f} | {cost:.2f} |")
        print(
            f"\nNo shuffle of samples: only the shard tasks (a few hundred bytes each) cross workers. Prices: "
            f"vCPU ${PRICE_VCPU_H}/h, memory ${PRICE_GB_H}/GB-h, PD ${PRICE_PD_GB_H}/GB-h (list, us-central1)."
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
