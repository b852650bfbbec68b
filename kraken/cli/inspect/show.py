"""`kraken inspect show OUTPUT SCENARIO_ID`: one scene of an output: agents, masks, meta, bytes.

Examples:
  kraken inspect show data/shards 637f20cafde22ff8
  kraken inspect show data/shards 637f20cafde22ff8 --json

The raster line gives the geometry the sample was made with (size in pixels, metres per pixel,
field of view, global axes or rotated to the SDC's heading); --json has it in meta
(raster_size, raster_resolution, raster_rotate_to_sdc). The vector map line counts its
features by kind, points, lane links and signal states (`kraken inspect render --vectors`
draws it over the raster).

Agents table: track index, WOMD id, type, pose (x, y in the scene frame, m; heading, rad),
speed (m/s), size, history steps valid (of H), future steps valid (of F), and flags: sdc,
predict:DIFFICULTY, interest.
"""

from __future__ import annotations

from kraken.cli.inspect._common import add_json, emit_json, fmt_bytes, open_output
from kraken.format import RasterGeometry

__all__ = ["add_parser", "run", "format_show"]


def add_parser(verbs) -> None:
    p = verbs.add_parser(
        "show", help="one scene: agents table, masks, meta, bytes per member", description=__doc__.splitlines()[0]
    )
    p.add_argument("output", metavar="OUTPUT", help="pipeline output folder")
    p.add_argument("scenario_id", metavar="SCENARIO_ID", help="the WOMD scenario id (the sample key)")
    add_json(p)


def format_show(r: dict) -> str:
    meta, masks = r["meta"], r["masks"]
    lines = [
        f"{r['scenario_id']} in {r['shard']} (split {meta.get('split')}, from {meta.get('source')} "
        f"record {meta.get('record')})",
        f"  meta: contract v{meta.get('contract_version')}, config {meta.get('config_hash')}, origin "
        f"({meta['origin'][0]:.2f}, {meta['origin'][1]:.2f}), raster_angle {meta.get('raster_angle'):.4f}",
        f"  raster: {RasterGeometry.from_meta(meta, r['scenario_id'])}",
    ]
    if r["bytes"]:
        lines.append(
            "  bytes: "
            + ", ".join(f"{k} {fmt_bytes(v)}" for k, v in r["bytes"].items())
            + f", total {fmt_bytes(r['total_bytes'])}"
        )
    hv = masks["history_valid"]
    line = (
        f"  masks: {masks['agents']} agents, sdc {masks['is_sdc']}, predict {masks['is_predict']} "
        f"(level_1 {masks['difficulty']['1']}, level_2 {masks['difficulty']['2']}), interest {masks['is_interest']}, "
        f"history valid {hv[0]}/{hv[1]}"
    )
    if "future_valid" in masks:
        line += f", future valid {masks['future_valid'][0]}/{masks['future_valid'][1]}"
    lines.append(line)
    vm = r.get("vector_map")
    if vm:
        kinds = ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in vm["by_kind"].items())
        lines.append(
            f"  vector map: {vm['features']} features ({kinds}), {vm['points']} points, "
            f"{vm['lane_links']} entry/exit lane links, {vm['neighbors']} neighbours, "
            f"{vm['signal_entries']} signal states in {vm['signal_steps']} history steps"
            + (f"; absent in this format: {', '.join(vm['absent'])}" if vm["absent"] else "")
        )
    has_future = "future_steps" in masks
    lines.append(
        f"  {'track':>5} {'id':>6} {'type':<10} {'x':>8} {'y':>8} {'heading':>7} {'speed':>6} "
        f"{'l x w':>9} {'hist':>5}" + (f" {'fut':>5}" if has_future else "") + "  flags"
    )
    for a in r["agents"]:
        lines.append(
            f"  {a['track_index']:>5} {a['id']:>6} {a['type']:<10} {a['x']:>8.2f} {a['y']:>8.2f} {a['heading']:>7.3f} "
            f"{a['speed']:>6.2f} {a['length']:>4.1f}x{a['width']:<4.1f} {a['history_valid']:>2}/{masks['history_steps']:<2}"
            + (f" {a['future_valid']:>2}/{masks['future_steps']:<2}" if has_future else "")
            + f"  {' '.join(a['flags'])}"
        )
    return "\n".join(lines)


def run(args) -> int:
    from kraken.inspect.reports import show_report

    report = show_report(open_output(args.output), args.scenario_id)
    if args.json:
        emit_json(report)
    else:
        print(format_show(report))
    return 0
