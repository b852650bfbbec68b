"""TFRecord framing: round trips, CRC checks, truncation, GZIP, and the official reader."""

from __future__ import annotations

import gzip
import os
import struct

import pytest

from kraken.errors import RecordError
from kraken.womd.tfrecord import masked_crc, read_records, record_frame, skip, write_records

PAYLOADS = [b"first", b"", b"\x00" * 1000, bytes(range(256)) * 40]


@pytest.mark.parametrize("compression", [None, "GZIP"])
def test_round_trip(tmp_path, compression):
    path = tmp_path / "a.tfrecord"
    assert write_records(path, PAYLOADS, compression=compression) == len(PAYLOADS)
    records = list(read_records(path))
    assert [r.data for r in records] == PAYLOADS
    assert [r.index for r in records] == [0, 1, 2, 3]
    assert all(r.crc_ok for r in records)
    assert not [p for p in os.listdir(tmp_path) if ".tmp-" in p]


def test_gzip_output_is_deterministic_and_detected_without_extension(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_records(a, PAYLOADS, compression="GZIP")
    write_records(b, PAYLOADS, compression="GZIP")
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes()[:2] == b"\x1f\x8b"
    assert [r.data for r in read_records(a)] == PAYLOADS


def _corrupt(path, offset):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def test_bad_data_crc_names_file_and_record_and_can_be_skipped(tmp_path):
    path = tmp_path / "bad.tfrecord"
    write_records(path, PAYLOADS)
    second_data = len(record_frame(PAYLOADS[0])) + len(record_frame(PAYLOADS[1])) + 12 + 10
    _corrupt(path, second_data)  # inside record 2's data
    with pytest.raises(RecordError) as info:
        list(read_records(path))
    assert info.value.kind == "bad_crc" and info.value.record == 2
    assert str(path) in str(info.value) and "record 2" in str(info.value)
    seen = []
    kept = list(read_records(path, handler=lambda e: seen.append(e) or True))
    assert [r.index for r in kept] == [0, 1, 3]
    assert [e.record for e in seen] == [2]
    flagged = list(read_records(path, verify=False))
    assert [r.crc_ok for r in flagged] == [True, True, False, True]


def test_bad_length_crc_stops_the_file(tmp_path):
    path = tmp_path / "bad.tfrecord"
    write_records(path, PAYLOADS)
    _corrupt(path, len(record_frame(PAYLOADS[0])) + 2)  # record 1's length field
    seen = []
    kept = list(read_records(path, handler=lambda e: seen.append(e) or True))
    assert [r.index for r in kept] == [0]
    assert seen[0].kind == "bad_crc" and seen[0].record == 1 and seen[0].field == "length"


@pytest.mark.parametrize("cut", [3, 14, -2])
def test_truncated_file_is_reported(tmp_path, cut):
    path = tmp_path / "cut.tfrecord"
    write_records(path, PAYLOADS[:2])
    data = path.read_bytes()
    first = len(record_frame(PAYLOADS[0]))
    path.write_bytes(data[: first + cut] if cut > 0 else data[:cut])
    seen = []
    kept = list(read_records(path, handler=lambda e: seen.append(e) or True))
    assert [r.index for r in kept] == [0]
    assert [(e.kind, e.record) for e in seen] == [("truncated", 1)]


@pytest.mark.parametrize("claimed", [2**31, 2**40, 2**64 - 1])
@pytest.mark.parametrize("compression", [None, "GZIP"])
def test_a_header_claiming_more_bytes_than_the_file_holds_is_truncated_not_a_memory_error(
    tmp_path, claimed, compression
):
    # A length whose own CRC is right (a corrupt writer, or bytes that happen to frame): the
    # reader must not try to allocate what the header claims.
    header = struct.pack("<Q", claimed)
    path = tmp_path / "huge.tfrecord"
    frames = record_frame(PAYLOADS[0]) + header + struct.pack("<I", masked_crc(header)) + b"x" * 100
    path.write_bytes(gzip.compress(frames, mtime=0) if compression else frames)
    seen = []
    kept = list(read_records(path, compression=compression, handler=lambda e: seen.append(e) or True))
    assert [r.data for r in kept] == [PAYLOADS[0]]
    assert [(e.kind, e.record, e.field) for e in seen] == [("truncated", 1, "data")]
    assert f"100 of {claimed} data bytes" in str(seen[0])


def test_corrupt_gzip_and_missing_file_are_unreadable(tmp_path):
    path = tmp_path / "c.tfrecord.gz"
    path.write_bytes(gzip.compress(b"".join(record_frame(p) for p in PAYLOADS))[:40])
    seen = []
    list(read_records(path, handler=lambda e: seen.append(e) or True))
    assert seen and seen[-1].kind in ("unreadable", "truncated")
    with pytest.raises(RecordError) as info:
        list(read_records(tmp_path / "nope.tfrecord"))
    assert info.value.kind == "unreadable" and "nope.tfrecord" in str(info.value)
    assert list(read_records(tmp_path / "nope.tfrecord", handler=skip)) == []


@pytest.mark.etl
@pytest.mark.parametrize("compression", [None, "GZIP"])
def test_beam_reads_what_we_write_and_we_read_what_beam_writes(tmp_path, compression):
    """Beam's own TFRecord codec is the reference for the framing."""
    import apache_beam as beam
    from apache_beam.io.filesystem import CompressionTypes
    from apache_beam.io.tfrecordio import _TFRecordUtil

    ours = tmp_path / "ours.tfrecord"
    write_records(ours, PAYLOADS, compression=compression)
    opener = gzip.open if compression else open
    with opener(ours, "rb") as f:
        got = []
        while (record := _TFRecordUtil.read_record(f)) is not None:
            got.append(record)
    assert got == PAYLOADS

    prefix = str(tmp_path / "beam")
    with beam.Pipeline() as p:
        _ = (
            p
            | beam.Create(PAYLOADS)
            | beam.io.WriteToTFRecord(
                prefix,
                num_shards=1,
                shard_name_template="",
                compression_type=CompressionTypes.GZIP if compression else CompressionTypes.UNCOMPRESSED,
            )
        )
    assert sorted(r.data for r in read_records(prefix)) == sorted(PAYLOADS)


@pytest.mark.etl
@pytest.mark.parametrize("compression", [None, "GZIP"])
def test_reading_through_beam_filesystems(tmp_path, compression):
    from kraken.womd.tfrecord import open_with_beam

    path = tmp_path / "via-beam.tfrecord"
    write_records(path, PAYLOADS, compression=compression)
    assert [r.data for r in read_records(str(path), opener=open_with_beam)] == PAYLOADS


@pytest.mark.etl
def test_remote_paths_go_through_beam_filesystems(tmp_path):
    # No GCS client is installed here: Beam's FileSystems answers that it has no filesystem for
    # gs://, and the error names the path.
    with pytest.raises(RecordError) as info:
        list(read_records("gs://kraken-test-bucket/none.tfrecord"))
    assert info.value.kind == "unreadable"
    assert "gs://kraken-test-bucket/none.tfrecord" in str(info.value) and "apache-beam[gcp]" in str(info.value)
