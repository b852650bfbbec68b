"""Tar shards: the writer's fixed headers, one reader for every tar layout, one member-name rule."""

from __future__ import annotations

import gzip
import io
import lzma
import tarfile

import pytest

from kraken.errors import FormatError
from kraken.format.tar import (
    TarShardWriter,
    TruncatedTar,
    _plain_members,
    read_tar,
    read_tar_file,
    split_member_name,
    tar_samples,
)

SAMPLES = {
    "637f20cafde22ff8": {"agents.ktb": b"a" * 700, "meta.json": b"{}", "raster.ktb": b"r" * 1025},
    "05daf866e38a9957": {"agents.ktb": b"", "meta.json": b'{"x":1}', "raster.ktb": b"q" * 513},
}


def _write(path) -> bytes:
    with TarShardWriter(str(path)) as tar:
        for key, members in SAMPLES.items():
            tar.write(key, members)
    return path.read_bytes()


def _expected() -> list[tuple[str, bytes]]:
    return [(f"{k}.{s}", m[s]) for k, m in SAMPLES.items() for s in sorted(m)]


def test_tar_headers_are_fixed_and_bytes_reproducible(tmp_path):
    assert _write(tmp_path / "a.tar") == _write(tmp_path / "b.tar")
    with tarfile.open(tmp_path / "a.tar") as tar:
        members = tar.getmembers()
        assert [(m.name, tar.extractfile(m).read()) for m in members] == _expected()  # suffixes sorted
    assert {(m.mtime, m.uid, m.gid, m.uname, m.gname, m.mode, m.type) for m in members} == {
        (0, 0, 0, "", "", 0o644, tarfile.REGTYPE)
    }
    assert len((tmp_path / "a.tar").read_bytes()) % 10240 == 0


def test_tar_writer_refuses_samples_without_key(tmp_path):
    with TarShardWriter(str(tmp_path / "a.tar")) as tar, pytest.raises(ValueError, match="non-empty key"):
        tar.write("", {"meta.json": b"{}"})


def _rewrite(data: bytes, fmt: int, **kwargs) -> bytes:
    out = io.BytesIO()
    with (
        tarfile.open(fileobj=io.BytesIO(data)) as src,
        tarfile.open(fileobj=out, mode="w", format=fmt, **kwargs) as dst,
    ):
        for member in src:
            dst.addfile(member, src.extractfile(member))
    return out.getvalue()


def test_every_tar_layout_reads_like_the_writers(tmp_path):
    plain = _write(tmp_path / "a.tar")
    assert _plain_members(plain) is not None  # what the pipeline writes takes the short route
    assert read_tar(plain) == _expected()
    others = {
        "pax": _rewrite(plain, tarfile.PAX_FORMAT, pax_headers={"comment": "pax"}),
        "gnu": _rewrite(plain, tarfile.GNU_FORMAT),
        "gzip": gzip.compress(plain),
        "xz": lzma.compress(plain),
    }
    assert _plain_members(others["pax"]) is None
    for name, data in others.items():
        assert read_tar(data, name) == _expected(), name


def test_directories_links_and_webdataset_meta_are_not_members():
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for name, kind in (
            ("d/", tarfile.DIRTYPE),
            ("__key__", tarfile.REGTYPE),
            ("k.meta.json", tarfile.REGTYPE),
            ("k.link", tarfile.SYMTYPE),
        ):
            info = tarfile.TarInfo(name)
            info.type, info.size = kind, 2 if kind == tarfile.REGTYPE else 0
            info.linkname = "k.meta.json" if kind == tarfile.SYMTYPE else ""
            tar.addfile(info, io.BytesIO(b"{}") if kind == tarfile.REGTYPE else None)
    assert read_tar(out.getvalue()) == [("k.meta.json", b"{}")]


def test_a_tar_cut_inside_a_member_or_its_padding_is_truncated(tmp_path):
    data = _write(tmp_path / "a.tar")
    last = list(tarfile.open(fileobj=io.BytesIO(data)))[-1]
    end = last.offset_data + last.size
    assert end % 512
    for cut in (last.offset_data + 10, end + 1, 700):
        with pytest.raises(TruncatedTar, match="cut.tar: cannot read the tar"):
            read_tar(data[:cut], "cut.tar")
    with pytest.raises(TruncatedTar):
        read_tar(gzip.compress(data)[:-20], "cut.tar.gz")


def test_a_file_that_is_no_tar_is_refused_naming_it(tmp_path):
    (tmp_path / "x.tar").write_bytes(b"this is not a tar" * 100)
    with pytest.raises(FormatError, match="x.tar: cannot read the tar"):
        read_tar_file(str(tmp_path / "x.tar"))
    with pytest.raises(OSError):
        read_tar_file(str(tmp_path / "missing.tar"))


@pytest.mark.parametrize(
    "name,split",
    [
        ("637f.meta.json", ("637f", "meta.json")),
        ("637f.agents.ktb", ("637f", "agents.ktb")),
        ("dir.v2/sub/637f.raster.ktb", ("dir.v2/sub/637f", "raster.ktb")),  # the key keeps its folder
        ("637f.", ("637f", "")),
        ("README", (None, None)),
        ("dir.v2/README", (None, None)),
    ],
)
def test_member_name_rule_is_webdatasets(name, split):
    assert split_member_name(name) == split


def test_tar_samples_groups_consecutive_members_of_a_key(tmp_path):
    got = list(tar_samples(read_tar_file(str(tmp_path / "a.tar")) if _write(tmp_path / "a.tar") else []))
    assert got == [(k, {s: m[s] for s in sorted(m)}) for k, m in SAMPLES.items()]
    assert list(tar_samples([("a.x", b"1"), ("README", b""), ("a.y", b"2"), ("b.x", b"3")])) == [
        ("a", {"x": b"1", "y": b"2"}),
        ("b", {"x": b"3"}),
    ]
