"""`kraken render-raster`: one scenario's bare raster as a PNG, from a raw record or from a shard's sample.

Examples (either environment):
  kraken render-raster data/sample/training.tfrecord-00000-of-00004 --record 3 --rotate -o out.png
  kraken render-raster FILE --channels road_area,lane_direction,vehicle --scale 2 -o out.png
  kraken render-raster data/shards/shards/training-000000.tar --record 2 -o sample.png   # a stored sample
  kraken render-raster data/shards/shards/training-000000.zarr --key 637f20cafde22ff8 -o sample.png

Colours: see kraken/raster/render.py. North is up unless --rotate (then the SDC points right).
`kraken inspect render` draws a sample with agents, tracks, predictions and a legend.
"""

from __future__ import annotations

import argparse

from kraken.errors import UserError

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "render-raster",
        help="one scenario's bare raster as a PNG",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("file", help="WOMD scenario TFRecord file (plain or GZIP), or a shard (.tar / .zarr)")
    parser.add_argument("--record", type=int, default=0, help="record (or sample) index in the file (default 0)")
    parser.add_argument("--key", help="scenario id of the sample to render (shards only)")
    parser.add_argument("-o", "--out", required=True, help="output PNG path")
    parser.add_argument("--channels", help="comma-separated channel names (kraken/raster/channels.py)")
    parser.add_argument("--rotate", action="store_true", help="rotate the raster to the SDC heading")
    parser.add_argument("--scale", type=int, default=1, help="enlarge by this integer factor (nearest)")
    parser.set_defaults(run=run)


def run(args) -> int:
    import numpy as np

    from kraken.raster import Raster, RasterConfig, raster_from_scene, render
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.tfrecord import read_records

    channels = args.channels.split(",") if args.channels else None
    if args.file.endswith((".tar", ".zarr", ".zarr/")):
        sample = _sample_from_shard(args.file, args.record, args.key)
        raster = Raster(
            map=sample.raster_map,
            velocity=sample.raster_velocity,
            center=np.array(sample.meta["origin"]),
            angle=sample.meta["raster_angle"],
        )
        return _write(render(raster, channels), args, f"{sample.scenario_id} (sample of {args.file})")

    for index, record in enumerate(read_records(args.file)):
        if index == args.record:
            scene = scene_from_scenario_bytes(record.data, path=args.file, record=index)
            break
    else:
        raise UserError(f"--record {args.record} is past the end of {args.file}")
    raster = raster_from_scene(scene, RasterConfig(rotate_to_sdc=args.rotate))
    return _write(render(raster, channels), args, f"{scene.scenario_id} (record {args.record} of {args.file})")


def _sample_from_shard(path: str, index: int, key: str | None):
    from kraken.format import decode_members
    from kraken.format.tar import read_tar_file, tar_samples
    from kraken.format.zarr_store import ZarrShard

    if path.rstrip("/").endswith(".zarr"):
        shard = ZarrShard(path.rstrip("/"))
        return shard[shard.index_of(key) if key else index]
    members = dict(tar_samples(read_tar_file(path)))
    keys = list(members)
    chosen = key if key else keys[index]
    return decode_members(members[chosen], where=f"{path}:{chosen}")


def _write(image, args, what: str) -> int:
    import cv2

    if args.scale > 1:
        image = cv2.resize(image, None, fx=args.scale, fy=args.scale, interpolation=cv2.INTER_NEAREST)
    if not cv2.imwrite(args.out, image[:, :, ::-1].copy()):  # imwrite takes BGR
        raise UserError(f"could not write {args.out}")
    print(f"{what} -> {args.out}")
    return 0
