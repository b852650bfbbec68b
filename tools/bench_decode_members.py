"""Benchmark: kraken.format.decode_members per sample, this checkout against an older one.

Usage (train environment):
  git worktree add /tmp/before df7db95 && \\
  OMP_NUM_THREADS=1 .venv-train/bin/python tools/bench_decode_members.py --before /tmp/before

Each checkout featurizes the same --scenes synthetic scenes (seed 0), encodes them with its own
contract, and times decode_members on them in memory: every member (sparse rasters), rasters
only and vectors only. Process time, best of --repeat; the checkouts run in turn, twice, in
their own processes (so each imports its own kraken).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

MEASURE = """
import sys, time, timeit
from kraken.features import sample_from_scene
from kraken.format import decode_members, encode_members
from kraken.synth import generate_scene
scenes, repeat = int(sys.argv[1]), int(sys.argv[2])
members = [encode_members(sample_from_scene(generate_scene(0, "training", 0, i))) for i in range(scenes)]
def per(kw):
    run = lambda: [decode_members(m, **kw) for m in members]
    return min(timeit.Timer(run, timer=time.process_time).repeat(number=10, repeat=repeat)) / 10 / scenes * 1e3
print(f"{per(dict(sparse=True)):.3f} {per(dict(sparse=True, contents=('rasters',))):.3f} "
      f"{per(dict(contents=('vectors',))):.3f}")
"""


def measure(repo: Path, scenes: int, repeat: int) -> list[float]:
    done = subprocess.run(
        [sys.executable, "-c", MEASURE, str(scenes), str(repeat)],
        cwd=repo,
        check=True,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(repo), "OMP_NUM_THREADS": "1"},
    )
    return [float(v) for v in done.stdout.split()]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, required=True, help="a checkout of older code")
    parser.add_argument("--scenes", type=int, default=16)
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args(argv)
    here = Path(__file__).resolve().parents[1]
    print("| checkout | every member (sparse) | rasters only | vectors only |")
    print("| --- | --- | --- | --- |")
    for _ in range(2):
        for name, repo in (("this", here), (f"before ({args.before.name})", args.before.resolve())):
            figures = measure(repo, args.scenes, args.repeat)
            print(f"| {name} | " + " | ".join(f"{v:.3f} ms" for v in figures) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
