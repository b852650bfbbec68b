"""The `ls`, `show` and `stats` reports of a pipeline output, as JSON-ready dicts."""

from __future__ import annotations

import math
import os

from kraken.format.digest import tree_size
from kraken.format.manifest import FORMAT_SUFFIXES, format_of
from kraken.inspect.output import Output

__all__ = ["ls_report", "show_report", "stats_report", "fmt_bytes", "SPEED_BINS", "TYPE_NAMES"]

# ObjectType codes (kraken.scene.codes), spelled out here so `ls` and `show` need no enum import
# (kraken.scene imports numpy); tests/kraken/scene/test_codes.py holds them to the enum.
TYPE_NAMES = {0: "unset", 1: "vehicle", 2: "pedestrian", 3: "cyclist", 4: "other"}
# Edges of the agent-speed histogram, m/s; the last bin is open.
SPEED_BINS = (0.0, 0.5, 2.0, 5.0, 10.0, 15.0, 20.0, 30.0)


def fmt_bytes(n) -> str:
    """A byte count for people: 1.5 MiB; "-" for unknown."""
    if n is None:
        return "-"
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def _shard_status(out: Output, shard: dict) -> tuple[dict, list[str]]:
    """Bytes per format on disk, and what differs from the manifest (sizes only: no hashing)."""
    sizes, problems = {}, []
    for f in shard["files"]:
        path = out.file_path(f)
        fmt = format_of(f["path"])
        if fmt == "zarr":
            if not os.path.isdir(path):
                problems.append(f"{f['path']} missing")
                continue
            files, size = tree_size(path)
            sizes[fmt] = size
            if files != f.get("files") or size != f["bytes"]:
                problems.append(
                    f"{f['path']} has {files} files, {size} bytes; the manifest says "
                    f"{f.get('files')} files, {f['bytes']} bytes"
                )
        else:
            if not os.path.isfile(path):
                problems.append(f"{f['path']} missing")
                continue
            size = os.path.getsize(path)
            sizes[fmt] = size
            if size != f["bytes"]:
                problems.append(f"{f['path']} is {size} bytes; the manifest says {f['bytes']}")
    if not os.path.isfile(out.summary_path(shard["name"])):
        problems.append(f"{shard['name']}.summary.json missing (the shard is not committed)")
    return sizes, problems


def ls_report(out: Output) -> dict:
    """Splits, shards, scenes, bytes, formats, contract version and config, from the manifest,
    with every shard checked for presence and size against it."""
    m = out.manifest
    totals = m.get("totals", {})
    shards, problems = [], []
    for shard in out.shards:
        sizes, shard_problems = _shard_status(out, shard)
        shards.append(
            {
                "name": shard["name"],
                "scenes": shard["scenes"],
                "errors": shard.get("errors", 0),
                "bytes": sizes,
                "status": "ok" if not shard_problems else "; ".join(shard_problems),
            }
        )
        problems.extend(shard_problems)
    known = {f["path"] for s in out.shards for f in s["files"]}
    extra = []
    if os.path.isdir(out.shards_dir):
        for name in sorted(os.listdir(out.shards_dir)):
            if name.endswith(tuple(FORMAT_SUFFIXES.values())) and name not in known:
                extra.append(name)
    problems.extend(f"{name} is on disk but not in the manifest" for name in extra)
    return {
        "output": out.path,
        "split": m.get("split"),
        "splits": {m.get("split"): totals.get("scenes_out", 0)},
        "contract_version": m.get("contract_version"),
        "manifest_version": m.get("kraken_manifest_version"),
        "code_version": m.get("code_version"),
        "config_hash": m.get("config_hash"),
        "config": m.get("config"),
        "formats": m.get("formats"),
        "scenes_per_shard": m.get("scenes_per_shard"),
        "inputs": len(m.get("inputs", [])),
        "input_bytes": totals.get("input_bytes"),
        "records_in": totals.get("records_in"),
        "scenes": totals.get("scenes_out"),
        "errors": totals.get("errors"),
        "errors_by_kind": totals.get("errors_by_kind", {}),
        "bytes_by_format": totals.get("bytes_by_format", {}),
        "bytes_per_scene": totals.get("bytes_per_scene", {}),
        "num_shards": len(shards),
        "shards": shards,
        "extra_on_disk": extra,
        "problems": problems,
    }


def _flags(sample, i: int) -> list[str]:
    flags = []
    if sample.is_sdc[i]:
        flags.append("sdc")
    if sample.is_predict[i]:
        flags.append(f"predict:{int(sample.difficulty[i])}")
    if sample.is_interest[i]:
        flags.append("interest")
    return flags


def show_report(out: Output, scenario_id: str) -> dict:
    """One scene: its agents table, masks, meta and bytes per member."""
    sample, members, shard = out.sample(scenario_id)
    hist_len = sample.history_valid.shape[1]
    agents = []
    for i in range(sample.num_agents):
        x, y, heading, vx, vy, length, width, _ = (float(v) for v in sample.current[i])
        row = {
            "track_index": int(sample.track_index[i]),
            "id": int(sample.id[i]),
            "type": TYPE_NAMES.get(int(sample.type[i]), str(int(sample.type[i]))),
            "x": round(x, 3),
            "y": round(y, 3),
            "heading": round(heading, 4),
            "speed": round(math.hypot(vx, vy), 3),
            "length": round(length, 2),
            "width": round(width, 2),
            "history_valid": int(sample.history_valid[i].sum()),
            "flags": _flags(sample, i),
        }
        if sample.has_future:
            row["future_valid"] = int(sample.future_valid[i].sum())
        agents.append(row)
    masks = {
        "agents": sample.num_agents,
        "is_sdc": int(sample.is_sdc.sum()),
        "is_predict": int(sample.is_predict.sum()),
        "is_interest": int(sample.is_interest.sum()),
        "difficulty": {str(d): int((sample.difficulty[sample.is_predict] == d).sum()) for d in (1, 2)},
        "history_valid": [int(sample.history_valid.sum()), int(sample.history_valid.size)],
        "history_steps": hist_len,
    }
    if sample.has_future:
        masks["future_valid"] = [int(sample.future_valid.sum()), int(sample.future_valid.size)]
        masks["future_steps"] = sample.future_valid.shape[1]
    member_bytes = {k: len(v) for k, v in sorted(members.items())} if members is not None else None
    return {
        "scenario_id": sample.scenario_id,
        "shard": shard["name"],
        "meta": sample.meta,
        "bytes": member_bytes,
        "total_bytes": sum(member_bytes.values()) if member_bytes else None,
        "masks": masks,
        "vector_map": _vector_map_summary(sample),
        "agents": agents,
    }


def _vector_map_summary(sample) -> dict | None:
    """Features by kind, points, lane links and signal entries of a sample's vector map (None
    without one)."""
    import numpy as np

    from kraken.scene import MapFeatureKind

    rg, signals = sample.roadgraph, sample.signals
    if rg is None:
        return None
    kinds = np.bincount(rg.kind.astype(np.int64), minlength=max(MapFeatureKind) + 1)
    return {
        "features": rg.num_features,
        "by_kind": {MapFeatureKind(k).name.lower(): int(n) for k, n in enumerate(kinds) if n},
        "points": rg.num_points,
        "lane_links": int(len(rg.entry_lanes.values) + len(rg.exit_lanes.values)),
        "neighbors": int(len(rg.left_neighbors.values) + len(rg.right_neighbors.values)),
        "signal_steps": signals.num_steps,
        "signal_entries": int(len(signals.lane.values)),
        "absent": sample.meta.get("absent_map_fields", []),
    }


def _speed_bin(speed: float) -> str:
    for lo, hi in zip(SPEED_BINS, SPEED_BINS[1:]):
        if speed < hi:
            return f"{lo:g}-{hi:g}"
    return f">={SPEED_BINS[-1]:g}"


def stats_report(out: Output) -> dict:
    """Counts by type and split, tracks_to_predict by type and difficulty, raster channel
    statistics (stats.json), speed and history-validity histograms, errors by reason.

    Reads every sample's agents member (not the rasters): seconds for thousands of scenes.
    """
    import numpy as np

    from kraken.format.bundle import decode_bundle
    from kraken.format.members import agents_from_stored

    stats = out.read_json("stats.json", {}) or {}
    speed_bins = [_speed_bin((lo + hi) / 2) for lo, hi in zip(SPEED_BINS, SPEED_BINS[1:])] + [_speed_bin(1e9)]
    speed = {}
    hist_valid = {}
    predict = {}
    agents_by_type: dict[str, int] = {}
    scenes = 0
    for shard, key, members in out.iter_members():
        if "agents.ktb" not in members:
            continue
        agents = agents_from_stored(
            decode_bundle(members["agents.ktb"], where=f"{shard['name']}/{key}.agents.ktb"), f"{shard['name']}/{key}"
        )
        scenes += 1
        types = agents["type"]
        spd = np.hypot(agents["current"][:, 3], agents["current"][:, 4])
        nvalid = agents["history_valid"].sum(axis=1)
        for t in np.unique(types):
            name = TYPE_NAMES.get(int(t), str(int(t)))
            sel = types == t
            agents_by_type[name] = agents_by_type.get(name, 0) + int(sel.sum())
            counts = speed.setdefault(name, {b: 0 for b in speed_bins})
            for s in spd[sel]:
                counts[_speed_bin(float(s))] += 1
            hv = hist_valid.setdefault(name, {})
            for n in nvalid[sel]:
                hv[str(int(n))] = hv.get(str(int(n)), 0) + 1
            p = agents["is_predict"] & sel
            if p.any():
                by_d = predict.setdefault(name, {})
                for d in agents["difficulty"][p]:
                    by_d[f"level_{int(d)}"] = by_d.get(f"level_{int(d)}", 0) + 1
    steps = max((int(k) for h in hist_valid.values() for k in h), default=0)
    hist_valid = {t: {str(k): h.get(str(k), 0) for k in range(steps + 1)} for t, h in sorted(hist_valid.items())}
    errors: dict[str, dict[str, int]] = {}
    for e in out.iter_dead_letters():
        kind = e.get("kind", "?")
        stage = e.get("stage") or "?"
        errors.setdefault(kind, {})
        errors[kind][stage] = errors[kind].get(stage, 0) + 1
    m = out.manifest
    return {
        "output": out.path,
        "scenes": scenes,
        "scenes_by_split": {m.get("split"): scenes},
        "agents_by_type": dict(sorted(agents_by_type.items())),
        "agents_by_type_and_split": {m.get("split"): dict(sorted(agents_by_type.items()))},
        "tracks_to_predict_by_type_and_difficulty": {t: dict(sorted(d.items())) for t, d in sorted(predict.items())},
        "speed_histogram_m_s": dict(sorted(speed.items())),
        "history_valid_histogram": hist_valid,
        "raster_channels": stats.get("raster_channels", {}),
        "raster_pixels_per_channel": stats.get("raster_pixels_per_channel"),
        "member_bytes_per_scene": stats.get("member_bytes_per_scene", {}),
        "errors_by_reason": {k: dict(sorted(v.items())) for k, v in sorted(errors.items())},
        "errors": sum(sum(v.values()) for v in errors.values()),
        "stats_json_scenes": stats.get("scenes"),
    }
