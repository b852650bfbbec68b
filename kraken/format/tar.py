"""WebDataset tar shards: the writer, the one reader, and the member-name rule (stdlib only).

Byte layout of a shard the pipeline writes (docs/FORMAT.md, "WebDataset layout"): a plain
USTAR archive of regular files named `<key>.<suffix>` (key: the scenario id; suffixes:
kraken.format.MEMBER_SUFFIXES), samples in input order and each one's members in suffix
order; every header fixed (mtime 0, uid/gid 0, no user or group names, mode 0644), so the
bytes depend only on the samples. Two 512-byte zero blocks end it, padded to 10240 bytes.

    with TarShardWriter("training-000000.tar") as tar:
        tar.write(key, {"meta.json": b"...", "raster.ktb": b"...", "agents.ktb": b"..."})
    for key, members in tar_samples(read_tar_file("training-000000.tar")):
        ...

Reading takes any tar (compressed, pax or GNU headers) the way webdataset does: regular files
only, webdataset's `__...__` names skipped. Plain USTAR, what the writer makes, is parsed
here; everything else goes to tarfile (tarfile's Python header parsing cost more than
decompressing a sample's agents).
"""

from __future__ import annotations

import io
import re
import tarfile
from collections.abc import Iterable, Iterator

from kraken.errors import FormatError

__all__ = ["TarShardWriter", "TruncatedTar", "read_tar", "read_tar_file", "split_member_name", "tar_samples"]

_BLOCK = 512
_ZERO_BLOCK = bytes(_BLOCK)
_SKIP = re.compile(r"__[^/]*__($|/)")  # webdataset's metadata names


class TruncatedTar(FormatError):
    """The tar ends inside a member (or inside a compressed stream)."""


def split_member_name(name: str) -> tuple[str | None, str | None]:
    """'dir/<key>.<suffix>' -> ('dir/<key>', '<suffix>'): webdataset's rule, the key ends at
    the base name's first dot; (None, None) for a name without a dot (no sample's member)."""
    base = name.rsplit("/", 1)[-1]
    if "." not in base:
        return None, None
    key, suffix = base.split(".", 1)
    return name[: len(name) - len(base)] + key, suffix


class TarShardWriter:
    """Writes one shard with the fixed headers above; refuses samples without a key.

    with TarShardWriter(path) as tar:
        tar.write(key, {"meta.json": b"...", "raster.ktb": b"..."})
    """

    def __init__(self, path: str):
        self._file = open(path, "wb")
        self._tar = tarfile.open(fileobj=self._file, mode="w", format=tarfile.USTAR_FORMAT)

    def write(self, key: str, members: dict[str, bytes]) -> None:
        if not key:
            raise ValueError(f"a sample needs a non-empty key (the scenario id), got {key!r}")
        for suffix in sorted(members):
            data = members[suffix]
            info = tarfile.TarInfo(f"{key}.{suffix}")
            info.size = len(data)
            info.mtime = 0
            info.mode = 0o644
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            info.type = tarfile.REGTYPE
            self._tar.addfile(info, io.BytesIO(data))

    def close(self) -> None:
        self._tar.close()
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _plain_members(data: bytes) -> list[tuple[str, bytes]] | None:
    """The members of a plain, uncompressed USTAR archive of regular files, as tarfile reads
    it; None for anything else (compressed, pax or GNU headers, links, a bad checksum,
    truncated), which is left to tarfile."""
    if not data:
        return None
    out, offset = [], 0
    try:
        while offset < len(data):
            header = data[offset : offset + _BLOCK]
            if header == _ZERO_BLOCK:  # end of archive
                break
            checksum = sum(header) - sum(header[148:156]) + 8 * ord(" ")
            if (
                len(header) < _BLOCK
                or header[257:265] != b"ustar\x0000"
                or header[156:157] not in (b"0", b"\0")
                or header[345]
                or header[124] & 0x80
                or int(header[148:156].strip(b" \0"), 8) != checksum
            ):
                return None
            name = header[:100].split(b"\0", 1)[0].decode("utf-8", "surrogateescape")
            size = int(header[124:136].strip(b" \0") or b"0", 8)
            start = offset + _BLOCK
            # names tarfile makes a directory ("x/") or webdataset may skip: tarfile's way decides
            if name.startswith("__") or name.endswith("/") or start + size > len(data):
                return None
            out.append((name, data[start : start + size]))
            offset = start + -(-size // _BLOCK) * _BLOCK
            if offset > len(data):  # cut inside the padding
                return None
    except ValueError:  # a field that is not octal
        return None
    return out


def _tarfile_members(data: bytes) -> list[tuple[str, bytes]]:
    out = []
    with tarfile.open(fileobj=io.BytesIO(data), mode="r|*") as stream:
        for info in stream:
            if info.isreg() and not _SKIP.match(info.name):
                member = stream.extractfile(info)
                assert member is not None  # a file object for every regular member
                out.append((info.name, member.read()))
    return out


def read_tar(data: bytes, where: str = "tar") -> list[tuple[str, bytes]]:
    """The (name, bytes) of every regular file of a tar, in archive order.

    Args:
      data: the whole tar (a shard is a few MB).
      where: names the tar in error messages.

    Raises:
      TruncatedTar: the data ends inside a member.
      FormatError: not a tar tarfile can read.
    """
    members = _plain_members(data)
    if members is not None:
        return members
    try:
        return _tarfile_members(data)
    except (tarfile.TarError, EOFError, OSError, ValueError) as err:
        if isinstance(err, EOFError) or "unexpected end" in str(err):
            raise TruncatedTar(f"{where}: cannot read the tar ({err}); re-copy or regenerate this shard") from None
        raise FormatError(f"{where}: cannot read the tar ({err}); re-copy or regenerate this shard") from None


def read_tar_file(path: str) -> list[tuple[str, bytes]]:
    """read_tar of a local file (OSError when it cannot be opened)."""
    with open(path, "rb") as f:
        return read_tar(f.read(), path)


def tar_samples(members: Iterable[tuple[str, bytes]]) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {suffix: bytes}) of each sample, consecutive members of one key grouped (how the
    writer puts them); members whose name has no suffix are left out."""
    key: str | None = None
    group: dict[str, bytes] = {}
    for name, data in members:
        k, suffix = split_member_name(name)
        if k is None or suffix is None:
            continue
        if k != key and key is not None:
            yield key, group
            group = {}
        key = k
        group[suffix] = data
    if key is not None:
        yield key, group
