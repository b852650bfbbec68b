"""`kraken inspect stats OUTPUT`: what a pipeline output's scenes hold, in counts and histograms.

Examples:
  kraken inspect stats data/shards
  kraken inspect stats data/shards --json

Counts of agents by type and split, tracks_to_predict by type and difficulty, agent speed and
history-validity histograms (read from every sample's agents member), per-channel raster
statistics (stats.json, written by the pipeline) and dead-letter errors by reason and stage.
"""

from __future__ import annotations

from kraken.cli.inspect._common import add_json, emit_json, open_output

__all__ = ["add_parser", "run", "format_stats"]


def add_parser(verbs) -> None:
    p = verbs.add_parser(
        "stats",
        help="counts by type and split, histograms, raster statistics, errors",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("output", metavar="OUTPUT", help="pipeline output folder")
    add_json(p)


def _hist_line(counts: dict) -> str:
    total = sum(counts.values()) or 1
    return "  ".join(f"{k}:{v}" for k, v in counts.items()) + f"   (n={sum(counts.values())})" if total else ""


def format_stats(r: dict) -> str:
    lines = [
        f"{r['output']}: {r['scenes']} scenes (" + ", ".join(f"{s} {n}" for s, n in r["scenes_by_split"].items()) + ")"
    ]
    lines.append("agents by type: " + ", ".join(f"{t} {n}" for t, n in r["agents_by_type"].items()))
    ttp = r["tracks_to_predict_by_type_and_difficulty"]
    lines.append(
        "tracks_to_predict: "
        + (", ".join(f"{t} " + "/".join(f"{d} {n}" for d, n in by.items()) for t, by in ttp.items()) or "none")
    )
    lines.append("speed at the current step, m/s:")
    for t, counts in r["speed_histogram_m_s"].items():
        lines.append(f"  {t:<10} {_hist_line(counts)}")
    lines.append("history steps valid:")
    for t, counts in r["history_valid_histogram"].items():
        lines.append(f"  {t:<10} {_hist_line(counts)}")
    if r["raster_channels"]:
        lines.append(f"raster channels ({r['raster_pixels_per_channel']} pixels each; velocity in 0.01 m/s):")
        lines.append(f"  {'channel':<18} {'mean':>10} {'std':>10} {'sum':>14}")
        for name, c in r["raster_channels"].items():
            # Scenes whose input format cannot fill a channel (tf.Example: speed limits) are
            # not in its moments; say so rather than show their zeros as data.
            absent = f"  absent in {c['absent_scenes']} scenes" if c.get("absent_scenes") else ""
            lines.append(f"  {name:<18} {c['mean']:>10.4f} {c['std']:>10.4f} {c['sum']:>14}{absent}")
    if r["member_bytes_per_scene"]:
        lines.append("bytes per scene: " + ", ".join(f"{k} {v:.0f}" for k, v in r["member_bytes_per_scene"].items()))
    if r["errors_by_reason"]:
        lines.append(f"errors ({r['errors']}, dead_letter.jsonl):")
        for kind, by_stage in r["errors_by_reason"].items():
            lines.append(f"  {kind:<16} " + ", ".join(f"{stage} {n}" for stage, n in by_stage.items()))
    else:
        lines.append("errors: none")
    return "\n".join(lines)


def run(args) -> int:
    from kraken.inspect.reports import stats_report

    report = stats_report(open_output(args.output))
    if args.json:
        emit_json(report)
    else:
        print(format_stats(report))
    return 0
