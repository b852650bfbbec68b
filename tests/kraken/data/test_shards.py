"""read_tar_shard: every tar layout gives the same samples (kraken.format.tar reads them, tests/kraken/format/test_tar.py)."""

from __future__ import annotations

import gzip
import io
import tarfile

import pytest

from tests.kraken.data.conftest import write_tar

pytestmark = pytest.mark.train


def _members(raw):
    return [{k: v for k, v in r.items() if k != "__url__"} for r in raw]


def test_compressed_and_pax_tars_read_like_plain_ones(tmp_path, samples):
    from kraken.data import read_tar_shard

    plain = write_tar(tmp_path / "plain.tar", samples[:3])
    data = plain.read_bytes()
    (tmp_path / "plain.tar.gz").write_bytes(gzip.compress(data))
    with (
        tarfile.open(tmp_path / "pax.tar", "w", format=tarfile.PAX_FORMAT, pax_headers={"comment": "pax"}) as out,
        tarfile.open(plain) as src,
    ):
        for member in src:
            out.addfile(member, src.extractfile(member))
    expected = _members(read_tar_shard(str(plain)))
    assert len(expected) == 3
    for name in ("plain.tar.gz", "pax.tar"):
        assert _members(read_tar_shard(str(tmp_path / name))) == expected


def test_a_tar_cut_inside_a_member_or_its_padding_is_truncated(tmp_path, samples):
    from kraken.data import ShardError, read_tar_shard

    data = write_tar(tmp_path / "good.tar", samples[:2]).read_bytes()
    last = list(tarfile.open(fileobj=io.BytesIO(data)))[-1]
    end = last.offset_data + last.size
    assert end % 512  # the last member is padded
    for cut in (last.offset_data + 10, end + 1):
        (tmp_path / "cut.tar").write_bytes(data[:cut])
        with pytest.raises(ShardError) as info:
            read_tar_shard(str(tmp_path / "cut.tar"))
        assert info.value.kind == "truncated"
