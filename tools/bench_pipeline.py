"""Benchmark of the preprocessing pipeline end to end; prints markdown tables for docs/BENCHMARKS.md.

    .venv-etl/bin/python tools/bench_pipeline.py                    # 200 and 2000 scenes, 1 and 2 workers
    .venv-etl/bin/python tools/bench_pipeline.py --sizes 200 --workers 2 --profile 20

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
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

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
        subprocess.run([sys.executable, "-m", "kraken", "synth", "--out", str(out), "--files", str(files),
                        "--scenes-per-file", str(scenes // files), "--seed", "0"], check=True, cwd=REPO)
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


def run_pipeline(inputs: Path, workers: int, scenes_per_shard: int) -> dict:
    out = REPO / "data" / "bench" / f"out-{inputs.name}-w{workers}"
    shutil.rmtree(out, ignore_errors=True)
    mode = ["--direct_running_mode=multi_processing"] if workers > 1 else []
    cmd = [sys.executable, "-m", "pipelines.preprocess", "--input", str(inputs / "*"), "--output", str(out),
           "--scenes-per-shard", str(scenes_per_shard), "--runner=FnApiRunner", f"--direct_num_workers={workers}", *mode]
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    peaks: dict[int, tuple[int, str]] = {}

    def poll():
        while proc.poll() is None:
            for pid in _tree(proc.pid):
                got = _hwm_kib(pid)
                if got and got[0] >= peaks.get(pid, (0, ""))[0]:
                    peaks[pid] = got
            time.sleep(0.1)

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    stdout, _ = proc.communicate()
    seconds = time.perf_counter() - start
    thread.join()
    if proc.returncode:
        raise SystemExit(f"pipeline failed ({proc.returncode}):\n{stdout}")
    manifest = json.loads((out / "manifest.json").read_text())
    launcher = peaks.get(proc.pid, (0, ""))[0]
    worker_peaks = sorted((kib for pid, (kib, cmd) in peaks.items()
                           if "sdk_worker_main" in cmd and not cmd.startswith("/bin/sh")), reverse=True)
    shutil.rmtree(out, ignore_errors=True)
    return {"seconds": seconds, "scenes": manifest["totals"]["scenes_out"], "launcher_mib": launcher / 1024,
            "worker_mib": [k / 1024 for k in worker_peaks], "bytes_per_scene": manifest["totals"]["bytes_per_scene"]}


def profile(inputs: Path, n: int) -> dict:
    """Milliseconds per scene of each step, in this process, on the first n scenes."""
    import glob
    import tempfile

    from kraken.features import FeaturizeConfig, sample_from_scene
    from kraken.format import encode_members
    from kraken.format.zarr_store import write_zarr_shard
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.tfrecord import read_records
    from pipelines.stats import sample_stats
    from pipelines.write import TarShardWriter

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
        sample = sample_from_scene(scene, config, source=rec.path, record=rec.index, split="training")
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
        write_zarr_shard(f"{tmp}/x.zarr", (sample for sample, _ in encoded), {}, num_samples=len(encoded))
        t2 = time.perf_counter()
    times["tar"], times["zarr"] = t1 - t0, t2 - t1
    return {k: 1000 * v / len(records) for k, v in times.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[200, 2000])
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--scenes-per-file", type=int, default=100, help="input file size (WOMD: ~490)")
    parser.add_argument("--scenes-per-shard", type=int, default=128)
    parser.add_argument("--profile", type=int, default=50, help="scenes to profile in-process (0: skip)")
    args = parser.parse_args(argv)

    rows, results = [], {}
    load_before = os.getloadavg()[0]
    for size in args.sizes:
        inputs = synth_inputs(size, max(1, size // args.scenes_per_file))
        for workers in args.workers:
            r = run_pipeline(inputs, workers, args.scenes_per_shard)
            results[(size, workers)] = r
            workers_rss = ", ".join(f"{m:.0f}" for m in r["worker_mib"]) or "(in the launcher)"
            bps = ", ".join(f"{k} {v / 1024:.1f} KiB" for k, v in r["bytes_per_scene"].items())
            rows.append(f"| {size} | {workers} | {r['seconds']:.1f} | {r['scenes'] / r['seconds']:.1f} | "
                        f"{r['launcher_mib']:.0f} | {workers_rss} | {bps} |")
            print(rows[-1], file=sys.stderr, flush=True)

    print(f"Machine: {os.cpu_count()} cores, 1-minute load average {load_before:.1f} before and "
          f"{os.getloadavg()[0]:.1f} after the runs (other users' load shares the cores); inputs: synthetic WOMD, {args.scenes_per_file} scenes per file; "
          f"--scenes-per-shard {args.scenes_per_shard}; runner FnApiRunner.\n")
    print("| scenes | workers | wall s | scenes/s (end to end) | launcher peak RSS MiB | worker peak RSS MiB | bytes/scene |")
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
        print(f"\nFull WOMD ({total:,} scenes) on Dataflow, n2-standard-{MACHINE_VCPU} workers, from "
              f"{cpu_s * 1000:.1f} vCPU-ms per scene measured here ({w} workers), GCS reads not included\n")
        print("| workers | wall hours | vCPU hours | cost USD (vCPU + memory + disk) |")
        print("| --- | --- | --- | --- |")
        for n in (10, 50, 100, 250):
            hours = vcpu_h / (n * MACHINE_VCPU)
            cost = (vcpu_h * PRICE_VCPU_H + hours * n * MACHINE_GB * PRICE_GB_H
                    + hours * n * DISK_GB * PRICE_PD_GB_H)
            print(f"| {n} | {hours:.2f} | {vcpu_h:.1f} | {cost:.2f} |")
        print(f"\nNo shuffle of samples: only the shard tasks (a few hundred bytes each) cross workers. Prices: "
              f"vCPU ${PRICE_VCPU_H}/h, memory ${PRICE_GB_H}/GB-h, PD ${PRICE_PD_GB_H}/GB-h (list, us-central1).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
