"""Inputs and helpers for the pipeline tests: small synthetic WOMD files, good and broken ones."""

from __future__ import annotations

import gzip
import hashlib
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from kraken.scene import ROADGRAPH_LINKS
from tests.helpers import make_scene, replace

# Two cores on the development machines: few scenes, small shards, so that every test still
# has several shards and both workers get some.
SCENES_PER_FILE = 5
NUM_FILES = 2
SCENES_PER_SHARD = 3


# Imported by every Python process that has this folder on PYTHONPATH (launcher and workers,
# which inherit the environment). KRAKEN_TEST_SLOW_SHARD_S: each shard commit waits, so that a
# test can kill mid-shard. KRAKEN_TEST_SHARD_PIDS: each commit adds a line to a file named by
# the committing process's pid in that folder (which processes built shards).
_SHARD_HOOKS = """
import os, time
if os.environ.get("KRAKEN_TEST_SLOW_SHARD_S") or os.environ.get("KRAKEN_TEST_SHARD_PIDS"):
    import pipelines.write as write
    _staged = write._staged_files
    def _hooked(*args, **kwargs):
        if os.environ.get("KRAKEN_TEST_SHARD_PIDS"):
            with open(os.path.join(os.environ["KRAKEN_TEST_SHARD_PIDS"], str(os.getpid())), "a") as f:
                f.write("shard\\n")
        time.sleep(float(os.environ.get("KRAKEN_TEST_SLOW_SHARD_S") or 0))
        return _staged(*args, **kwargs)
    write._staged_files = _hooked
"""


def hooked_env(tmp_path: Path, slow_s: float | None = None, pids: Path | None = None) -> dict:
    """os.environ with the shard hooks above on PYTHONPATH: commits slowed by `slow_s` seconds,
    and/or recorded by process in the folder `pids`."""
    site = tmp_path / "site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(_SHARD_HOOKS)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(site), os.environ.get("PYTHONPATH")])))
    env.pop("KRAKEN_TEST_SLOW_SHARD_S", None)
    env.pop("KRAKEN_TEST_SHARD_PIDS", None)
    if slow_s:
        env["KRAKEN_TEST_SLOW_SHARD_S"] = str(slow_s)
    if pids:
        pids.mkdir(parents=True, exist_ok=True)
        env["KRAKEN_TEST_SHARD_PIDS"] = str(pids)
    return env


def tree_digest(root: Path) -> dict[str, str]:
    """relative path -> sha256 of every file under root (hidden staging folders excluded)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in filenames:
            path = Path(dirpath) / name
            out[str(path.relative_to(root))] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def run_preprocess(inputs, output, *extra: str, workers: int = 2) -> int:
    """Runs the pipeline in this process (its workers are subprocesses when workers > 1)."""
    from pipelines.preprocess import run

    mode = ["--direct_running_mode=multi_processing"] if workers > 1 else []
    argv = [a for p in ([inputs] if isinstance(inputs, (str, Path)) else inputs) for a in ("--input", str(p))]
    return run(
        [
            *argv,
            "--output",
            str(output),
            "--scenes-per-shard",
            str(SCENES_PER_SHARD),
            f"--direct_num_workers={workers}",
            *mode,
            *extra,
        ]
    )


@pytest.fixture(scope="session")
def synth_inputs(tmp_path_factory) -> Path:
    """NUM_FILES synthetic WOMD files of SCENES_PER_FILE scenes (seed 0); returns the folder."""
    from kraken.synth.writer import write_files

    out = tmp_path_factory.mktemp("synth")
    write_files(str(out), num_files=NUM_FILES, scenes_per_file=SCENES_PER_FILE, seed=0, workers=1)
    return out


@pytest.fixture(scope="session")
def reference(synth_inputs, tmp_path_factory) -> Path:
    """One uninterrupted 2-worker run over the synthetic inputs."""
    out = tmp_path_factory.mktemp("reference") / "out"
    assert run_preprocess(synth_inputs / "*", out) == 0
    return out


def _scene_bytes(scene) -> bytes:
    from kraken.womd.encode import scenario_bytes_from_scene

    return scenario_bytes_from_scene(scene)


def _empty_roadgraph(rg):
    ragged = type(rg.points)
    return type(rg)(
        id=rg.id[:0],
        kind=rg.kind[:0],
        type=rg.type[:0],
        points=ragged(np.zeros(1, np.int64), rg.points.values[:0]),
        speed_limit_mph=rg.speed_limit_mph[:0],
        interpolating=rg.interpolating[:0],
        **{name: ragged(np.zeros(1, np.int64), getattr(rg, name).values[:0]) for name in ROADGRAPH_LINKS},
    )


# (scenario id, expected dead-letter kind or None for a good record) of bad.tfrecord, in order.
BAD_FILE_RECORDS = (
    ("good0000000000a1", None),
    (None, "not_a_scenario"),  # random bytes
    ("nosdc00000000000", "missing_field"),  # sdc_track_index unset
    ("nan0000000000000", "non_finite"),  # NaN x in a valid state
    ("emptymap00000000", "empty"),  # no map features
    ("badcrc0000000000", "bad_crc"),  # data CRC broken after writing
    ("sdcinvalid000000", "missing_field"),  # SDC not valid at the current step
    ("good0000000000a2", None),
)


def write_bad_inputs(folder: Path) -> dict:
    """Writes broken inputs beside a good one; returns what the pipeline should report.

    Files:
      bad.tfrecord        BAD_FILE_RECORDS
      truncated.tfrecord  one good record, then a record cut short (kind "truncated")
      corrupt.tfrecord.gz a gzip stream that breaks before the first record ends ("unreadable")
      huge.tfrecord       one good record, then a header whose length (CRC right) claims 1 TiB
                          in a file of a few bytes more ("truncated", not a MemoryError)
    """
    from kraken.womd.tfrecord import masked_crc, record_frame, write_records

    folder.mkdir(parents=True, exist_ok=True)
    base = make_scene()
    records = []
    for sid, kind in BAD_FILE_RECORDS:
        scene = replace(base, scenario_id=sid) if sid else None
        if kind is None or kind == "bad_crc":
            records.append(_scene_bytes(scene))
        elif kind == "not_a_scenario":
            records.append(np.random.default_rng(0).integers(0, 256, 3000, dtype=np.uint8).tobytes())
        elif sid.startswith("nosdc"):
            data = _scene_bytes(scene)
            from kraken.womd.wire import encode_varint

            field = b"\x30" + encode_varint(scene.sdc_track_index)
            assert data.count(field) == 1
            records.append(data.replace(field, b""))
        elif kind == "non_finite":
            x = scene.tracks.x.copy()
            x[1, 50] = np.nan
            records.append(_scene_bytes(replace(scene, tracks=replace(scene.tracks, x=x))))
        elif kind == "empty":
            records.append(_scene_bytes(replace(scene, roadgraph=_empty_roadgraph(scene.roadgraph))))
        elif sid.startswith("sdcinvalid"):
            valid = scene.tracks.valid.copy()
            valid[scene.sdc_track_index, scene.current_time_index] = False
            records.append(_scene_bytes(replace(scene, tracks=replace(scene.tracks, valid=valid))))
    bad = folder / "bad.tfrecord"
    write_records(str(bad), records)
    # Break the data CRC of the bad_crc record: flip one byte of its payload.
    index = [k for _, k in BAD_FILE_RECORDS].index("bad_crc")
    offset = sum(16 + len(r) for r in records[:index]) + 12 + 100
    data = bytearray(bad.read_bytes())
    data[offset] ^= 0xFF
    bad.write_bytes(bytes(data))

    good = _scene_bytes(replace(base, scenario_id="trunc0000000000a"))
    cut = record_frame(_scene_bytes(replace(base, scenario_id="trunc0000000000b")))
    (folder / "truncated.tfrecord").write_bytes(record_frame(good) + cut[: len(cut) // 2])

    stream = gzip.compress(record_frame(good), mtime=0)
    (folder / "corrupt.tfrecord.gz").write_bytes(stream[: len(stream) // 2])

    header = struct.pack("<Q", 2**40)
    (folder / "huge.tfrecord").write_bytes(
        record_frame(_scene_bytes(replace(base, scenario_id="huge00000000000a")))
        + header
        + struct.pack("<I", masked_crc(header))
        + b"\x00" * 64
    )
    return {
        "good_ids": sorted(["good0000000000a1", "good0000000000a2", "trunc0000000000a", "huge00000000000a"]),
        "kinds": {
            "not_a_scenario": 1,
            "missing_field": 2,
            "non_finite": 1,
            "empty": 1,
            "bad_crc": 1,
            "truncated": 2,
            "unreadable": 1,
        },
    }
