"""`kraken synth`: write synthetic WOMD scenario TFRecords (deterministic, any worker count).

Examples:
  kraken synth --out data/synth --files 2 --scenes-per-file 8 --seed 0
  kraken synth --out data/synth-test --files 4 --scenes-per-file 100 --seed 1 --split testing --workers 2
  python -m kraken synth --out data/synth-gz --files 1 --scenes-per-file 10 --seed 0 --compression gzip
  kraken synth --out data/synth-desc --files 1 --scenes-per-file 10 --seed 0 --layout descending
  kraken synth --out data/synth-tfex --files 2 --scenes-per-file 8 --seed 0 --format tf_example
  kraken synth --clone-from 'data/sample/*.tfrecord-*' --out data/clones --files 40 --scenes-per-file 250 --seed 1

--format tf_example writes the same scenes as WOMD's tf_example/ records, converted by Waymo's
rules (kraken/synth/tf_example.py): same seed, same scenes, other format.

With --clone-from, the files hold clones of the scenarios found there instead of new ones
(kraken.synth.clone: a new id and a rigid transform each; ~1/2 the cost of synthesis).

Files are named like WOMD's (`training.tfrecord-00000-of-00002`); with --compression gzip the
names stay the same and readers detect GZIP from the file's magic bytes. --layout writes the
same scenes in another valid byte layout: ascending (field-number order, as protobuf
serializers write), descending (every message's fields in reverse order, the oneof member of
a map feature before its id, an empty top-level field the proto does not define) or shuffled
(a seeded random field order in every message, repeated scalars unpacked or split into
several packed runs, a few decoy values and unknown fields).
"""

from __future__ import annotations

import argparse
import sys
import time

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "synth",
        help="write synthetic WOMD scenario TFRecords",
        description=__doc__.splitlines()[0],
        epilog=__doc__.split("\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", required=True, help="output directory (created if missing)")
    parser.add_argument("--files", type=int, required=True, help="number of TFRecord files")
    parser.add_argument("--scenes-per-file", type=int, required=True, help="scenarios per file")
    parser.add_argument("--seed", type=int, required=True, help="dataset seed (>= 0)")
    parser.add_argument("--split", choices=("training", "validation", "testing"), default="training")
    parser.add_argument("--workers", type=int, default=None, help="processes (default: min(files, cpu count))")
    parser.add_argument("--compression", choices=("none", "gzip"), default="none")
    parser.add_argument(
        "--format", choices=("scenario", "tf_example"), default="scenario", help="record format (default scenario)"
    )
    parser.add_argument(
        "--layout",
        choices=("ascending", "descending", "shuffled"),
        default="ascending",
        help="byte layout of the records (the values are the same in each)",
    )
    parser.add_argument(
        "--clone-from",
        metavar="GLOB",
        default=None,
        help="clone the scenarios of these TFRecord files instead of synthesising (uncompressed out)",
    )
    parser.add_argument(
        "--small",
        action="store_true",
        help="with --clone-from: clone a small cut of each (SDC + 1 track, 8 short map features; ~15 KB)",
    )
    parser.add_argument(
        "--ids-only",
        action="store_true",
        help="with --clone-from: change only the scenario id (no transform; microseconds a clone)",
    )
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    from kraken.synth.writer import write_files

    start = time.perf_counter()
    if args.clone_from:
        return _clone(args, start)
    results = write_files(
        args.out,
        num_files=args.files,
        scenes_per_file=args.scenes_per_file,
        seed=args.seed,
        split=args.split,
        workers=args.workers,
        compression=None if args.compression == "none" else "GZIP",
        record_format=args.format,
        layout=args.layout,
    )
    seconds = time.perf_counter() - start
    scenes = sum(r.scenes for r in results)
    total = sum(r.bytes for r in results)
    per_scene = f", {1000.0 * seconds / scenes:.1f} ms/scene" if scenes else ""
    print(f"synth: {len(results)} files, {scenes} scenes, {total} bytes, {seconds:.1f} s{per_scene} -> {args.out}")
    return 0


def _clone(args: argparse.Namespace, start: float) -> int:
    import glob

    from kraken.synth.clone import write_clone_files
    from kraken.womd.tfrecord import read_records

    paths = sorted(glob.glob(args.clone_from))
    sources = [rec.data for path in paths for rec in read_records(path)]
    if not sources:
        print(f"synth: --clone-from {args.clone_from!r} holds no records", file=sys.stderr)
        return 2
    results = write_clone_files(
        args.out,
        sources,
        num_files=args.files,
        scenes_per_file=args.scenes_per_file,
        seed=args.seed,
        split=args.split,
        workers=args.workers,
        small=args.small,
        ids_only=args.ids_only,
    )
    seconds = time.perf_counter() - start
    scenes = sum(r[1] for r in results)
    print(
        f"synth: {len(results)} files, {scenes} clones of {len(sources)} scenarios, {sum(r[2] for r in results)} "
        f"bytes, {seconds:.1f} s, {1000.0 * seconds / scenes:.1f} ms/scene -> {args.out}"
    )
    return 0
