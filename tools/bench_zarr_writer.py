"""What writing a Zarr store costs a sample: `write_zarr_shard` over synthetic scenes, from the
featurized Samples (what the pipeline hands it) and from their encoded members (decoded
again first, the way before), with the tar writer beside it; `--before DIR` times an older
checkout's writer from members in the same run (a checkout of contract v5 writes its bundles).

    .venv-etl/bin/python tools/bench_zarr_writer.py --scenes 128 --repeat 7
    .venv-etl/bin/python tools/bench_zarr_writer.py --before /tmp/before  # + an older checkout

Process CPU time (user + system: creating the chunk files is kernel work), median and range of
--repeat runs after one warm-up, per sample.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def time_writes(scenes: int, repeat: int, forms: list[str]) -> dict[str, list[float]]:
    """CPU ms a sample of each form's writes: "sample", "members" (write_zarr_shard) or "tar"."""
    from kraken.features import FeaturizeConfig, sample_from_scene
    from kraken.format import encode_members
    from kraken.format.tar import TarShardWriter
    from kraken.format.zarr_store import write_zarr_shard
    from kraken.synth import generate_scene

    samples = [sample_from_scene(generate_scene(0, "training", 0, i), FeaturizeConfig()) for i in range(scenes)]
    members = [encode_members(s) for s in samples]
    if "sample" in forms:
        samples = [s.sparse() for s in samples]  # as the pipeline makes them

    def write(form: str, root: str) -> None:
        if form == "tar":
            with TarShardWriter(os.path.join(root, "x.tar")) as tar:
                for sample, m in zip(samples, members):
                    tar.write(sample.scenario_id, m)
        else:
            write_zarr_shard(os.path.join(root, "x.zarr"), samples if form == "sample" else members, {})

    out: dict[str, list[float]] = {form: [] for form in forms}
    for i in range(repeat + 1):
        for form in forms:
            root = tempfile.mkdtemp(prefix="kraken-bench-zarr-")
            start = time.process_time()
            write(form, root)
            elapsed = time.process_time() - start
            shutil.rmtree(root)
            if i:  # the first round warms up
                out[form].append(1000 * elapsed / scenes)
    return out


def _row(name: str, times: list[float]) -> str:
    return f"| {name} | {statistics.median(times):.2f} ({min(times):.2f}-{max(times):.2f}) |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=128, help="synthetic scenes (seed 0), one store")
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--before", type=Path, help="an older checkout, its writer timed from members")
    parser.add_argument("--forms", default="sample,members,tar", help=argparse.SUPPRESS)  # --before's child
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    forms = args.forms.split(",")
    if args.json:
        print(json.dumps(time_writes(args.scenes, args.repeat, forms)))
        return
    times = time_writes(args.scenes, args.repeat, forms)
    labels = {
        "sample": "Zarr, from the featurized Samples",
        "members": "Zarr, from the members (decoded)",
        "tar": "tar",
    }
    rows = [_row(f"this checkout: {labels[f]}", times[f]) for f in forms]
    if args.before:
        child = subprocess.run(
            [sys.executable, str(Path(__file__).resolve()), "--scenes", str(args.scenes), "--repeat", str(args.repeat)]
            + ["--forms", "members", "--json"],
            cwd=args.before,
            env={**os.environ, "PYTHONPATH": str(args.before.resolve())},
            check=True,
            capture_output=True,
            text=True,
        )
        rows.append(_row(f"{args.before.name}: {labels['members']}", json.loads(child.stdout)["members"]))
    print(f"{args.scenes} synthetic scenes (seed 0), one store; CPU ms a sample, median (min-max) of {args.repeat}\n")
    print("| writer | CPU ms a sample |\n| --- | ---: |")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
