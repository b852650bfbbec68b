"""A finished pipeline output, local or on an object store: its manifest, shard summaries, shards and samples.

The layout and every byte rule are kraken.format's (format/manifest.py: names, manifest,
summaries; format/tar.py: the tar and its member names; format/zarr_store.py; format/digest.py);
this is the lazy view of one output that `kraken inspect` works on. Only the standard library
at import time; numpy and zstandard when samples are decoded, zarr only for an output written
without WebDataset tars.

An output at a URL (`s3://bucket/run`, `gs://...`: any fsspec scheme whose package is
installed, s3fs for s3://) is read through a local mirror: its objects are listed once when it
is opened, and each file is fetched into a temporary folder the first time it is asked for
(`file_path`, `summary_path`), so that every reader works on local paths as for a local output.
A file the listing does not hold stays missing in the mirror (the readers report it as
missing); objects under shards/ that the manifest does not name are mirrored as empty
placeholders, so that `ls` names them without fetching them. The mirror goes when the Output
does. Credentials and endpoint: the store's usual configuration (for S3 the AWS_* variables,
AWS_ENDPOINT_URL for an S3-compatible server, or ~/.aws).
"""

from __future__ import annotations

import json
import os
import posixpath
import shutil
import tempfile
import weakref
from collections.abc import Iterator

from kraken.errors import FormatError, UserError
from kraken.format.manifest import MANIFEST, MARKER, SUMMARY_SUFFIX, decode_manifest, shard_file, shards_dir
from kraken.format.tar import read_tar_file, tar_samples
from kraken.paths import is_remote

__all__ = ["Output", "iter_tar_members"]


def iter_tar_members(path: str) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {suffix: bytes}) for each sample of a WebDataset tar, in file order.

    Raises:
      FormatError, OSError: the file is missing or not a readable tar.
    """
    return tar_samples(read_tar_file(path))


class _Mirror:
    """A remote output's objects, fetched on demand into a local folder (see the module docstring)."""

    def __init__(self, url: str):
        try:
            import fsspec
        except ImportError:
            raise UserError(
                f"OUTPUT {url!r} is a URL: reading it needs fsspec and the package of its scheme "
                "(s3fs for s3://, gcsfs for gs://)"
            ) from None
        try:
            self.fs, self.root = fsspec.core.url_to_fs(url)
            found = self.fs.find(self.root, detail=True)
        except (ImportError, ValueError) as err:
            raise UserError(f"OUTPUT {url!r}: cannot read this scheme ({err})") from None
        except OSError as err:
            raise OSError(err.errno, f"cannot list OUTPUT {url}: {err}") from None
        self.url = url
        root = self.root.rstrip("/")
        # relative path -> size of every object under the output
        self.objects = {
            name[len(root) + 1 :]: info.get("size")
            for name, info in found.items()
            if name.startswith(root + "/") and info.get("type") != "directory"
        }
        self.local = tempfile.mkdtemp(prefix="kraken-inspect-")
        self._fetched: set[str] = set()
        self._cleanup = weakref.finalize(self, shutil.rmtree, self.local, True)

    def has(self, rel: str) -> bool:
        return rel in self.objects

    def under(self, rel: str) -> list[str]:
        return sorted(k for k in self.objects if k.startswith(rel.rstrip("/") + "/"))

    def path(self, rel: str) -> str:
        return os.path.join(self.local, *rel.split("/"))

    def read(self, rel: str) -> bytes:
        try:
            return self.fs.cat_file(f"{self.root.rstrip('/')}/{rel}")
        except OSError as err:
            raise OSError(err.errno, f"cannot read {self.url}/{rel}: {err}") from None

    def fetch(self, rel: str) -> str:
        """The local path of a file, or of a folder whose objects are all fetched; a path that
        does not exist when the store holds nothing there."""
        names = [rel] if self.has(rel) else self.under(rel)
        for name in names:
            if name in self._fetched:
                continue
            local = self.path(name)
            os.makedirs(os.path.dirname(local), exist_ok=True)
            try:
                self.fs.get_file(f"{self.root.rstrip('/')}/{name}", local)
            except OSError as err:
                raise OSError(err.errno, f"cannot fetch {self.url}/{name}: {err}") from None
            self._fetched.add(name)
        return self.path(rel)

    def placeholders(self, folder: str, known: set[str]) -> None:
        """Empty local stand-ins for the entries of `folder` that are not in `known`."""
        for rel in self.objects:
            if not rel.startswith(folder + "/"):
                continue
            top, _, rest = rel[len(folder) + 1 :].partition("/")
            if top in known or top.endswith(SUMMARY_SUFFIX):
                continue
            local = self.path(f"{folder}/{top}")
            if rest:
                os.makedirs(local, exist_ok=True)
            elif not os.path.exists(local):
                os.makedirs(os.path.dirname(local), exist_ok=True)
                open(local, "wb").close()


class Output:
    """A pipeline output folder or URL, read lazily: the manifest at once, everything else on demand.

    Raises:
      ValueError: `path` is not a finished pipeline output (no manifest.json, or not JSON).
      OSError: a URL's store cannot be listed or read (naming it).
    """

    def __init__(self, path: str):
        self.path = str(path).rstrip("/") or "/"
        self._mirror = _Mirror(self.path) if is_remote(self.path) and not self.path.startswith("file://") else None
        if self._mirror is not None:
            present = self._mirror.has(MANIFEST)
            marker = self._mirror.has(MARKER)
        else:
            present = os.path.isfile(os.path.join(self.path, MANIFEST))
            marker = not present and os.path.exists(os.path.join(self.path, MARKER))
        if not present:
            why = (
                f"it has {MARKER} but no {MANIFEST}: the run has not finished (resume it)"
                if marker
                else f"no {MANIFEST} there"
            )
            raise UserError(f"OUTPUT should be a finished pipeline output folder, got {self.path!r}: {why}")
        if self._mirror is not None:
            data = self._mirror.read(MANIFEST)
        else:
            with open(os.path.join(self.path, MANIFEST), "rb") as f:
                data = f.read()
        try:
            self.manifest = decode_manifest(data, f"OUTPUT {self.path!r}: {MANIFEST}")
        except FormatError as err:
            raise UserError(str(err)) from None
        self._shards_rel = shards_dir(self.manifest)
        if self._mirror is not None:
            # The local folder the readers look in; the files appear as they are asked for.
            self.shards_dir = self._mirror.path(self._shards_rel)
            os.makedirs(self.shards_dir, exist_ok=True)
            known = {f["path"].split("/")[0] for s in self.shards for f in s["files"]}
            self._mirror.placeholders(self._shards_rel, known)
        else:
            self.shards_dir = os.path.join(self.path, self._shards_rel)
        self._summaries: dict[str, dict | None] = {}

    def _local(self, rel: str) -> str:
        """The local path of `rel` (relative to the output), fetched first for a URL."""
        if self._mirror is None:
            return os.path.join(self.path, rel)
        return self._mirror.fetch(rel)

    @property
    def shards(self) -> list[dict]:
        return self.manifest.get("shards", [])

    def file_path(self, entry: dict) -> str:
        """The local path of a manifest shard file entry (for a URL: fetched into the mirror)."""
        if self._mirror is None:
            return os.path.join(self.shards_dir, entry["path"])
        return self._local(posixpath.join(self._shards_rel, entry["path"]))

    def tar_path(self, shard: dict) -> str | None:
        f = shard_file(shard, "wds")
        return None if f is None else self.file_path(f)

    def zarr_path(self, shard: dict) -> str | None:
        f = shard_file(shard, "zarr")
        return None if f is None else self.file_path(f)

    def summary_path(self, name: str) -> str:
        if self._mirror is None:
            return os.path.join(self.shards_dir, name + SUMMARY_SUFFIX)
        return self._local(posixpath.join(self._shards_rel, name + SUMMARY_SUFFIX))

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
            with open(self._local(name), encoding="utf-8") as f:
                return json.load(f)
        except FileNotFoundError:
            return default

    def iter_dead_letters(self) -> Iterator[dict]:
        """dead_letter.jsonl, one dict a line, read as it goes ({"_bad_line": text} for a line that
        is not JSON)."""
        path = self._local(self.manifest.get("files", {}).get("dead_letter", "dead_letter.jsonl"))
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
            if (
                self.summary(shard["name"]) is None
                and tar
                and os.path.isfile(tar)
                and any(k == scenario_id for k, _ in iter_tar_members(tar))
            ):
                return shard
        total = sum(s.get("scenes", 0) for s in self.shards)
        raise UserError(
            f"SCENARIO_ID should be a scene of {self.path} ({total} scenes in "
            f"{len(self.shards)} shards), got {scenario_id!r}: no shard holds it"
        )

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
