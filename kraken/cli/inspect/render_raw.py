"""`kraken inspect render-raw FILE --record N -o FILE.png`: one raw WOMD record as a picture.

Examples:
  kraken inspect render-raw scenario.tfrecord -o raw.png
  kraken inspect render-raw data/synth/training.tfrecord-00000-of-00002 --record 3 --rotate -o r.png
  kraken inspect render-raw data/synth/training.tfrecord-00000-of-00002 --config configs/featurize/200px.toml -o r.png
  kraken inspect render-raw data/synth-tfex/training.tfrecord-00000-of-00002 -o tfex.png

Scenario and tf.Example files are both read (the format of the file's first record, unless
--input-format says); a tf.Example has no speed limits, so its lane_speed_limit channel is
reported absent.

The record is featurized as the pipeline would (kraken.features; with --config, as `kraken
preprocess --config` would) and drawn as `kraken inspect render` draws a stored scene.
"""

from __future__ import annotations

from kraken.cli.inspect._common import emit_json
from kraken.cli.inspect.render import add_picture_args, parse_channels
from kraken.errors import UserError

__all__ = ["add_parser", "run"]


def add_parser(verbs) -> None:
    p = verbs.add_parser("render-raw", help="draw one raw WOMD record to a PNG", description=__doc__.splitlines()[0])
    p.add_argument("file", metavar="FILE", help="WOMD Scenario or tf.Example TFRecord file (plain or GZIP)")
    p.add_argument(
        "--input-format",
        choices=("auto", "scenario", "tf_example"),
        default="auto",
        help="record format (default auto: the file's first record's)",
    )
    p.add_argument("--record", type=int, default=0, help="record index in the file (default 0)")
    p.add_argument(
        "--config",
        metavar="FILE",
        help="featurizer config, TOML (configs/featurize/*.toml; default: the built-in defaults)",
    )
    p.add_argument("--rotate", action="store_true", help="rotate the raster to the SDC heading (over --config)")
    p.add_argument(
        "--split",
        default="training",
        choices=("training", "validation", "testing"),
        help="split of the file (testing: no future)",
    )
    add_picture_args(p)


def run(args) -> int:
    import dataclasses

    from kraken.features import FeaturizeConfig, sample_from_scene
    from kraken.features.config import load_featurize_config
    from kraken.inspect.draw import render_sample, write_png
    from kraken.womd.records import absent_channels, absent_map_fields, resolve_format, scene_from_record
    from kraken.womd.tfrecord import read_records

    channels = parse_channels(args.channels)
    if args.record < 0:
        raise UserError(f"--record should be >= 0, got {args.record}")
    fmt = resolve_format(args.input_format, args.file)
    for record in read_records(args.file):
        if record.index == args.record:
            scene = scene_from_record(
                record.data, fmt, path=args.file, record=record.index, auto=args.input_format == "auto"
            )
            break
    else:
        raise UserError(f"--record should be a record of {args.file}, got {args.record}: past the end")
    config = load_featurize_config(args.config) if args.config else FeaturizeConfig()
    if args.rotate:
        config = dataclasses.replace(config, raster=dataclasses.replace(config.raster, rotate_to_sdc=True))
    absent = absent_channels(fmt)
    sample = sample_from_scene(
        scene,
        config,
        source=args.file,
        record=args.record,
        split=args.split,
        input_format=fmt,
        absent_channels=absent,
        absent_map_fields=absent_map_fields(fmt),
    )
    image = render_sample(
        sample, channels=channels, scale=args.scale, title=f"{sample.scenario_id} #{args.record}", vectors=args.vectors
    )
    write_png(args.out, image)
    report = {
        "scenario_id": sample.scenario_id,
        "record": args.record,
        "out": args.out,
        "width": int(image.shape[1]),
        "height": int(image.shape[0]),
        "agents": sample.num_agents,
        "input_format": fmt,
        "absent_channels": list(absent),
        "vectors": bool(args.vectors),
    }
    if args.json:
        emit_json(report)
    else:
        missing = f"; absent in this format: {', '.join(absent)}" if absent else ""
        print(
            f"{sample.scenario_id} (record {args.record} of {args.file}, {fmt}, {sample.num_agents} agents) -> "
            f"{args.out} ({report['width']}x{report['height']}){missing}"
        )
    return 0
