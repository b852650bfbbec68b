"""`validate` and `diff` of pipeline outputs: every problem as one line naming the file and field."""

from __future__ import annotations

import os

import numpy as np

from kraken.errors import FormatError, RecordError
from kraken.format import CONTRACT_VERSION, decode_members
from kraken.format.digest import sha256_file, tree_sha256_of
from kraken.format.ids import first_occurrences, id_keys, key_id
from kraken.format.manifest import dead_letter_sort_key, format_of
from kraken.format.sample import AGENT_ARRAYS, RASTER_ARRAYS
from kraken.inspect.output import Output, iter_tar_members

__all__ = ["validate_output", "diff_outputs", "FLOAT_FIELDS"]

FLOAT_FIELDS = ("current", "history", "future")
_ARRAYS = (*RASTER_ARRAYS, *AGENT_ARRAYS)


def _check_files(out: Output, shard: dict, problems: list[str]) -> None:
    for f in shard["files"]:
        path = out.file_path(f)
        if format_of(f["path"]) == "zarr":
            if not os.path.isdir(path):
                problems.append(f"{f['path']}: missing")
                continue
            digest, files, size = tree_sha256_of(path)
            if (files, size) != (f.get("files"), f["bytes"]):
                problems.append(
                    f"{f['path']}: {files} files, {size} bytes; the manifest says {f.get('files')}, {f['bytes']}"
                )
            if digest != f.get("tree_sha256"):
                problems.append(
                    f"{f['path']}: tree sha256 {digest[:16]}... differs from the manifest's "
                    f"{str(f.get('tree_sha256'))[:16]}..."
                )
        else:
            if not os.path.isfile(path):
                problems.append(f"{f['path']}: missing")
                continue
            if os.path.getsize(path) != f["bytes"]:
                problems.append(f"{f['path']}: {os.path.getsize(path)} bytes; the manifest says {f['bytes']}")
            digest = sha256_file(path)
            if digest != f.get("sha256"):
                problems.append(
                    f"{f['path']}: sha256 {digest[:16]}... differs from the manifest's {str(f.get('sha256'))[:16]}..."
                )


def _check_sample(sample, where: str, manifest: dict, problems: list[str]) -> None:
    meta = sample.meta
    if meta.get("config_hash") != manifest.get("config_hash"):
        problems.append(
            f"{where}: meta.config_hash {meta.get('config_hash')!r}, the manifest's is {manifest.get('config_hash')!r}"
        )
    if meta.get("split") != manifest.get("split"):
        problems.append(f"{where}: meta.split {meta.get('split')!r}, the manifest's is {manifest.get('split')!r}")
    for name in FLOAT_FIELDS:
        value = getattr(sample, name)
        if value is not None and not np.all(np.isfinite(value)):
            problems.append(f"{where}: {name} holds {int((~np.isfinite(value)).sum())} NaN or inf values")
    if int(sample.is_sdc.sum()) != 1:
        problems.append(f"{where}: is_sdc should mark exactly one agent, marks {int(sample.is_sdc.sum())}")
    raster = (manifest.get("config") or {}).get("raster", {}).get("size")
    if raster and sample.raster_map is not None and sample.raster_map.shape[-1] != raster:
        problems.append(f"{where}: raster is {sample.raster_map.shape[-1]} px; the manifest's config says {raster}")


class _SeenIds:
    """The scenario ids validate has met and the shard of each, an `id_keys` array a shard (~20
    bytes an id; a dict of them cost validate ~5 MB more at 100k scenes)."""

    def __init__(self):
        self._keys: list[np.ndarray] = []
        self._shards: list[np.ndarray] = []
        self._names: list[str] = []
        self._index = None  # (sorted distinct keys, the shard of each), made by `repeats`

    def add(self, name: str, ids: list[str]) -> None:
        self._keys.append(id_keys(ids))
        self._shards.append(np.full(len(ids), len(self._names), dtype=np.int32))
        self._names.append(name)

    def repeats(self) -> list[str]:
        """A problem line for every occurrence of an id after its first, in reading order."""
        keys, first = first_occurrences(self._keys)
        shards = np.concatenate(self._shards) if self._shards else np.zeros(0, np.int32)
        again = first != np.arange(len(keys))
        order = np.argsort(keys[~again], kind="stable")
        self._index = (keys[~again][order], shards[~again][order])
        return [
            f"{self._names[shards[i]]}: scenario id {key_id(keys[i])} also in {self._names[shards[first[i]]]}"
            for i in np.flatnonzero(again)
        ]

    def shard_of(self, sid) -> str | None:
        """The shard that holds `sid` first (call `repeats` before), or None."""
        if not isinstance(sid, str):
            return None
        keys, shards = self._index
        key = id_keys([sid]).astype(keys.dtype) if len(keys) else None
        if key is None or len(key[0]) != len(sid.encode("utf-8")) + 1:
            return None  # longer than every id seen
        i = int(np.searchsorted(keys, key[0]))
        return self._names[shards[i]] if i < len(keys) and keys[i] == key[0] else None


def validate_output(out: Output, *, check_zarr: bool = True) -> dict:
    """Checks an output against its manifest and the contract; returns {"problems": [...], ...}."""
    m = out.manifest
    problems: list[str] = []
    if m.get("contract_version") != CONTRACT_VERSION:
        problems.append(
            f"manifest.json: contract_version {m.get('contract_version')!r}; this reader knows {CONTRACT_VERSION}"
        )
    seen = _SeenIds()
    scenes = decoded = 0
    with_dead_letters = []  # shards whose summary lists dead letters
    for shard in out.shards:
        name = shard["name"]
        _check_files(out, shard, problems)
        summary = out.summary(name, keep=False)
        if summary is None:
            problems.append(f"{name}.summary.json: missing or not JSON")
        else:
            if summary.get("scenes") != shard["scenes"]:
                problems.append(
                    f"{name}.summary.json: {summary.get('scenes')} scenes; the manifest says {shard['scenes']}"
                )
            by_path = {f["path"]: f for f in summary.get("files", [])}
            for f in shard["files"]:
                if format_of(f["path"]) != "zarr" and by_path.get(f["path"], {}).get("sha256") != f.get("sha256"):
                    problems.append(f"{name}.summary.json: {f['path']} sha256 differs from the manifest's")
            if summary.get("dead_letter"):
                with_dead_letters.append(name)
        tar = out.tar_path(shard)
        keys = []
        if tar is not None and os.path.isfile(tar):
            try:
                for key, members in iter_tar_members(tar):
                    keys.append(key)
                    where = f"{name}.tar:{key}"
                    try:
                        sample = decode_members(members, where=where)
                    except (FormatError, RecordError, ValueError) as err:
                        problems.append(f"{where}: does not decode ({err})")
                        continue
                    _check_sample(sample, where, m, problems)
                    decoded += 1
            except (FormatError, OSError) as err:  # kraken.format.tar names the file and why
                problems.append(f"{name}.tar: not a readable tar ({type(err).__name__}: {err})")
            if len(keys) != shard["scenes"]:
                problems.append(f"{name}.tar: {len(keys)} samples; the manifest says {shard['scenes']}")
            if summary is not None and keys != summary.get("keys", keys):
                problems.append(f"{name}.tar: sample keys differ from its summary's")
            seen.add(f"{name}.tar", keys)
        zarr = out.zarr_path(shard)
        if check_zarr and zarr is not None and os.path.isdir(zarr):
            zarr_ids = _check_zarr(zarr, name, shard, keys, m, problems)
            if tar is None:
                seen.add(f"{name}.zarr", zarr_ids)
                decoded += len(zarr_ids)
        scenes += shard["scenes"]
    problems.extend(seen.repeats())
    totals = m.get("totals", {})
    if totals.get("scenes_out") != scenes:
        problems.append(f"manifest.json: totals.scenes_out {totals.get('scenes_out')}, its shards hold {scenes}")
    if totals.get("shards") != len(out.shards):
        problems.append(f"manifest.json: totals.shards {totals.get('shards')}, it lists {len(out.shards)}")
    stats = out.read_json("stats.json")
    if stats is None:
        problems.append("stats.json: missing")
    elif stats.get("scenes") != scenes:
        problems.append(f"stats.json: {stats.get('scenes')} scenes; the shards hold {scenes}")
    # One pass over dead_letter.jsonl beside one over the summaries' dead letters: both are in
    # dead_letter_sort_key order (the file is their merge with the whole-file errors), so every
    # summary entry is found or missed without holding either (100k of them took 290 MiB).
    expected = (
        e
        for name in with_dead_letters
        for e in sorted((out.summary(name, keep=False) or {}).get("dead_letter", []), key=dead_letter_sort_key)
    )
    want = next(expected, None)
    kinds: dict[str, int] = {}
    lines = lost = 0
    previous = None
    for i, e in enumerate(out.iter_dead_letters()):
        lines += 1
        if "_bad_line" in e:
            problems.append(f"dead_letter.jsonl: line {i + 1} is not JSON")
            continue
        if e.get("kind") not in RecordError.KINDS:
            problems.append(
                f"dead_letter.jsonl: line {i + 1} has kind {e.get('kind')!r}, not one of {RecordError.KINDS}"
            )
        kinds[e.get("kind")] = kinds.get(e.get("kind"), 0) + 1
        held = seen.shard_of(e.get("scenario_id"))
        if held is not None and "kept_copy" not in e:  # a copy left out names the copy that is in
            problems.append(f"dead_letter.jsonl: line {i + 1}: scenario {e['scenario_id']} failed but is in {held}")
        if held is None and e.get("kind") == "duplicate":
            problems.append(
                f"dead_letter.jsonl: line {i + 1}: a duplicate of scenario {e.get('scenario_id')}, "
                f"whose kept copy ({e.get('kept_copy')}) no shard holds"
            )
        key = dead_letter_sort_key(e)
        if previous is not None and key < previous:
            problems.append(f"dead_letter.jsonl: line {i + 1} is out of order (lines are sorted by source, record)")
        previous = key
        while want is not None and dead_letter_sort_key(want) < key:
            lost += 1
            want = next(expected, None)
        if want is not None and _same_entry(want, e):
            want = next(expected, None)
    lost += (want is not None) + sum(1 for _ in expected)
    if totals.get("errors") != lines:
        problems.append(f"dead_letter.jsonl: {lines} entries; the manifest counts {totals.get('errors')} errors")
    if totals.get("errors_by_kind", {}) != dict(sorted(kinds.items())):
        problems.append(
            f"dead_letter.jsonl: kinds {dict(sorted(kinds.items()))}; the manifest says {totals.get('errors_by_kind')}"
        )
    if lost:
        problems.append(f"dead_letter.jsonl: lacks {lost} entries of the shard summaries")
    return {
        "output": out.path,
        "shards": len(out.shards),
        "scenes": scenes,
        "scenes_decoded": decoded,
        "dead_letters": lines,
        "ok": not problems,
        "problems": problems,
    }


def _same_entry(a: dict, b: dict) -> bool:
    return sorted((k, str(v)) for k, v in a.items()) == sorted((k, str(v)) for k, v in b.items())


def _check_zarr(path, name, shard, keys, manifest, problems) -> list[str]:
    """Checks one Zarr store; returns the scenario ids of its samples that decode."""
    ids: list[str] = []
    try:
        from kraken.format.zarr_store import ZarrShard

        store = ZarrShard(path)
    except ImportError:
        return ids  # no zarr in this environment: the checksums above still cover the store
    except (FormatError, ValueError) as err:
        problems.append(f"{name}.zarr: {err}")
        return ids
    if len(store) != shard["scenes"]:
        problems.append(f"{name}.zarr: {len(store)} samples; the manifest says {shard['scenes']}")
    if keys and store.scenario_ids != keys:
        problems.append(f"{name}.zarr: scenario ids differ from the tar's")
    for i in range(len(store)):
        where = f"{name}.zarr[{i}]"
        try:
            sample = store[i]
        except Exception as err:  # zarr and numcodecs raise several types for damaged chunks
            problems.append(f"{where}: does not decode ({type(err).__name__}: {err})")
            continue
        _check_sample(sample, where, manifest, problems)
        ids.append(sample.scenario_id)
    return ids


def _samples(out: Output) -> dict:
    """scenario id -> (shard name, members) of every sample in the tars."""
    return {key: (shard["name"], members) for shard, key, members in out.iter_members()}


def _field_diff(name: str, a, b) -> dict | None:
    if a is None and b is None:
        return None
    if a is None or b is None:
        return {"field": name, "what": "present in one only"}
    if a.shape != b.shape or a.dtype != b.dtype:
        return {"field": name, "what": f"{a.dtype} {a.shape} vs {b.dtype} {b.shape}"}
    if np.array_equal(a, b):
        return None
    differ = int((a != b).sum())
    out = {"field": name, "what": "values", "elements_differ": differ, "elements": int(a.size)}
    if a.dtype.kind in "fiu":
        d = np.abs(a.astype(np.float64) - b.astype(np.float64))
        out["max_abs_diff"] = float(np.nanmax(d))
        out["mean_abs_diff"] = float(np.nanmean(d))
    return out


def diff_outputs(a: Output, b: Output, *, limit: int = 0) -> dict:
    """Which scenes two outputs share, and for those whose bytes differ, which fields and how much."""
    sa, sb = _samples(a), _samples(b)
    only_a, only_b = sorted(set(sa) - set(sb)), sorted(set(sb) - set(sa))
    common = sorted(set(sa) & set(sb))
    differ, identical = [], 0
    for sid in common:
        ma, mb = sa[sid][1], sb[sid][1]
        if ma == mb:
            identical += 1
            continue
        try:
            x = decode_members(ma, where=f"A {sa[sid][0]}/{sid}")
            y = decode_members(mb, where=f"B {sb[sid][0]}/{sid}")
        except (FormatError, ValueError) as err:
            differ.append(
                {
                    "scenario_id": sid,
                    "shard_a": sa[sid][0],
                    "shard_b": sb[sid][0],
                    "fields": [{"field": "decode", "what": f"does not decode: {err}"}],
                }
            )
            continue
        fields = []
        for key in sorted(set(x.meta) | set(y.meta)):
            if x.meta.get(key) != y.meta.get(key):
                fields.append({"field": f"meta.{key}", "what": f"{x.meta.get(key)!r} vs {y.meta.get(key)!r}"})
        if x.num_agents != y.num_agents or not np.array_equal(x.id, y.id):
            fields.append(
                {
                    "field": "agents",
                    "what": f"{x.num_agents} vs {y.num_agents} agents",
                    "only_a": sorted(set(x.id.tolist()) - set(y.id.tolist()))[:20],
                    "only_b": sorted(set(y.id.tolist()) - set(x.id.tolist()))[:20],
                }
            )
            names = ("raster_map", "raster_velocity")
        else:
            names = _ARRAYS
        for name in names:
            d = _field_diff(name, getattr(x, name), getattr(y, name))
            if d:
                fields.append(d)
        if not fields:  # same content, different bytes (e.g. compression): say so
            fields.append({"field": "members", "what": "bytes differ, decoded content equal"})
        differ.append({"scenario_id": sid, "shard_a": sa[sid][0], "shard_b": sb[sid][0], "fields": fields})
        if limit and len(differ) >= limit:
            break
    config = {}
    for key in ("config_hash", "contract_version", "split", "formats", "scenes_per_shard"):
        if a.manifest.get(key) != b.manifest.get(key):
            config[key] = [a.manifest.get(key), b.manifest.get(key)]
    return {
        "a": a.path,
        "b": b.path,
        "scenes_a": len(sa),
        "scenes_b": len(sb),
        "only_in_a": only_a,
        "only_in_b": only_b,
        "common": len(common),
        "identical": identical,
        "differ": differ,
        "manifest_differs": config,
        "same": not (only_a or only_b or differ),
    }
