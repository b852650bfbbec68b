"""A finished pipeline output on local disk: its manifest, shard summaries, shards and samples.

The layout and every byte rule are kraken.format's (format/manifest.py: names, manifest,
summaries; format/tar.py: the tar and its member names; format/zarr_store.py; format/digest.py);
this is the lazy, local view of one output that `kraken inspect` works on. Only the standard
library at import time; numpy and zstandard when samples are decoded, zarr only for an output
written without WebDataset tars.
"""

from __future__ import annotations

import json
import os
from typing import Iterator

from kraken.errors import FormatError, UserError
from kraken.format.manifest import MANIFEST, MARKER, SUMMARY_SUFFIX, decode_manifest, shard_file, shards_dir
from kraken.format.tar import read_tar_file, tar_samples

__all__ = ["Output", "iter_tar_members"]


def iter_tar_members(path: str) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {suffix: bytes}) for each sample of a WebDataset tar, in file order.

    Raises:
      FormatError, OSError: the file is missing or not a readable tar.
    """
    return tar_samples(read_tar_file(path))


class Output:
    """A pipeline output folder, read lazily: the manifest at once, everything else on demand.

    Raises:
      ValueError: `path` is not a finished pipeline output (no manifest.json, or not JSON).
    """

    def __init__(self, path: str):
        self.path = str(path).rstrip("/") or "/"
        manifest = os.path.join(self.path, MANIFEST)
        if not os.path.isfile(manifest):
            marker = os.path.exists(os.path.join(self.path, MARKER))
            why = (f"it has {MARKER} but no {MANIFEST}: the run has not finished (resume it)"
                   if marker else f"no {MANIFEST} there")
            raise UserError(f"OUTPUT should be a finished pipeline output folder, got {self.path!r}: {why}")
        with open(manifest, "rb") as f:
            try:
                self.manifest = decode_manifest(f.read(), f"OUTPUT {self.path!r}: {MANIFEST}")
            except FormatError as err:
                raise UserError(str(err)) from None
        self.shards_dir = os.path.join(self.path, shards_dir(self.manifest))
        self._summaries: dict[str, dict | None] = {}

    @property
    def shards(self) -> list[dict]:
        return self.manifest.get("shards", [])

    def file_path(self, entry: dict) -> str:
        """The local path of a manifest shard file entry."""
        return os.path.join(self.shards_dir, entry["path"])

    def tar_path(self, shard: dict) -> str | None:
        f = shard_file(shard, "wds")
        return None if f is None else self.file_path(f)

    def zarr_path(self, shard: dict) -> str | None:
        f = shard_file(shard, "zarr")
        return None if f is None else self.file_path(f)

    def summary_path(self, name: str) -> str:
        return os.path.join(self.shards_dir, name + SUMMARY_SUFFIX)

    def summary(self, name: str, keep: bool = True) -> dict | None:
        """The shard's summary (its commit marker), or None when it is missing or unreadable.

        Kept for the next call unless `keep` is False: a pass over every shard (validate) reads
        each once, and keeping them cost it ~10 MB at 100 shards of 1,000 scenes.
        """
        if name in self._summaries:
            return self._summaries[name]
        try:
            with open(self.summary_path(name), encoding="utf-8") as f:
                summary = json.load(f)
        except (OSError, ValueError):
            summary = None
        if keep:
            self._summaries[name] = summary
        return summary

    def read_json(self, name: str, default=None):
        try:
            with open(os.path.join(self.path, name), encoding="utf-8") as f:
                return json.load(f)
        except FileNotFoundError:
            return default

    def iter_dead_letters(self) -> Iterator[dict]:
        """dead_letter.jsonl, one dict a line, read as it goes ({"_bad_line": text} for a line that
        is not JSON)."""
        path = os.path.join(self.path, self.manifest.get("files", {}).get("dead_letter", "dead_letter.jsonl"))
        if not os.path.isfile(path):
            return
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.strip():
                    try:
                        yield json.loads(line)
                    except ValueError:
                        yield {"_bad_line": line.rstrip("\n")}

    def locate(self, scenario_id: str) -> dict:
        """The manifest entry of the shard holding `scenario_id` (from the shard summaries).

        Raises:
          ValueError: no shard of this output holds it.
        """
        for shard in self.shards:
            summary = self.summary(shard["name"])
            if summary is not None and scenario_id in summary.get("keys", ()):
                return shard
        # No summary lists it: look in the tars themselves (a summary may be missing).
        for shard in self.shards:
            tar = self.tar_path(shard)
            if self.summary(shard["name"]) is None and tar and os.path.isfile(tar):
                if any(k == scenario_id for k, _ in iter_tar_members(tar)):
                    return shard
        total = sum(s.get("scenes", 0) for s in self.shards)
        raise UserError(f"SCENARIO_ID should be a scene of {self.path} ({total} scenes in "
                         f"{len(self.shards)} shards), got {scenario_id!r}: no shard holds it")

    def members(self, shard: dict, scenario_id: str) -> dict[str, bytes] | None:
        """The sample's WebDataset members, or None when the shard has no tar."""
        tar = self.tar_path(shard)
        if tar is None:
            return None
        for key, members in iter_tar_members(tar):
            if key == scenario_id:
                return members
        raise ValueError(f"{tar}: holds no sample {scenario_id!r}, though its summary lists it")

    def sample(self, scenario_id: str):
        """(Sample, {member suffix: bytes} or None, shard entry) of one scene."""
        shard = self.locate(scenario_id)
        members = self.members(shard, scenario_id)
        if members is not None:
            from kraken.format import decode_members

            return decode_members(members, where=f"{shard['name']}/{scenario_id}"), members, shard
        from kraken.format.zarr_store import ZarrShard

        store = ZarrShard(self.zarr_path(shard))
        return store[store.index_of(scenario_id)], None, shard

    def iter_members(self) -> Iterator[tuple[dict, str, dict[str, bytes]]]:
        """(shard entry, key, members) of every sample in the tars, shard by shard."""
        for shard in self.shards:
            tar = self.tar_path(shard)
            if tar is None or not os.path.isfile(tar):
                continue
            for key, members in iter_tar_members(tar):
                yield shard, key, members
