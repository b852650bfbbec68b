"""A finished pipeline output on local disk: its manifest, shard summaries, shards and samples.

Layout (pipelines/manifest.py, pipelines/write.py):
    OUTPUT/kraken-output.json, manifest.json, stats.json, dead_letter.jsonl
    OUTPUT/shards/{split}-{shard:06d}.tar, .zarr/, .summary.json
Only the standard library at import time; numpy and zstandard when samples are decoded, zarr
only for an output written without WebDataset tars.
"""

from __future__ import annotations

import hashlib
import json
import os
import tarfile
from typing import Iterator

__all__ = ["Output", "iter_tar_members", "tree_files", "tree_sha256", "tree_sha256_of", "sha256_file",
           "split_member_name"]


def split_member_name(name: str) -> tuple[str, str]:
    """'dir/<key>.<suffix>' -> (key, suffix): WebDataset splits at the base name's first dot."""
    key, _, suffix = name.rpartition("/")[2].partition(".")
    return key, suffix


def iter_tar_members(path: str) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {suffix: bytes}) for each sample of a WebDataset tar, in file order.

    Raises:
      tarfile.TarError, OSError: the file is missing or not a readable tar.
    """
    key, members = None, {}
    with tarfile.open(path, mode="r:") as tar:
        for info in tar:
            if not info.isfile():
                continue
            k, suffix = split_member_name(info.name)
            if k != key and key is not None:
                yield key, members
                members = {}
            key = k
            members[suffix] = tar.extractfile(info).read()
    if key is not None:
        yield key, members


def sha256_file(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def tree_files(root: str) -> list[tuple[str, str]]:
    """(path relative to root's parent, full path) of every file under root, sorted by path."""
    prefix = os.path.basename(root.rstrip("/"))
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in filenames:
            full = os.path.join(dirpath, name)
            out.append((f"{prefix}/{os.path.relpath(full, root).replace(os.sep, '/')}", full))
    return sorted(out)


def tree_sha256(entries) -> str:
    """One digest for a folder (a manifest's `tree_sha256` of a Zarr store): sha256 over
    'path sha256\n' lines of its files, in path order; entries are (path, sha256) pairs."""
    lines = "".join(f"{path} {digest}\n" for path, digest in sorted(entries))
    return hashlib.sha256(lines.encode()).hexdigest()


def tree_sha256_of(root: str) -> tuple[str, int, int]:
    """(tree sha256, files, bytes) of a folder on disk."""
    files = tree_files(root)
    digest = tree_sha256((rel, sha256_file(full)) for rel, full in files)
    return digest, len(files), sum(os.path.getsize(f) for _, f in files)


def tree_size(root: str) -> tuple[int, int]:
    """(files, bytes) under a folder, without reading them."""
    files = tree_files(root)
    return len(files), sum(os.path.getsize(f) for _, f in files)


class Output:
    """A pipeline output folder, read lazily: the manifest at once, everything else on demand.

    Raises:
      ValueError: `path` is not a finished pipeline output (no manifest.json, or not JSON).
    """

    def __init__(self, path: str):
        self.path = str(path).rstrip("/") or "/"
        manifest = os.path.join(self.path, "manifest.json")
        if not os.path.isfile(manifest):
            marker = os.path.exists(os.path.join(self.path, "kraken-output.json"))
            why = ("it has kraken-output.json but no manifest.json: the run has not finished (resume it)"
                   if marker else "no manifest.json there")
            raise ValueError(f"OUTPUT should be a finished pipeline output folder, got {self.path!r}: {why}")
        try:
            with open(manifest, encoding="utf-8") as f:
                self.manifest = json.load(f)
        except ValueError as err:
            raise ValueError(f"OUTPUT {self.path!r}: manifest.json is not JSON ({err})") from None
        self.shards_dir = os.path.join(self.path, "shards")
        self._summaries: dict[str, dict | None] = {}

    @property
    def shards(self) -> list[dict]:
        return self.manifest.get("shards", [])

    def file_path(self, entry: dict) -> str:
        """The local path of a manifest shard file entry."""
        return os.path.join(self.shards_dir, entry["path"])

    def tar_path(self, shard: dict) -> str | None:
        for f in shard["files"]:
            if f["path"].endswith(".tar"):
                return self.file_path(f)
        return None

    def zarr_path(self, shard: dict) -> str | None:
        for f in shard["files"]:
            if f["path"].endswith(".zarr"):
                return self.file_path(f)
        return None

    def summary(self, name: str) -> dict | None:
        """The shard's summary (its commit marker), or None when it is missing or unreadable."""
        if name not in self._summaries:
            try:
                with open(os.path.join(self.shards_dir, name + ".summary.json"), encoding="utf-8") as f:
                    self._summaries[name] = json.load(f)
            except (OSError, ValueError):
                self._summaries[name] = None
        return self._summaries[name]

    def read_json(self, name: str, default=None):
        try:
            with open(os.path.join(self.path, name), encoding="utf-8") as f:
                return json.load(f)
        except FileNotFoundError:
            return default

    def dead_letters(self) -> list[dict]:
        """dead_letter.jsonl, one dict per line ({"_bad_line": text} for a line that is not JSON)."""
        path = os.path.join(self.path, self.manifest.get("files", {}).get("dead_letter", "dead_letter.jsonl"))
        if not os.path.isfile(path):
            return []
        out = []
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.strip():
                    try:
                        out.append(json.loads(line))
                    except ValueError:
                        out.append({"_bad_line": line.rstrip("\n")})
        return out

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
        raise ValueError(f"SCENARIO_ID should be a scene of {self.path} ({total} scenes in "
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
