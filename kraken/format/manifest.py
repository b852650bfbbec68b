"""The output layout of a pipeline run: file and shard names, the shard summary, the manifest.

OUTPUT/
    kraken-output.json      MARKER: the run's identity, written first (pipelines/manifest.py)
    manifest.json           MANIFEST (build_manifest): inputs, every shard (scenes, first record,
                            each file with bytes and sha256; a Zarr store as its file count,
                            bytes and tree_sha256, kraken.format.digest), totals, config and its
                            hash, code and contract version. Written last; no timestamps.
    stats.json, dead_letter.jsonl
    shards/{split}-{shard:06d}.tar            shard_name(); kraken.format.tar
    shards/{split}-{shard:06d}.zarr/          kraken.format.zarr_store
    shards/{split}-{shard:06d}.summary.json   the shard's summary, its commit marker: scenes,
                            keys, every file (a Zarr store as one entry, fold_store_files),
                            statistics, dead letters (compact_summary leaves out the keys and
                            dead letters)

Every JSON file of the layout is `encode_json` (sorted keys, indent 1, a final newline);
dead_letter.jsonl one `json.dumps(entry, sort_keys=True)` a line, in dead_letter_sort_key
order. The manifest is read back with decode_manifest and shard_paths (stdlib only: the
training side reads it without Beam).
"""

from __future__ import annotations

import heapq
import json
from collections.abc import Iterable, Iterator

from kraken.errors import FormatError
from kraken.format.digest import tree_sha256

__all__ = [
    "MANIFEST",
    "MANIFEST_VERSION",
    "MARKER",
    "SHARDS_DIR",
    "SUMMARY_SUFFIX",
    "FORMAT_SUFFIXES",
    "build_manifest",
    "compact_summary",
    "fold_store_files",
    "sorted_dead_letters",
    "dead_letter_sort_key",
    "decode_manifest",
    "encode_json",
    "format_of",
    "shard_file",
    "shard_name",
    "shard_paths",
    "shards_dir",
]

MANIFEST_VERSION = 1
MANIFEST = "manifest.json"
MARKER = "kraken-output.json"
SHARDS_DIR = "shards"
SUMMARY_SUFFIX = ".summary.json"
FORMAT_SUFFIXES = {"wds": ".tar", "zarr": ".zarr"}  # --formats -> the shard file's suffix


def shard_name(split: str, shard: int) -> str:
    """The base name of a shard's files: `{split}-{shard:06d}` (then .tar, .zarr, .summary.json)."""
    return f"{split}-{shard:06d}"


def format_of(path: str) -> str:
    """The format of a manifest file entry's path: "zarr" for a store, else "wds"."""
    return "zarr" if path.endswith(FORMAT_SUFFIXES["zarr"]) else "wds"


def encode_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, indent=1) + "\n"


def dead_letter_sort_key(entry: dict) -> tuple:
    record = entry.get("record")
    return (
        entry.get("source") or "",
        -1 if record is None else record,
        entry.get("stage") or "",
        entry.get("kind") or "",
        entry.get("message") or "",
    )


def compact_summary(summary: dict) -> dict:
    """What the manifest needs of a shard summary: the same without the scenario ids (`keys`)
    and the dead letters (their count and kinds instead), with a Zarr store's file list folded
    into one entry (summaries written before the store was folded there list every file).
    Readers and the manifest step take the ids and dead letters from the summary file. The
    summaries of every shard meet in one place to make the manifest, and pass through the
    launcher on the local runner; compacted, their size grows with the shards, not with the
    scenes or the bad records. Idempotent."""
    compact = {k: v for k, v in summary.items() if k not in ("keys", "dead_letter")}
    if "dead_letter" in summary:
        kinds: dict[str, int] = {}
        for e in summary["dead_letter"]:
            kinds[e["kind"]] = kinds.get(e["kind"], 0) + 1
        compact["dead_letters"] = len(summary["dead_letter"])
        compact["dead_letter_kinds"] = dict(sorted(kinds.items()))
        compact["identical_duplicates"] = sum(
            e["kind"] == "duplicate" and e.get("identical") is True for e in summary["dead_letter"]
        )
    return {**compact, "files": fold_store_files(summary["files"])}


def fold_store_files(files: list[dict]) -> list[dict]:
    """A file list ({"path", "bytes", "sha256"}) with a Zarr store's files ("NAME.zarr/...")
    folded into one entry: {"path": "NAME.zarr", "bytes", "files", "tree_sha256"}
    (kraken.format.digest). Idempotent."""
    zarr = [f for f in files if ".zarr/" in f["path"]]
    if not zarr:
        return files
    folded = {
        "path": zarr[0]["path"].split("/")[0],
        "bytes": sum(f["bytes"] for f in zarr),
        "files": len(zarr),
        "tree_sha256": tree_sha256((f["path"], f["sha256"]) for f in zarr),
    }
    return [f for f in files if ".zarr/" not in f["path"]] + [folded]


def _shard_entry(summary: dict, first_record: int) -> dict:
    compact = compact_summary(summary)
    files = [{k: f[k] for k in ("path", "bytes", "sha256", "files", "tree_sha256") if k in f} for f in compact["files"]]
    return {
        "shard": summary["shard"],
        "name": summary["name"],
        "scenes": summary["scenes"],
        "errors": compact["dead_letters"],
        "first_record": first_record,
        "files": sorted(files, key=lambda f: f["path"]),
    }


def sorted_dead_letters(shard_dead_letters: Iterable[list[dict]], file_errors: list[dict]) -> Iterator[dict]:
    """The run's dead letters in dead_letter_sort_key order, streaming.

    Args:
      shard_dead_letters: each shard's dead letters (its summary's, sorted), in shard order.
        Shards are contiguous runs of the sorted input, so their concatenation is sorted.
      file_errors: dead letters of whole input files (any order).
    """
    shards = (e for dead in shard_dead_letters for e in dead)
    return heapq.merge(sorted(file_errors, key=dead_letter_sort_key), shards, key=dead_letter_sort_key)


def build_manifest(
    identity: dict, header: dict, summaries: list[dict], file_errors: list[dict], layout, stats: dict
) -> dict:
    """The manifest, from everything the run produced.

    Args:
      identity: the run's marker (its "inputs": (path, bytes) pairs).
      header: the manifest's fields before "inputs" (config, versions, split, ...).
      summaries: every shard's summary (compacted or not).
      file_errors: dead letters of whole input files.
      layout: the run's shard layout (pipelines.shard.ShardLayout: num_shards,
        scenes_per_shard, files, total).
      stats: the finalized statistics.

    Raises:
      RuntimeError: a planned shard has no summary (a bug: every shard is written or skipped).
    """
    by_shard = {s["shard"]: compact_summary(s) for s in summaries}
    missing = [i for i in range(layout.num_shards) if i not in by_shard]
    if missing or len(by_shard) != layout.num_shards:
        raise RuntimeError(f"shards {missing[:10]} of {layout.num_shards} have no summary")
    shards = [_shard_entry(by_shard[i], i * layout.scenes_per_shard) for i in range(layout.num_shards)]
    scenes = sum(s["scenes"] for s in shards)
    bytes_by_format: dict[str, int] = {}
    for s in shards:
        for f in s["files"]:
            fmt = format_of(f["path"])
            bytes_by_format[fmt] = bytes_by_format.get(fmt, 0) + f["bytes"]
    kinds: dict[str, int] = {}
    for e in file_errors:
        kinds[e["kind"]] = kinds.get(e["kind"], 0) + 1
    for s in by_shard.values():
        for kind, n in s["dead_letter_kinds"].items():
            kinds[kind] = kinds.get(kind, 0) + n
    errors = len(file_errors) + sum(s["dead_letters"] for s in by_shard.values())
    identical = sum(s.get("identical_duplicates", 0) for s in by_shard.values())
    inputs = [
        {"path": path, "bytes": size, "records": slots, "compression": compression}
        for (path, size), (_, compression, slots) in zip(identity["inputs"], layout.files)
    ]
    manifest = {
        "kraken_manifest_version": MANIFEST_VERSION,
        **header,
        "inputs": inputs,
        "totals": {
            "input_files": len(inputs),
            "input_bytes": sum(i["bytes"] for i in inputs),
            "records_in": layout.total,
            "scenes_out": scenes,
            "errors": errors,
            "errors_by_kind": dict(sorted(kinds.items())),
            "slow_decodes": stats.get("slow_decodes", 0),
            "duplicates": kinds.get("duplicate", 0),
            "duplicates_by_content": {"identical": identical, "differing": kinds.get("duplicate", 0) - identical},
            "shards": len(shards),
            "bytes_by_format": dict(sorted(bytes_by_format.items())),
            "bytes_per_scene": {k: (v / scenes if scenes else 0.0) for k, v in sorted(bytes_by_format.items())},
            "scenes_by_input_format": stats.get("input_formats", {}),
            "absent_channel_scenes": stats.get("absent_channel_scenes", {}),
        },
        "files": {"stats": "stats.json", "dead_letter": "dead_letter.jsonl", "shards": SHARDS_DIR + "/"},
        "shards": shards,
    }
    if stats["scenes"] != scenes:
        raise RuntimeError(f"the statistics count {stats['scenes']} scenes, the shards {scenes}")
    return manifest


def decode_manifest(text: str | bytes, where: str = MANIFEST) -> dict:
    """A manifest's JSON, checked to be one of this version (the contract version is the
    caller's to check: a reader refuses it, `kraken inspect validate` reports it).

    Raises:
      FormatError: not JSON, not an object, or another manifest version (naming `where`).
    """
    try:
        manifest = json.loads(text)
    except ValueError as err:
        raise FormatError(f"{where}: not JSON ({err})") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("shards", []), list):
        raise FormatError(f"{where}: should be a JSON object with a list of shards")
    version = manifest.get("kraken_manifest_version")
    if version != MANIFEST_VERSION:
        raise FormatError(f"{where}: kraken_manifest_version should be {MANIFEST_VERSION}, got {version!r}")
    return manifest


def shard_file(shard: dict, fmt: str) -> dict | None:
    """The file entry of a manifest shard in one format ("wds" or "zarr"), or None."""
    suffix = FORMAT_SUFFIXES[fmt]
    return next((f for f in shard["files"] if f["path"].endswith(suffix)), None)


def shards_dir(manifest: dict) -> str:
    """The folder of the shards, relative to the manifest's ("shards")."""
    return manifest.get("files", {}).get("shards", SHARDS_DIR + "/").rstrip("/")


def shard_paths(manifest: dict, fmt: str) -> list[tuple[str, int]]:
    """(path relative to the manifest's folder, scenes) of every shard file of one format.

    Raises:
      ValueError: fmt is not "wds" or "zarr".
    """
    if fmt not in FORMAT_SUFFIXES:
        raise ValueError(f"fmt should be one of {tuple(FORMAT_SUFFIXES)}, got {fmt!r}")
    folder = shards_dir(manifest)
    out = []
    for entry in manifest["shards"]:
        f = shard_file(entry, fmt)
        if f is not None:
            out.append((f"{folder}/{f['path']}", int(entry["scenes"])))
    return out
