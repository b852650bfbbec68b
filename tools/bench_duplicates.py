"""What settling duplicates costs: a run over inputs that hold every scene twice, against the
same scenes once, and against the planner that kept the first copy unread (an earlier commit).

    .venv-etl/bin/python tools/bench_duplicates.py --scenes 200 --rounds 3
    git worktree add /tmp/before 029c7f4 && \\
    .venv-etl/bin/python tools/bench_duplicates.py --scenes 200 --rounds 3 --before /tmp/before

Every id that more than one record claims is settled by featurizing its copies in input order
until one succeeds (pipelines.duplicates), so a doubled input costs one more featurize per
repeated id than trusting the first copy would; the duplicates themselves are never decoded.
Prints a markdown table: wall time and CPU time (launcher and workers) per run, median and
spread over the rounds, and CPU ms per input record.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import tempfile
from pathlib import Path

from kraken.timing import synth_scenes, timed_preprocess

REPO = Path(__file__).resolve().parent.parent


def make_inputs(root: Path, scenes: int, files: int) -> tuple[Path, Path]:
    """root/once: the scenes once; root/twice: the same files and a byte-identical copy of each."""
    once, twice = root / "once", root / "twice"
    synth_scenes(once, files, scenes // files, cwd=REPO, stdout=subprocess.DEVNULL)
    twice.mkdir()
    for path in sorted(once.iterdir()):
        shutil.copyfile(path, twice / path.name)
        shutil.copyfile(path, twice / f"z-copy-{path.name}")
    return once, twice


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--files", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--before", type=Path, help="a checkout of the code to compare with (trusts the first copy)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="kraken-bench-dup-") as tmp:
        once, twice = make_inputs(Path(tmp), args.scenes, args.files)
        runs = [("this commit, each scene once", REPO, once), ("this commit, each scene twice", REPO, twice)]
        if args.before:
            runs.append(("first copy trusted unread, each scene twice", args.before.resolve(), twice))
        times: dict[str, list[tuple[float, float]]] = {name: [] for name, _, _ in runs}
        for _ in range(args.rounds):  # interleaved, so that a change in load falls on every run alike
            for name, repo, inputs in runs:
                times[name].append(timed_preprocess(repo, inputs, Path(tmp) / "out", args.workers))

    print(
        f"{args.scenes} synthetic scenes (seed 0) in {args.files} files, {args.workers} workers, "
        f"{args.rounds} rounds (median, min-max)\n"
    )
    print("| run | records | wall s | CPU s | CPU ms / record |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, _, inputs in runs:
        records = args.scenes * (2 if inputs == twice else 1)
        wall = [w for w, _ in times[name]]
        cpu = [c for _, c in times[name]]
        print(
            f"| {name} | {records} | {statistics.median(wall):.1f} ({min(wall):.1f}-{max(wall):.1f}) | "
            f"{statistics.median(cpu):.1f} ({min(cpu):.1f}-{max(cpu):.1f}) | "
            f"{1000 * statistics.median(cpu) / records:.1f} |"
        )


if __name__ == "__main__":
    main()
