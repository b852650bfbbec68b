"""Times `kraken inspect serve`: a scene page's server work, and the index at 100k scenes.

    .venv-train/bin/python tools/bench_serve.py OUTPUT [--scenes 10] [--big-shards 400 --big-keys 250]

1. Scene page (400 px raster): the app's work for a first view of a scene (decode the sample,
   the scene JSON, the six default layer PNGs), against the naive way, `kraken inspect
   render`'s (decode the sample, draw one PNG with kraken.inspect.draw), in the same run.
2. Index of a 100k-scene output: a folder whose manifest lists --big-shards shards of
   --big-keys scenes each (summaries written here with made-up ids; the shard files are
   links to one real shard of OUTPUT, so sizes and Zarr walks are real). Start-up (every
   summary read), the first index page, sorted, filtered and last pages; against the naive
   table, which decodes every sample's agents (per-scene cost measured on OUTPUT, times the
   scene count).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import tempfile
import time

from kraken.timing import median_ms


def scene_page(output: str, n: int) -> None:
    import cv2

    from kraken.inspect.draw import render_sample
    from kraken.inspect.output import Output
    from kraken.inspect.serve import App
    from kraken.inspect.serve.scenes import DEFAULT_LAYERS

    app = App(output, count_in_background=False)
    out = Output(output)
    ids = [r.scenario_id for r in app.catalog.rows][:n]

    def ours(sid):
        app.scenes._samples.clear()  # a first view: the sample is decoded again
        app.handle(f"/api/scene/{sid}.json")
        for layer in DEFAULT_LAYERS:
            app.handle(f"/layer/{sid}/{layer}.png")

    def naive(sid):
        sample = out.sample(sid)[0]
        cv2.imencode(".png", render_sample(sample, scale=2))

    rows = []
    for sid in ids:
        a = median_ms(lambda: ours(sid), 5)
        b = median_ms(lambda: naive(sid), 5)
        rows.append((a, b))
    rows.sort()
    ours_med = sorted(r[0] for r in rows)[len(rows) // 2]
    naive_med = sorted(r[1] for r in rows)[len(rows) // 2]
    print(
        f"scene page, {len(ids)} scenes: ours (JSON + {len(DEFAULT_LAYERS)} layers, cold sample) median "
        f"{ours_med:.1f} ms (max {max(r[0] for r in rows):.1f}); naive inspect-render PNG median {naive_med:.1f} ms; "
        f"ours / naive {ours_med / naive_med:.2f}"
    )


def big_index(output: str, shards: int, keys: int) -> None:
    from kraken.format.bundle import decode_bundle
    from kraken.inspect.output import Output
    from kraken.inspect.serve import App

    src = Output(output)
    real = src.shards[0]
    root = tempfile.mkdtemp(prefix="kraken-bench-serve-")
    os.makedirs(os.path.join(root, "shards"))
    manifest = copy.deepcopy(src.manifest)
    manifest["shards"] = []
    for n in range(shards):
        name = f"{manifest['split']}-{n:06d}"
        entry = copy.deepcopy(real)
        entry.update(name=name, shard=n, scenes=keys)
        for f in entry["files"]:
            ext = f["path"][f["path"].index(".") :]
            os.symlink(src.file_path(f), os.path.join(root, "shards", name + ext))
            f["path"] = name + ext
        manifest["shards"].append(entry)
        summary = {
            "name": name,
            "shard": n,
            "scenes": keys,
            "keys": [f"{n:08x}{i:08x}" for i in range(keys)],
            "files": [],
            "stats": {},
            "dead_letter": [],
        }
        with open(os.path.join(root, "shards", name + ".summary.json"), "w") as f:
            json.dump(summary, f, indent=1)
    manifest["totals"]["scenes_out"] = shards * keys
    with open(os.path.join(root, "manifest.json"), "w") as f:
        json.dump(manifest, f)
    total = shards * keys

    start = time.perf_counter()
    app = App(root, count_in_background=False)
    init = (time.perf_counter() - start) * 1e3
    start = time.perf_counter()
    app.handle("/")
    first = (time.perf_counter() - start) * 1e3
    pages = {
        "next page": "/?page=1",
        "sorted by id, descending": "/?sort=scenario_id&desc=1",
        "id filter": "/?q=0000abc",
        "last page": f"/?page={total // 50 - 1}",
    }
    print(f"index, {total:,} scenes in {shards} shards: start-up {init:.0f} ms, first page {first:.0f} ms (ls checks)")
    for label, path in pages.items():
        print(f"  {label}: {median_ms(lambda: app.handle(path), 5):.1f} ms")
    # The naive table: every sample's agents decoded (what counting needs), per scene on OUTPUT.
    members = [(k, m) for _, k, m in src.iter_members()]
    per_scene = median_ms(lambda: [decode_bundle(m["agents.ktb"]) for _, m in members], 5) / len(members)
    print(
        f"  naive: decode every agents member, {per_scene:.2f} ms a scene -> {per_scene * total / 1e3:.0f} s "
        f"for {total:,} scenes (tar reads not included)"
    )
    # The background count, Zarr path, per shard on OUTPUT.
    real_app = App(output, count_in_background=False)
    count = median_ms(lambda: (real_app.catalog._counted.clear(), real_app.catalog.count_all()), 3)
    per = count / len(real_app.out.shards)
    print(
        f"  background count: {per:.1f} ms a shard of {real['scenes']} -> about {per * shards / 1e3:.0f} s "
        f"for {shards} shards (pages answer meanwhile)"
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("output")
    p.add_argument("--scenes", type=int, default=10)
    p.add_argument("--big-shards", type=int, default=400)
    p.add_argument("--big-keys", type=int, default=250)
    args = p.parse_args(argv)
    scene_page(args.output, args.scenes)
    big_index(args.output, args.big_shards, args.big_keys)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
