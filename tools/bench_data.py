"""Benchmark: the training-side datasets (kraken.data) on realistic 400 x 400 shards.

Usage (train environment):
  OMP_NUM_THREADS=1 .venv-train/bin/python tools/bench_data.py --scenes 32 --copies 16 --repeat 3

Builds --scenes synthetic scenes (kraken.synth, seed --seed) featurized at the contract's 400 px,
and writes them --copies times under new keys into tar shards of --per-shard samples and the same
samples into Zarr stores, in a temporary folder. Then measures, printing a markdown table:

  floor        read the tars (tarfile) and zstd-decompress every .ktb member's body; no arrays
               (run back to back with the stream, so their ratio is taken under the same load)
  decode       kraken.format.decode_members on members already in memory
  stream       ShardStream, scene mode, one process (tar read + shuffle buffer + decode)
  loader       DataLoader(ShardStream, 2 workers, batch 64, collate): batches/s, after the first
  zarr         ZarrScenes[i] in random order, one process

Per-core figures run in this one process; the loader uses two worker processes.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import os
import statistics
import struct
import tarfile
import tempfile
import time

import numpy as np
import zstandard


def build(out: str, scenes: int, copies: int, per_shard: int, seed: int) -> tuple[list[str], list[str], int]:
    from kraken.features import sample_from_scene
    from kraken.format import encode_members
    from kraken.format.zarr_store import write_zarr_shard
    from kraken.synth import generate_scene

    samples = [sample_from_scene(generate_scene(seed, "training", 0, i), source="bench", record=i)
               for i in range(scenes)]
    total = scenes * copies

    def copy(j):  # scene j % scenes under its own scenario id
        s = samples[j % scenes]
        sid = f"k{j:015d}"
        return dataclasses.replace(s, scenario_id=sid, meta={**s.meta, "scenario_id": sid})

    tars, stores = [], []
    for start in range(0, total, per_shard):
        name = os.path.join(out, f"training-{start // per_shard:06d}")
        part = [copy(j) for j in range(start, min(start + per_shard, total))]
        with tarfile.open(name + ".tar", "w", format=tarfile.USTAR_FORMAT) as tar:
            for sample in part:
                for suffix, data in sorted(encode_members(sample).items()):
                    info = tarfile.TarInfo(f"{sample.scenario_id}.{suffix}")
                    info.size = len(data)
                    tar.addfile(info, io.BytesIO(data))
        write_zarr_shard(name + ".zarr", part)
        tars.append(name + ".tar")
        stores.append(name + ".zarr")
    return tars, stores, total


def floor(tars: list[str]) -> int:
    """Reads the tars and decompresses every KTB1 body with zstd; returns the samples seen."""
    dctx = zstandard.ZstdDecompressor()
    n = 0
    for path in tars:
        with tarfile.open(path, "r|") as tar:
            for member in tar:
                data = tar.extractfile(member).read()
                if member.name.endswith(".ktb"):
                    (head,) = struct.unpack_from("<I", data, 4)
                    dctx.decompress(memoryview(data)[8 + head:])
                elif member.name.endswith(".meta.json"):
                    n += 1
    return n


def timed(fn, repeat: int) -> float:
    """Median seconds of fn() over repeat runs."""
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def timed_pairs(first, second, repeat: int) -> tuple[float, float, float]:
    """first() and second() run back to back, repeat times: their median seconds and the median
    of the per-pair ratios first/second (a pair shares the machine's state; a loaded VM moves
    both together)."""
    pairs = []
    for _ in range(repeat):
        t = time.perf_counter()
        first()
        a = time.perf_counter() - t
        t = time.perf_counter()
        second()
        pairs.append((a, time.perf_counter() - t))
    return (statistics.median(p[0] for p in pairs), statistics.median(p[1] for p in pairs),
            statistics.median(p[0] / p[1] for p in pairs))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=32, help="distinct synthetic scenes")
    parser.add_argument("--copies", type=int, default=16, help="times each scene is written (new keys)")
    parser.add_argument("--per-shard", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)

    import torch
    from torch.utils.data import DataLoader

    from kraken.data import ShardStream, ZarrScenes, collate, read_tar_shard
    from kraken.format import decode_members

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        tars, stores, total = build(out, args.scenes, args.copies, args.per_shard, args.seed)
        mb = sum(os.path.getsize(p) for p in tars) / 1e6
        print(f"built {total} samples ({args.scenes} distinct, 400 px) in {len(tars)} shards, {mb:.1f} MB of tar, "
              f"in {time.perf_counter() - t:.0f} s")
        rows = []

        assert floor(tars) == total

        def stream():
            n = sum(1 for _ in ShardStream(tars, view="scene", seed=0, shuffle_buffer=256))
            assert n == total

        floor_s, stream_s, ratio = timed_pairs(lambda: floor(tars), stream, args.repeat)
        rows.append(("floor: tar read + zstd decompress of every member", f"{total / floor_s:,.0f} samples/s",
                     f"{1e3 * floor_s / total:.2f} ms"))

        raw = [r for p in tars[:2] for r in read_tar_shard(p)]
        def decode_all():
            for r in raw:
                decode_members(r)  # not kept: a list of 128 decoded rasters would time page faults

        s = timed(decode_all, args.repeat)
        rows.append(("decode_members (members in memory)", f"{len(raw) / s:,.0f} samples/s",
                     f"{1e3 * s / len(raw):.2f} ms"))
        rows.append(("ShardStream, scene mode, 1 process (read + shuffle + decode)", f"{total / stream_s:,.0f} samples/s",
                     f"{1e3 * stream_s / total:.2f} ms; {ratio:.0%} of the floor (median of {args.repeat} "
                     "back-to-back pairs)"))

        ds = ShardStream(tars, view="scene", seed=0, shuffle_buffer=256)
        loader = DataLoader(ds, batch_size=args.batch_size, num_workers=args.workers, collate_fn=collate)
        rates = []
        for epoch in range(args.repeat):
            ds.set_epoch(epoch)
            it = iter(loader)
            next(it)
            t, n, items = time.perf_counter(), 0, 0
            for batch in it:
                n += 1
                items += len(batch)
            rates.append((n / (time.perf_counter() - t), items / (time.perf_counter() - t)))
        b, i = statistics.median(r[0] for r in rates), statistics.median(r[1] for r in rates)
        rows.append((f"DataLoader, {args.workers} workers, batch {args.batch_size}, collate", f"{b:.1f} batches/s",
                     f"{i:,.0f} samples/s"))

        zarr = ZarrScenes(stores)
        order = np.random.default_rng(0).permutation(len(zarr))[: min(len(zarr), 256)]
        s = timed(lambda: [zarr[int(k)] for k in order], args.repeat)
        rows.append(("ZarrScenes[i], random order, 1 process", f"{len(order) / s:,.0f} samples/s",
                     f"{1e3 * s / len(order):.2f} ms"))

    print()
    print("| measure | rate | per sample / note |")
    print("| --- | --- | --- |")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
