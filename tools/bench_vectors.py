"""What the vector map costs: pipeline throughput and bytes per scene with rasters only, rasters
and vectors (the default), and vectors only, same run; and per scene in one process on the
real WOMD record.

    .venv-etl/bin/python tools/bench_vectors.py --scenes 200 --rounds 3 --record "$KRAKEN_WOMD_RECORD"
    .venv-etl/bin/python tools/bench_vectors.py --scenes 200 --rounds 3 --before /tmp/before  # + older checkouts (repeat --before)
    .venv-etl/bin/python tools/bench_vectors.py --scenes 2000 --files 20 --formats wds ...  # the tar alone

Pipeline: `python -m pipelines.preprocess` with 2 workers over synthetic scenes (kraken synth,
seed 0), the three configs interleaved round by round so that a change in load falls on each
alike; wall time, CPU time of the launcher and its workers, scenes/s, bytes per scene (tar, Zarr).
In process: decode, featurize and encode of the real record (--record, default
$KRAKEN_WOMD_RECORD; left out without one), ms and bytes per member, median of --repeat runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from kraken.timing import synth_scenes, timed_preprocess

REPO = Path(__file__).resolve().parent.parent
CONTENTS = {"rasters only": (True, False), "rasters and vectors": (True, True), "vectors only": (False, True)}


def timed_run(repo: Path, inputs: Path, out: Path, config: Path | None, workers: int, formats: str | None) -> dict:
    options = [*(["--config", str(config)] if config else []), *(["--formats", formats] if formats else [])]
    wall, cpu = timed_preprocess(repo, inputs, out, workers, *options)
    totals = json.loads((out / "manifest.json").read_text())["totals"]
    return {"wall": wall, "cpu": cpu, "scenes": totals["scenes_out"], "bytes": totals["bytes_per_scene"]}


def in_process(record_path: Path, repeat: int) -> list[str]:
    from kraken.features import ContentsConfig, FeaturizeConfig, sample_from_scene
    from kraken.format import encode_members
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.tfrecord import read_records

    (record,) = list(read_records(str(record_path)))
    rows = []
    for name, (rasters, vectors) in CONTENTS.items():
        config = FeaturizeConfig(contents=ContentsConfig(rasters=rasters, vectors=vectors))
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            scene = scene_from_scenario_bytes(record.data)
            sample = sample_from_scene(scene, config)
            members = encode_members(sample)
            times.append(time.perf_counter() - t0)
        sizes = ", ".join(f"{k} {len(v) / 1024:.1f}" for k, v in members.items())
        rows.append(
            f"| {name} | {1000 * statistics.median(times):.1f} ({1000 * min(times):.1f}-"
            f"{1000 * max(times):.1f}) | {sum(map(len, members.values())) / 1024:.1f} | {sizes} |"
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--files", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeat", type=int, default=20, help="in-process runs on the real record")
    parser.add_argument(
        "--record",
        type=Path,
        default=os.environ.get("KRAKEN_WOMD_RECORD"),
        help="the real WOMD record for the in-process runs (default: $KRAKEN_WOMD_RECORD)",
    )
    parser.add_argument(
        "--before",
        type=Path,
        action="append",
        default=[],
        help="a checkout of older code, run with its default config (repeatable)",
    )
    parser.add_argument("--formats", help="preprocess --formats for every run (default: each checkout's, both)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="kraken-bench-vectors-") as tmp:
        tmp = Path(tmp)
        inputs = tmp / "in"
        synth_scenes(inputs, args.files, args.scenes // args.files, cwd=REPO, stdout=subprocess.DEVNULL)
        runs = []
        for name, (rasters, vectors) in CONTENTS.items():
            config = tmp / f"{name.replace(' ', '-')}.toml"
            config.write_text(f"[contents]\nrasters = {str(rasters).lower()}\nvectors = {str(vectors).lower()}\n")
            runs.append((name, REPO, config))
        for before in args.before:
            runs.append((f"older checkout ({before.name})", before.resolve(), None))
        results: dict[str, list[dict]] = {name: [] for name, _, _ in runs}
        for _ in range(args.rounds):
            for name, repo, config in runs:
                results[name].append(timed_run(repo, inputs, tmp / "out", config, args.workers, args.formats))

    print(
        f"Pipeline: {args.scenes} synthetic scenes (seed 0), {args.workers} workers, {args.rounds} rounds "
        f"interleaved (median, min-max); formats {args.formats or 'wds,zarr'}; {os.cpu_count()} cores\n"
    )
    print("| contents | wall s | scenes/s | CPU ms / scene | tar KiB / scene | zarr KiB / scene |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, _, _ in runs:
        r = results[name]
        wall = [x["wall"] for x in r]
        rate = [x["scenes"] / x["wall"] for x in r]
        cpu = [1000 * x["cpu"] / x["scenes"] for x in r]
        b = r[0]["bytes"]
        print(
            f"| {name} | {statistics.median(wall):.1f} ({min(wall):.1f}-{max(wall):.1f}) | "
            f"{statistics.median(rate):.1f} ({min(rate):.1f}-{max(rate):.1f}) | "
            f"{statistics.median(cpu):.1f} ({min(cpu):.1f}-{max(cpu):.1f}) | "
            f"{b.get('wds', 0) / 1024:.1f} | {b.get('zarr', 0) / 1024:.1f} |"
        )
    if args.record is not None and args.record.exists():
        print(
            f"\nIn process, the real record ({args.record.name}): decode + featurize + encode, "
            f"{args.repeat} runs (median, min-max)\n"
        )
        print("| contents | ms / scene | KiB / scene | KiB per member |")
        print("| --- | ---: | ---: | --- |")
        print("\n".join(in_process(args.record, args.repeat)))


if __name__ == "__main__":
    main()
