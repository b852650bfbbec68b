"""Benchmark: featurize + encode + decode per scene, ours against the naive way, in one run.

Usage (either environment; one core):
  OMP_NUM_THREADS=1 python tools/bench_featurize.py "$KRAKEN_WOMD_RECORD"
  python -m kraken synth --out /tmp/synth --files 1 --scenes-per-file 20 --seed 0
  OMP_NUM_THREADS=1 python tools/bench_featurize.py /tmp/synth/training.tfrecord-00000-of-00001 --records 20

Per scene (decoded beforehand, not timed), medians over --repeat runs:
  raster     kraken.raster.raster_from_scene       | naive: per-segment cv2 loop (tools/bench_raster.py)
  agents     agent_features_from_scene (vectorised) | naive: a Python loop per agent and step
  sparse     SparseRaster.from_dense (blocks of words) | naive: np.flatnonzero of each raster
  featurize  sample_from_scene + encode_members     | naive: naive raster + naive agents + np.savez_compressed
  decode     decode_members                         | naive: np.load of that .npz, every array read
  bytes      all members of one sample              | naive: the .npz
"""

from __future__ import annotations

import argparse
import io
import math
import statistics

import cv2
import numpy as np

from kraken.features import FeaturizeConfig, agent_features_from_scene, sample_from_scene
from kraken.format import SparseRaster, decode_members, encode_members
from kraken.raster import raster_from_scene
from kraken.raster.naive import raster_naive
from kraken.scene.timeline import FUTURE_STEPS, HISTORY_STEPS
from kraken.timing import median_ms
from kraken.womd.decode import scene_from_scenario_bytes
from kraken.womd.tfrecord import read_records


def agents_naive(scene, origin, history=HISTORY_STEPS, future=FUTURE_STEPS):
    """Per agent and step: rotate each history point and copy each future point in Python."""
    tr = scene.tracks
    c = scene.current_time_index
    out = []
    for i in range(tr.num_tracks):
        if not tr.valid[i, c]:
            continue
        x0, y0, h0 = tr.x[i, c], tr.y[i, c], float(tr.heading[i, c])
        cs, sn = math.cos(h0), math.sin(h0)
        hist = np.zeros((history, 5), np.float32)
        for k, t in enumerate(range(c - history + 1, c + 1)):
            if t >= 0 and tr.valid[i, t]:
                dx, dy = tr.x[i, t] - x0, tr.y[i, t] - y0
                vx, vy = float(tr.vx[i, t]), float(tr.vy[i, t])
                hist[k] = (
                    cs * dx + sn * dy,
                    -sn * dx + cs * dy,
                    tr.heading[i, t] - h0,
                    cs * vx + sn * vy,
                    -sn * vx + cs * vy,
                )
        fut = np.zeros((future, 3), np.float32)
        fut_local = np.zeros((future, 3), np.float32)
        for k, t in enumerate(range(c + 1, min(c + 1 + future, scene.num_steps))):
            if tr.valid[i, t]:
                dx, dy = tr.x[i, t] - x0, tr.y[i, t] - y0
                fut[k] = (tr.x[i, t] - origin[0], tr.y[i, t] - origin[1], tr.heading[i, t])
                fut_local[k] = (cs * dx + sn * dy, -sn * dx + cs * dy, tr.heading[i, t] - h0)
        out.append((hist, fut, fut_local))
    return out


def featurize_naive(scene):
    raster_map, raster_velocity = raster_naive(scene, FeaturizeConfig().raster)
    c = scene.current_time_index
    origin = (scene.tracks.x[scene.sdc_track_index, c], scene.tracks.y[scene.sdc_track_index, c])
    agents = agents_naive(scene, origin)
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer,
        raster_map=raster_map,
        raster_velocity=raster_velocity,
        history=np.stack([a[0] for a in agents]),
        future=np.stack([a[1] for a in agents]),
        future_local=np.stack([a[2] for a in agents]),
    )
    return buffer.getvalue()


def sparse_naive(raster_map: np.ndarray, raster_velocity: np.ndarray) -> tuple:
    m, v = raster_map.reshape(-1), raster_velocity.reshape(-1)
    mi, vi = np.flatnonzero(m), np.flatnonzero(v)
    return mi, m[mi], vi, v[vi]


def decode_naive(blob: bytes):
    with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
        return {name: npz[name] for name in npz.files}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+")
    parser.add_argument("--records", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=20)
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    config = FeaturizeConfig()
    cols = ("raster", "agents", "sparse", "featurize", "decode")
    print(f"{'scene':<28} " + " ".join(f"{c + ' ms':>12} {'naive':>8}" for c in cols) + f" {'KB':>6} {'naive KB':>9}")
    rows = []
    for path in args.files:
        for record in read_records(path):
            if record.index >= args.records:
                break
            scene = scene_from_scenario_bytes(record.data)
            raster = raster_from_scene(scene, config.raster)
            members = encode_members(sample_from_scene(scene, config))
            blob = featurize_naive(scene)
            naive_repeat = max(3, args.repeat // 5)
            row = {
                "raster": (
                    median_ms(lambda: raster_from_scene(scene, config.raster), args.repeat),
                    median_ms(lambda: raster_naive(scene, config.raster), naive_repeat),
                ),
                "agents": (
                    median_ms(lambda: agent_features_from_scene(scene, raster.center), args.repeat),
                    median_ms(lambda: agents_naive(scene, raster.center), naive_repeat),
                ),
                "sparse": (
                    median_ms(lambda: SparseRaster.from_dense(raster.map, raster.velocity), args.repeat),
                    median_ms(lambda: sparse_naive(raster.map, raster.velocity), args.repeat),
                ),
                "featurize": (
                    median_ms(lambda: encode_members(sample_from_scene(scene, config)), args.repeat),
                    median_ms(lambda: featurize_naive(scene), naive_repeat),
                ),
                "decode": (
                    median_ms(lambda: decode_members(members), args.repeat * 5),
                    median_ms(lambda: decode_naive(blob), args.repeat),
                ),
                "bytes": (sum(len(v) for v in members.values()) / 1e3, len(blob) / 1e3),
            }
            rows.append(row)
            name = f"{path.rsplit('/', 1)[-1][-22:]}#{record.index}"
            print(
                f"{name:<28} "
                + " ".join(f"{row[c][0]:>12.2f} {row[c][1]:>8.2f}" for c in cols)
                + f" {row['bytes'][0]:>6.1f} {row['bytes'][1]:>9.1f}"
            )
    if len(rows) > 1:
        med = {c: tuple(statistics.median(r[c][k] for r in rows) for k in (0, 1)) for c in (*cols, "bytes")}
        print(
            f"{'median':<28} "
            + " ".join(f"{med[c][0]:>12.2f} {med[c][1]:>8.2f}" for c in cols)
            + f" {med['bytes'][0]:>6.1f} {med['bytes'][1]:>9.1f}"
        )
        print("naive/ours: " + ", ".join(f"{c} {med[c][1] / med[c][0]:.1f}x" for c in (*cols, "bytes")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
