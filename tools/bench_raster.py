"""Benchmark: Scene -> Raster, ours against a naive per-segment cv2 loop, in the same run.

Usage (either environment; one core):
  OMP_NUM_THREADS=1 python tools/bench_raster.py "$KRAKEN_WOMD_RECORD"
  python -m kraken synth --out /tmp/synth --files 1 --scenes-per-file 20 --seed 0
  OMP_NUM_THREADS=1 python tools/bench_raster.py /tmp/synth/training.tfrecord-00000-of-00001 --records 20

For each scene (decoded beforehand, not timed) it times, median over --repeat runs:
  naive  the straightforward way: a Python loop over map features with one cv2.line call per
         lane segment and channel (its own colour), cv2.polylines / fillPoly / circle per
         feature, one cv2.fillConvexPoly per agent and channel
  lane1  the reference loop: only the lane channel, one cv2.line call per lane segment
  ours   kraken.raster.raster_from_scene (vectorised point scatter, one OpenCV call per kind)
and where our time goes, stage by stage. It prints per-scene figures, then medians over the
scenes and the naive/ours ratio. Both run with cv2.setNumThreads(1).
"""

from __future__ import annotations

import argparse
import statistics

import cv2
import numpy as np

from kraken.raster import RasterConfig, raster_from_scene
from kraken.raster import rasterize as rz
from kraken.raster.config import frame_of, xy_to_uv
from kraken.raster.naive import raster_naive
from kraken.scene import MapFeatureKind
from kraken.timing import median_ms
from kraken.womd.decode import scene_from_scenario_bytes
from kraken.womd.tfrecord import read_records


def lanes_naive_one_line(scene, config: RasterConfig) -> np.ndarray:
    """The reference loop: one cv2.line call per lane segment (the lane channel only)."""
    center, angle = frame_of(scene, config)
    rg = scene.roadgraph
    image = np.zeros((config.size, config.size), np.uint8)
    for i in np.flatnonzero(rg.kind == MapFeatureKind.LANE):
        uv = xy_to_uv(rg.points.row(i)[:, :2], center, angle, config).astype(np.int32).tolist()
        for j in range(len(uv) - 1):
            cv2.line(image, uv[j], uv[j + 1], 1)
    return image


def _stages(scene, config):
    """Our pipeline split into its stages, each a zero-argument callable (in order)."""
    center, angle = frame_of(scene, config)
    size, now, rg = config.size, scene.current_time_index, scene.roadgraph
    m = np.zeros((11, size, size), np.uint8)
    vel = np.zeros((6, size, size), np.int16)
    pts = rz.map_points(rg, center, angle, config)
    una = rz.lane_unavailable(rg, scene.signals, now, config.unavailable_states)
    return {
        "alloc": lambda: (np.zeros((11, size, size), np.uint8), np.zeros((6, size, size), np.int16)),
        "points": lambda: rz.map_points(rg, center, angle, config),
        "signals": lambda: rz.lane_unavailable(rg, scene.signals, now, config.unavailable_states),
        "lanes+road": lambda: rz.draw_lanes(m, rg, pts, una, config),
        "polygons": lambda: rz.draw_polygons(m, rg, pts, config),
        "stop_signs": lambda: rz.draw_stop_signs(m, rg, pts, config),
        "agents": lambda: rz.draw_agents(m, vel, scene.tracks, now, center, angle, config),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", help="WOMD scenario TFRecord files")
    parser.add_argument("--records", type=int, default=20, help="scenes to time, over all files (default 20)")
    parser.add_argument("--repeat", type=int, default=30, help="timed runs per scene and method (default 30)")
    parser.add_argument("--rotate", action="store_true", help="rasterise with rotate_to_sdc=True")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    config = RasterConfig(rotate_to_sdc=args.rotate)

    scenes = []
    for path in args.files:
        for index, record in enumerate(read_records(path)):
            if len(scenes) == args.records:
                break
            scenes.append(scene_from_scenario_bytes(record.data, path=path, record=index))
    print(
        f"{len(scenes)} scenes, repeat {args.repeat}, numpy {np.__version__}, cv2 {cv2.__version__}, "
        f"rotate_to_sdc={args.rotate}"
    )
    print(
        f"{'scenario':18s} {'points':>7s} {'agents':>6s} {'naive ms':>9s} {'lane1 ms':>9s} {'ours ms':>8s} "
        f"{'naive/ours':>10s} {'lane1/ours':>10s}"
    )
    naive_ms, lane1_ms, ours_ms, stage_ms = [], [], [], {}
    for scene in scenes:
        raster_naive(scene, config)  # warm up
        raster_from_scene(scene, config)
        n = median_ms(lambda: raster_naive(scene, config), args.repeat)
        one = median_ms(lambda: lanes_naive_one_line(scene, config), args.repeat)
        o = median_ms(lambda: raster_from_scene(scene, config), args.repeat)
        for name, fn in _stages(scene, config).items():
            stage_ms.setdefault(name, []).append(median_ms(fn, args.repeat))
        naive_ms.append(n)
        lane1_ms.append(one)
        ours_ms.append(o)
        agents = int(scene.tracks.valid[:, scene.current_time_index].sum())
        print(
            f"{scene.scenario_id:18s} {scene.roadgraph.num_points:7d} {agents:6d} {n:9.2f} {one:9.2f} {o:8.2f} "
            f"{n / o:10.1f} {one / o:10.1f}"
        )
    n, one, o = statistics.median(naive_ms), statistics.median(lane1_ms), statistics.median(ours_ms)
    print(
        f"median over scenes: naive {n:.2f} ms, lane1 {one:.2f} ms, ours {o:.2f} ms (max {max(ours_ms):.2f}); "
        f"naive/ours {n / o:.1f}x, lane1/ours {one / o:.1f}x"
    )
    print("ours by stage (median ms): " + ", ".join(f"{k} {statistics.median(v):.2f}" for k, v in stage_ms.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
