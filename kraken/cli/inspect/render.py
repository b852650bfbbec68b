"""`kraken inspect render OUTPUT SCENARIO_ID -o FILE.png`: one scene of an output as a picture.

Examples:
  kraken inspect render data/shards 637f20cafde22ff8 -o scene.png
  kraken inspect render data/shards 637f20cafde22ff8 -o scene.png --predictions preds.ktb
  kraken inspect render data/shards 637f20cafde22ff8 -o v.png --channels road_area,lane_direction,vehicle_vx
  kraken inspect render data/shards 637f20cafde22ff8 -o map.png --vectors

Map channels in colour (kraken/raster/render.py), agent boxes by type with a heading tick,
history and ground-truth future of the SDC, the tracks to predict and the objects of interest,
predicted modes with probabilities (--predictions, a kraken.format.predictions file), a
scale bar and a legend. North is up unless the output's rasters are rotated to the SDC.
--vectors draws the sample's vector map over the channels: every map feature's polyline or
polygon, stop signs, and the signal states of the current step at their stop points. A sample
without rasters (vector maps only) is drawn over its raster drawn again from the vectors.
"""

from __future__ import annotations

from kraken.cli.inspect._common import add_json, emit_json, open_output
from kraken.errors import UserError

__all__ = ["add_parser", "run", "add_picture_args", "parse_channels"]


def add_picture_args(p) -> None:
    p.add_argument("-o", "--out", required=True, metavar="FILE.png", help="PNG to write")
    p.add_argument(
        "--channels",
        help="comma-separated raster channels to paint under the agents "
        "(default: road_area,crosswalk,speed_bump,lane,lane_available,stop_sign)",
    )
    p.add_argument("--scale", type=int, default=2, help="enlarge the 400 px raster this many times (default 2)")
    p.add_argument(
        "--vectors",
        action="store_true",
        help="draw the vector map (lanes, road lines and edges, polygons, stop signs, signals) over the raster",
    )
    add_json(p)


def parse_channels(text: str | None):
    if text is None:
        return None
    from kraken.raster import CHANNEL_NAMES

    names = [c.strip() for c in text.split(",") if c.strip()]
    unknown = [n for n in names if n not in CHANNEL_NAMES]
    if unknown or not names:
        raise UserError(f"--channels should be comma-separated names from {', '.join(CHANNEL_NAMES)}; got {text!r}")
    return names


def add_parser(verbs) -> None:
    p = verbs.add_parser("render", help="draw one scene of an output to a PNG", description=__doc__.splitlines()[0])
    p.add_argument("output", metavar="OUTPUT", help="pipeline output folder")
    p.add_argument("scenario_id", metavar="SCENARIO_ID", help="the WOMD scenario id")
    p.add_argument("--predictions", metavar="FILE", help="a prediction file (.ktb) to draw the modes of")
    add_picture_args(p)


def run(args) -> int:
    from kraken.inspect.draw import predictions_for_sample, render_sample, write_png

    channels = parse_channels(args.channels)
    out = open_output(args.output)
    sample, _, shard = out.sample(args.scenario_id)
    if args.vectors and not sample.has_vectors:
        raise UserError(
            f"--vectors needs samples with a vector map; {sample.scenario_id} holds "
            f"{', '.join(sample.contents)} only (meta.contents)"
        )
    preds, note = None, None
    if args.predictions:
        from kraken.format.predictions import read_predictions

        preds, note = predictions_for_sample(read_predictions(args.predictions), sample)
    image = render_sample(
        sample, channels=channels, predictions=preds, scale=args.scale, note=note, vectors=args.vectors
    )
    write_png(args.out, image)
    report = {
        "scenario_id": sample.scenario_id,
        "shard": shard["name"],
        "out": args.out,
        "width": int(image.shape[1]),
        "height": int(image.shape[0]),
        "agents": sample.num_agents,
        "predicted_agents": 0 if preds is None else int(len(preds[0])),
        "note": note,
        "vectors": bool(args.vectors),
    }
    if args.json:
        emit_json(report)
    else:
        print(
            f"{sample.scenario_id} ({shard['name']}, {sample.num_agents} agents"
            f"{', ' + note if note else ''}) -> {args.out} ({report['width']}x{report['height']})"
        )
    return 0
