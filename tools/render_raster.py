"""Render one scenario's raster to a PNG, to look at: from a raw record or from a shard's sample.

Usage (either environment):
  python tools/render_raster.py "$KRAKEN_WOMD_RECORD" -o /tmp/raster_real.png
  python tools/render_raster.py data/synth/training.tfrecord-00000-of-00002 --record 3 --rotate -o out.png
  python tools/render_raster.py FILE --channels road_area,lane_direction,vehicle --scale 2 -o out.png
  python tools/render_raster.py data/shards/training-000000.tar --record 2 -o sample.png   # a stored sample
  python tools/render_raster.py data/shards/training-000000.zarr --key 637f20cafde22ff8 -o sample.png

Colours: see kraken/raster/render.py. North is up unless --rotate (then the SDC points right).
"""

from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np

from kraken.format import decode_members
from kraken.format.tar import read_tar_file, tar_samples
from kraken.format.zarr_store import ZarrShard
from kraken.raster import CHANNEL_NAMES, Raster, RasterConfig, raster_from_scene, render
from kraken.womd.decode import scene_from_scenario_bytes
from kraken.womd.tfrecord import read_records


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file", help="WOMD scenario TFRecord file (plain or GZIP), or a shard (.tar / .zarr)")
    parser.add_argument("--record", type=int, default=0, help="record (or sample) index in the file (default 0)")
    parser.add_argument("--key", help="scenario id of the sample to render (shards only)")
    parser.add_argument("-o", "--out", required=True, help="output PNG path")
    parser.add_argument("--channels", help=f"comma-separated channel names, from: {', '.join(CHANNEL_NAMES)}")
    parser.add_argument("--rotate", action="store_true", help="rotate the raster to the SDC heading")
    parser.add_argument("--scale", type=int, default=1, help="enlarge by this integer factor (nearest)")
    args = parser.parse_args(argv)
    channels = args.channels.split(",") if args.channels else None
    if args.file.endswith((".tar", ".zarr", ".zarr/")):
        sample = _sample_from_shard(args.file, args.record, args.key)
        raster = Raster(map=sample.raster_map, velocity=sample.raster_velocity,
                        center=np.array(sample.meta["origin"]), angle=sample.meta["raster_angle"])
        return _write(render(raster, channels), args, f"{sample.scenario_id} (sample of {args.file})")

    for index, record in enumerate(read_records(args.file)):
        if index == args.record:
            scene = scene_from_scenario_bytes(record.data, path=args.file, record=index)
            break
    else:
        print(f"render_raster: --record {args.record} is past the end of {args.file}", file=sys.stderr)
        return 2
    raster = raster_from_scene(scene, RasterConfig(rotate_to_sdc=args.rotate))
    return _write(render(raster, channels), args, f"{scene.scenario_id} (record {args.record} of {args.file})")


def _sample_from_shard(path: str, index: int, key: str | None):
    if path.rstrip("/").endswith(".zarr"):
        shard = ZarrShard(path.rstrip("/"))
        return shard[shard.index_of(key) if key else index]
    members = dict(tar_samples(read_tar_file(path)))
    keys = list(members)
    chosen = key if key else keys[index]
    return decode_members(members[chosen], where=f"{path}:{chosen}")


def _write(image, args, what: str) -> int:
    if args.scale > 1:
        image = cv2.resize(image, None, fx=args.scale, fy=args.scale, interpolation=cv2.INTER_NEAREST)
    if not cv2.imwrite(args.out, image[:, :, ::-1].copy()):  # imwrite takes BGR
        print(f"render_raster: could not write {args.out}", file=sys.stderr)
        return 2
    print(f"{what} -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
