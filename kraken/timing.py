"""Helpers of the benchmark scripts in tools/ (they import only the package): timing, CPU time of
child processes, and the `kraken synth` and `pipelines.preprocess` runs they measure."""

from __future__ import annotations

import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["median_ms", "children_cpu_s", "synth_scenes", "timed_preprocess"]


def median_ms(fn, repeat: int, warmup: int = 1) -> float:
    """Median wall time of fn() in milliseconds over `repeat` calls, after `warmup` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def children_cpu_s() -> float:
    """CPU seconds (user + system) of the finished child processes and theirs: the launcher and
    its Beam workers. Steadier than wall time on a loaded machine."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def synth_scenes(out: Path, files: int, scenes_per_file: int, *options: str, cwd: Path, **run) -> None:
    """`python -m kraken synth` (seed 0 unless `options` name another) writing `files` TFRecords of
    `scenes_per_file` scenes each to `out`, run from the checkout `cwd`; `run`: more
    subprocess.run arguments (stdout=subprocess.DEVNULL, ...)."""
    seed = () if "--seed" in options else ("--seed", "0")
    cmd = [sys.executable, "-m", "kraken", "synth", "--out", str(out), "--files", str(files)]
    cmd += ["--scenes-per-file", str(scenes_per_file), *seed, *options]
    subprocess.run(cmd, check=True, cwd=cwd, **run)


def timed_preprocess(repo: Path, inputs: Path, out: Path, workers: int, *options: str) -> tuple[float, float]:
    """(wall s, CPU s of the launcher and its workers) of one quiet `python -m pipelines.preprocess`
    run of the checkout `repo` over every file in `inputs`, into a fresh `out`, on the direct
    runner with `workers` processes; `options`: more preprocess arguments."""
    shutil.rmtree(out, ignore_errors=True)
    mode = ["--direct_running_mode=multi_processing"] if workers > 1 else []
    cmd = [sys.executable, "-m", "pipelines.preprocess", "--input", str(inputs / "*"), "--output", str(out)]
    cmd += [f"--direct_num_workers={workers}", *mode, *options]
    before = children_cpu_s()
    start = time.perf_counter()
    subprocess.run(
        cmd,
        check=True,
        cwd=repo,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "CUDA_VISIBLE_DEVICES": ""},
    )
    return time.perf_counter() - start, children_cpu_s() - before
