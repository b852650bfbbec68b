"""Benchmark: the training-side datasets (kraken.data) on realistic 400 x 400 shards.

Usage (train environment):
  OMP_NUM_THREADS=1 .venv-train/bin/python tools/bench_data.py --scenes 32 --copies 32 --repeat 3

Builds --scenes synthetic scenes (kraken.synth, seed --seed) featurized at the contract's 400 px,
and writes them --copies times under new keys into tar shards of --per-shard samples and the same
samples into Zarr stores, in a temporary folder. Then measures, printing a markdown table and the
load average around each row (the machine may be shared):

  floor        read the tars (tarfile) and zstd-decompress every .ktb member's body; no arrays
               (run back to back with the stream, so their ratio is taken under the same load)
  decode       kraken.format.decode_members on members in memory, sparse and dense rasters
  stream       ShardStream, scene mode, one process (tar read + shuffle buffer + decode), sparse
               rasters (the default) and dense ones
  loader       DataLoader(ShardStream, 1 and --workers workers, batch 64, collate), samples/s
               after the first batch; sparse batches are expanded in this (the trainer's) process,
               as the model's input step does on the CPU, and that time is included; dense
               batches (rasters="dense", what every batch was before contract v3) for comparison
  views        the polyline view against the raster view, same run, epochs alternating:
               DataLoader(ShardStream, --workers workers, batch 64) over contents=("vectors",)
               and vectors="points" (only the map's points, counts, kinds and types decoded),
               with collate(segments=SegmentConfig()) (the points shipped, segments cut where
               the batch is) and over contents=("rasters",) (sparse rasters, map.ktb skipped); the
               loader alone, then with the trainer's step on the CPU included (Batch.polylines
               k=768 for the agents to predict, RasterBatch.expand into reused buffers)
  bytes        tensor bytes per sample of the batches the workers hand over, raster and all
  expand       RasterBatch.expand on the CPU per batch of 64: into reused buffers (the model's
               input step) and into fresh tensors
  zarr         ZarrScenes[i] in random order, one process, sparse and dense, and sparse with
               contents=("rasters",) and ("vectors",) (only those arrays read and decoded);
               the stores' bytes a sample against the tars'; the raster as stored (entries)
               against dense per-sample chunks: bytes and read + decode time
  polylines    segments_from_roadgraph per scene, and Batch.polylines (k=768, agents to
               predict) per batch of 64 on the CPU
  gpu          with a CUDA device only: pin + host-to-device copy of a sparse and a dense batch,
               and the expansion on the device; the same for a batch of segments and
               Batch.polylines on the device

Per-core figures run in this one process; the loaders use worker processes.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import os
import resource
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

    samples = [
        sample_from_scene(generate_scene(seed, "training", 0, i), source="bench", record=i) for i in range(scenes)
    ]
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
                    dctx.decompress(memoryview(data)[8 + head :])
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
    return (
        statistics.median(p[0] for p in pairs),
        statistics.median(p[1] for p in pairs),
        statistics.median(p[0] / p[1] for p in pairs),
    )


def load() -> str:
    return f"{os.getloadavg()[0]:.1f}"


def cpu_seconds() -> float:
    """CPU time of this process and of its reaped children (the DataLoader workers of an epoch
    once its iterator is gone): what the work costs whatever else loads the machine."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def timed_cpu(fn, repeat: int) -> tuple[float, float]:
    """(median wall seconds, median CPU seconds of this process) of fn() over repeat runs."""
    walls, cpus = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus)


def loader_rate(ds, workers: int, batch_size: int, repeat: int, expand: bool, collate_fn=None, step=None) -> tuple:
    """(median samples/s, min, max, tensor bytes per sample, CPU seconds per sample) of a
    DataLoader over ds: rates after the first batch of each epoch, CPU over whole epochs (this
    process and the workers, their start included); sparse batches expanded here when `expand`,
    and step(batch) run here on each batch when given."""
    from torch.utils.data import DataLoader

    from kraken.data import collate

    loader = DataLoader(ds, batch_size=batch_size, num_workers=workers, collate_fn=collate_fn or collate)
    rates, nbytes, items_seen, cpu, samples = [], 0, 0, [], 0
    for epoch in range(repeat):
        ds.set_epoch(epoch)
        c, samples = cpu_seconds(), 0
        it = iter(loader)
        samples += len(next(it))
        t, items = time.perf_counter(), 0
        for batch in it:
            items += len(batch)
            samples += len(batch)
            nbytes += batch.nbytes
            items_seen += len(batch)
            if expand and batch.raster is not None:
                m, v = batch.rasters(reuse=True)
                del m, v
            if step is not None:
                step(batch)
        rates.append(items / (time.perf_counter() - t))
        del it  # joins the workers: their CPU time is counted from here
        cpu.append((cpu_seconds() - c) / samples)
    return statistics.median(rates), min(rates), max(rates), nbytes / max(items_seen, 1), statistics.median(cpu)


def view_rows(tars: list[str], workers: int, batch_size: int, repeat: int) -> list[tuple]:
    """The polyline view against the raster view (module docstring, "views"): their epochs
    alternate, so that both see the same load, and the ratio is the median of the pairs'."""
    import functools

    from kraken.data import ShardStream, collate
    from kraken.data.polylines import SegmentConfig

    views = {  # name -> (contents, vectors form, collate_fn, the trainer's step on the CPU)
        "polyline": (
            ("vectors",),
            "points",
            functools.partial(collate, segments=SegmentConfig()),
            lambda batch: batch.polylines(k=768, agents="predict"),
        ),
        "raster": (("rasters",), "full", collate, lambda batch: batch.rasters(reuse=True)),
    }
    rows = []
    for with_step in (False, True):
        runs = {name: [] for name in views}
        for _ in range(repeat):
            for name, (contents, vectors, collate_fn, step) in views.items():
                ds = ShardStream(tars, view="scene", contents=contents, vectors=vectors, seed=0, shuffle_buffer=256)
                rate, _, _, per, cpu = loader_rate(
                    ds, workers, batch_size, 1, expand=False, collate_fn=collate_fn, step=step if with_step else None
                )
                runs[name].append((rate, per, cpu))
        ratio = statistics.median(p[0] / r[0] for p, r in zip(runs["polyline"], runs["raster"]))
        for name, (contents, vectors, _, _) in views.items():
            rates = [r[0] for r in runs[name]]
            cpu = statistics.median(r[2] for r in runs[name])
            step = {"polyline": "Batch.polylines(k=768, predict) here", "raster": "expand(reuse) here"}[name]
            rows.append(
                (
                    f"{name} view: DataLoader, {workers} workers, batch {batch_size}, contents={contents}"
                    f"{', vectors=' + repr(vectors) if name == 'polyline' else ''}, "
                    f"{step if with_step else 'loader only'}",
                    f"**{statistics.median(rates):,.0f} samples/s**",
                    f"{min(rates):,.0f}-{max(rates):,.0f} over {repeat} epochs; {runs[name][0][1] / 1e6:.3f} MB "
                    f"a sample from the workers; {1e3 * cpu:.2f} CPU-ms a sample"
                    + (
                        f"; polyline / raster {ratio:.2f} (median of {repeat} alternating pairs)"
                        if name == "polyline"
                        else ""
                    ),
                    load(),
                )
            )
    return rows


def polyline_rows(items: list, batch_size: int, repeat: int) -> list[tuple]:
    """segments_from_roadgraph per scene and Batch.polylines per batch on the CPU."""
    from kraken.data import collate
    from kraken.data.polylines import SegmentConfig, segments_from_roadgraph

    roadgraphs = [it.sample.roadgraph for it in items]
    s, c = timed_cpu(lambda: [segments_from_roadgraph(rg) for rg in roadgraphs], repeat)
    points = statistics.mean(rg.num_points for rg in roadgraphs)
    segments = statistics.mean(segments_from_roadgraph(rg).num_segments for rg in roadgraphs)
    rows = [
        (
            f"segments_from_roadgraph, one scene ({points:,.0f} points -> {segments:,.0f} segments of <= 20)",
            f"{1e3 * s / len(items):.2f} ms",
            f"CPU {1e3 * c / len(items):.2f} ms",
            load(),
        )
    ]
    batch = collate(items[:batch_size], segments=SegmentConfig())
    s, c = timed_cpu(lambda: batch.polylines(k=768, agents="predict"), repeat)
    agents = int(batch.is_predict.sum())
    rows.append(
        (
            f"Batch.polylines(k=768, predict) on the CPU, batch of {len(batch)} ({agents} agents)",
            f"{1e3 * s:.1f} ms",
            f"CPU {1e3 * c:.1f} ms; {1e3 * s / agents:.2f} ms an agent; segments "
            f"{batch.map_points.nbytes / len(batch) / 1e6:.3f} MB of map points a sample",
            load(),
        )
    )
    return rows


def gpu_rows(sparse, dense, repeat: int, vectors=None) -> list[tuple]:
    import torch

    def timed_cuda(fn):
        fn()
        torch.cuda.synchronize()
        times = []
        for _ in range(repeat * 5):
            t = time.perf_counter()
            fn()
            torch.cuda.synchronize()
            times.append(time.perf_counter() - t)
        return statistics.median(times)

    rows = []
    ps, pd = sparse.pin_memory(), dense.pin_memory()
    h2d_s = timed_cuda(lambda: ps.to("cuda", non_blocking=True))
    h2d_d = timed_cuda(lambda: pd.to("cuda", non_blocking=True))
    on_gpu = ps.to("cuda")
    exp = timed_cuda(lambda: on_gpu.rasters())
    b = len(sparse)
    rows.append(
        (
            f"GPU ({torch.cuda.get_device_name()}): pinned batch of {b} to the device, sparse",
            f"{1e3 * h2d_s:.2f} ms",
            f"dense {1e3 * h2d_d:.2f} ms ({h2d_d / h2d_s:.1f}x)",
        )
    )
    rows.append(
        (
            f"GPU: RasterBatch.expand on the device, batch of {b}",
            f"{1e3 * exp:.2f} ms",
            f"sparse copy + expand {1e3 * (h2d_s + exp):.2f} ms vs dense copy {1e3 * h2d_d:.2f} ms",
        )
    )
    if vectors is not None:
        pv = vectors.pin_memory()
        h2d_v = timed_cuda(lambda: pv.to("cuda", non_blocking=True))
        on_gpu = pv.to("cuda")
        pick = timed_cuda(lambda: on_gpu.polylines(k=768, agents="predict"))
        agents = int(vectors.is_predict.sum())
        rows.append(
            (
                f"GPU: pinned batch of {len(vectors)} with segments to the device, then Batch.polylines(k=768, "
                f"predict) there ({agents} agents)",
                f"{1e3 * pick:.2f} ms",
                f"copy {1e3 * h2d_v:.2f} ms; copy + pick {1e3 * (h2d_v + pick):.2f} ms",
            )
        )
    return rows


def tree_bytes(path: str) -> int:
    return sum(os.path.getsize(os.path.join(root, f)) for root, _, files in os.walk(path) for f in files)


def zarr_rows(tars: list[str], stores: list[str], repeat: int) -> list[tuple]:
    """Bytes a sample of the Zarr stores against the tars; and the raster as the stores hold it
    (entries, per-sample chunks) against dense per-sample chunks (11 + 6 channels, zstd 3):
    bytes, and the time to read and decode sample i's raster from its chunk files."""
    import numcodecs

    from kraken.format.zarr_store import ZarrShard

    n = sum(len(ZarrShard(p)) for p in stores)
    zarr_b, tar_b = sum(tree_bytes(p) for p in stores), sum(os.path.getsize(p) for p in tars)
    rows = [
        (
            "bytes a sample: Zarr store (named arrays, metadata included) against the tar",
            f"{zarr_b / n / 1e3:.1f} KB",
            f"tar {tar_b / n / 1e3:.1f} KB; Zarr / tar {zarr_b / tar_b:.2f}",
            "",
        )
    ]
    shard = ZarrShard(stores[0])
    codec = numcodecs.Zstd(level=3)
    dense_chunks, entry_bytes = [], 0
    for i in range(len(shard)):
        sample = shard.sample(i)
        dense_chunks.append(
            (
                codec.encode(np.ascontiguousarray(sample.raster_map)),
                codec.encode(np.ascontiguousarray(sample.raster_velocity)),
            )
        )
    for name in ("raster_map_index", "raster_map_value", "raster_velocity_index", "raster_velocity_value"):
        entry_bytes += tree_bytes(os.path.join(stores[0], name))
    dense_bytes = sum(len(a) + len(b) for a, b in dense_chunks)
    rows_ = shard._rows
    size = int(shard.meta[0]["raster_size"])

    def read_entries():
        for i in range(len(shard)):
            for name in ("raster_map_index", "raster_map_value", "raster_velocity_index", "raster_velocity_value"):
                rows_[name](i)

    def read_dense():
        for m, v in dense_chunks:
            np.frombuffer(codec.decode(m), np.uint8).reshape(11, size, size)
            np.frombuffer(codec.decode(v), np.int16).reshape(6, size, size)

    def read_entries_and_expand():
        for i in range(len(shard)):
            shard.sample(i, sparse=True, contents=("rasters",)).sparse_raster.dense()

    per = len(shard)
    e, ec = timed_cpu(read_entries, repeat)
    d, dc = timed_cpu(read_dense, repeat)
    x, xc = timed_cpu(read_entries_and_expand, repeat)
    rows.append(
        (
            "Zarr raster form: entries (as stored: 4 named arrays, one chunk a sample) against dense chunks",
            f"{entry_bytes / per / 1e3:.1f} KB and {1e3 * e / per:.2f} ms a sample",
            f"dense {dense_bytes / per / 1e3:.1f} KB and {1e3 * d / per:.2f} ms (CPU {1e3 * dc / per:.2f} against "
            f"{1e3 * ec / per:.2f}); entries read and expanded to dense (whole sample, contents rasters) "
            f"{1e3 * x / per:.2f} ms",
            load(),
        )
    )
    return rows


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

    from kraken.data import Item, ShardStream, ZarrScenes, collate, read_tar_shard
    from kraken.data.polylines import SegmentConfig
    from kraken.format import decode_members

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        tars, stores, total = build(out, args.scenes, args.copies, args.per_shard, args.seed)
        mb = sum(os.path.getsize(p) for p in tars) / 1e6
        print(
            f"built {total} samples ({args.scenes} distinct, 400 px) in {len(tars)} shards, {mb:.1f} MB of tar, "
            f"in {time.perf_counter() - t:.0f} s; {os.cpu_count()} CPUs, load average {load()}"
        )
        rows = []

        assert floor(tars) == total

        def stream(rasters):
            def run():
                n = sum(1 for _ in ShardStream(tars, view="scene", rasters=rasters, seed=0, shuffle_buffer=256))
                assert n == total

            return run

        floor_s, stream_s, ratio = timed_pairs(lambda: floor(tars), stream("sparse"), args.repeat)
        rows.append(
            (
                "floor: tar read + zstd decompress of every member",
                f"{total / floor_s:,.0f} samples/s",
                f"{1e3 * floor_s / total:.2f} ms",
                load(),
            )
        )

        raw = [r for p in tars[:2] for r in read_tar_shard(p)]
        for sparse in (True, False):

            def decode_all():
                for r in raw:
                    decode_members(r, sparse=sparse)  # not kept: a list of decoded rasters would time page faults

            s, c = timed_cpu(decode_all, args.repeat)
            rows.append(
                (
                    f"decode_members, {'sparse' if sparse else 'dense'} rasters (members in memory)",
                    f"{len(raw) / s:,.0f} samples/s",
                    f"{1e3 * s / len(raw):.2f} ms; CPU {1e3 * c / len(raw):.2f} ms ({len(raw) / c:,.0f} a CPU-second)",
                    load(),
                )
            )
        rows.append(
            (
                "ShardStream, scene mode, 1 process, sparse rasters (read + shuffle + decode)",
                f"{total / stream_s:,.0f} samples/s",
                f"{1e3 * stream_s / total:.2f} ms; {ratio:.0%} of the floor (median of {args.repeat} "
                "back-to-back pairs)",
                load(),
            )
        )
        s, c = timed_cpu(stream("sparse"), args.repeat)
        rows.append(
            (
                "ShardStream, scene mode, 1 process, sparse rasters: CPU time",
                f"{total / c:,.0f} a CPU-second",
                f"wall {total / s:,.0f} samples/s in this run",
                load(),
            )
        )
        s, c = timed_cpu(stream("dense"), args.repeat)
        rows.append(
            (
                "ShardStream, scene mode, 1 process, dense rasters",
                f"{total / s:,.0f} samples/s",
                f"{1e3 * s / total:.2f} ms; {total / c:,.0f} a CPU-second",
                load(),
            )
        )

        for workers in (1, args.workers):
            for rasters in ("sparse", "dense"):
                ds = ShardStream(tars, view="scene", rasters=rasters, seed=0, shuffle_buffer=256)
                rate, lo, hi, per, cpu = loader_rate(ds, workers, args.batch_size, args.repeat, expand=True)
                what = "expanded here, included" if rasters == "sparse" else "dense batches (before v3: all)"
                rows.append(
                    (
                        f"DataLoader, {workers} worker{'s' * (workers > 1)}, batch {args.batch_size}, collate, "
                        f"{rasters} ({what})",
                        f"**{rate:,.0f} samples/s**",
                        f"{rate / args.batch_size:.1f} batches/s; {lo:,.0f}-{hi:,.0f} over {args.repeat} epochs; "
                        f"{per / 1e6:.3f} MB a sample from the workers; {1e3 * cpu:.2f} CPU-ms a sample "
                        f"(trainer + workers): {2 / cpu:,.0f} samples/s on 2 free cores",
                        load(),
                    )
                )

        rows += view_rows(tars, args.workers, args.batch_size, args.repeat)

        items = list(ShardStream(tars, view="scene", seed=0, shuffle_buffer=0))[: args.batch_size]
        sparse_batch = collate(items)
        dense_batch = collate([Item(it.sample.dense()) for it in items])
        b = len(items)
        raster_bytes = sparse_batch.raster.nbytes / b
        dense_raster = (dense_batch.raster_map.nbytes + dense_batch.raster_velocity.nbytes) / b
        rows.append(
            (
                "bytes a sample, worker -> trainer: raster",
                f"{raster_bytes / 1e6:.3f} MB sparse",
                f"dense {dense_raster / 1e6:.3f} MB ({dense_raster / raster_bytes:.0f}x)",
                "",
            )
        )
        rows.append(
            (
                "bytes a sample, worker -> trainer: whole batch (agents padded to the batch's largest scene)",
                f"{sparse_batch.nbytes / b / 1e6:.3f} MB sparse",
                f"dense {dense_batch.nbytes / b / 1e6:.3f} MB",
                "",
            )
        )
        reuse, reuse_cpu = timed_cpu(lambda: sparse_batch.rasters(reuse=True), args.repeat * 5)
        fresh, fresh_cpu = timed_cpu(lambda: sparse_batch.rasters(), args.repeat * 3)
        rows.append(
            (
                f"RasterBatch.expand on the CPU, batch of {b}, into reused buffers (the model's input step)",
                f"{1e3 * reuse:.1f} ms",
                f"CPU {1e3 * reuse_cpu:.1f} ms, {1e3 * reuse_cpu / b:.2f} ms a sample; "
                f"fresh tensors {1e3 * fresh:.1f} ms (CPU {1e3 * fresh_cpu:.1f} ms)",
                load(),
            )
        )

        for rasters, contents in (
            ("sparse", None),
            ("dense", None),
            ("sparse", ("rasters",)),
            ("sparse", ("vectors",)),
        ):
            zarr = ZarrScenes(stores, rasters=rasters, contents=contents)
            order = np.random.default_rng(0).permutation(len(zarr))[: min(len(zarr), 512)]
            zarr[0]
            s, c = timed_cpu(lambda: [zarr[int(k)] for k in order], args.repeat)
            what = rasters if contents is None else f"contents={contents}"
            rows.append(
                (
                    f"ZarrScenes[i], random order over {len(stores)} stores, 1 process, {what}",
                    f"**{len(order) / s:,.0f} samples/s**",
                    f"{1e3 * s / len(order):.2f} ms; CPU "
                    f"{1e3 * c / len(order):.2f} ms ({len(order) / c:,.0f} a CPU-second)",
                    load(),
                )
            )

        rows += zarr_rows(tars, stores, args.repeat)
        rows += polyline_rows(items, args.batch_size, args.repeat)
        vector_batch = collate(items, segments=SegmentConfig())

        if torch.cuda.is_available():
            rows += [(*r, load()) for r in gpu_rows(sparse_batch, dense_batch, args.repeat, vector_batch)]
        else:
            rows.append(
                ("GPU: host-to-device and expansion on the device", "not measured", "no CUDA device in this run", "")
            )

    print()
    print("| measure | rate | per sample / note | load |")
    print("| --- | --- | --- | --- |")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
