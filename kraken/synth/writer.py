"""Writes synthetic scenarios to TFRecord files named and laid out like WOMD's, in parallel."""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
from collections.abc import Iterator

from kraken.errors import UserError
from kraken.synth.scenario import SPLITS, generate_scene, scene_seed

__all__ = ["FileResult", "file_name", "scenario_records", "write_file", "write_files"]


@dataclasses.dataclass(frozen=True)
class FileResult:
    """What one written file holds."""

    path: str
    scenes: int
    bytes: int


def file_name(split: str, file_index: int, num_files: int) -> str:
    """WOMD's shard name, e.g. `training.tfrecord-00003-of-01000` (the same with GZIP)."""
    return f"{split}.tfrecord-{file_index:05d}-of-{num_files:05d}"


FORMATS = ("scenario", "tf_example")


def scenario_records(
    seed: int,
    split: str,
    file_index: int,
    scenes_per_file: int,
    record_format: str = "scenario",
    layout: str = "ascending",
) -> Iterator[bytes]:
    """Serialized records of one file's scenes, generated one at a time: Scenario protos, or
    the tf.Examples Waymo's conversion makes of them (kraken.synth.tf_example).

    Args:
      layout: the byte layout of Scenario records (kraken.womd.encode.LAYOUTS); the values are
        the same in each.
    """
    from kraken.womd.encode import relayout_scenario

    if record_format == "tf_example":
        from kraken.synth.tf_example import tf_example_bytes_from_scene as serialize
    else:
        from kraken.womd.encode import scenario_bytes_from_scene as serialize

    for scene_index in range(scenes_per_file):
        data = serialize(generate_scene(seed, split, file_index, scene_index))
        if layout != "ascending":  # our encoder writes ascending
            layout_seed = int(scene_seed(seed, split, file_index, scene_index).generate_state(1)[0])
            data = relayout_scenario(data, layout, layout_seed)
        yield data


def write_file(
    out_dir: str,
    seed: int,
    split: str,
    file_index: int,
    num_files: int,
    scenes_per_file: int,
    compression: str | None,
    record_format: str = "scenario",
    layout: str = "ascending",
) -> FileResult:
    """Generates and writes one file (atomically: a half-written file never has the final name)."""
    from kraken.womd.tfrecord import write_records

    path = os.path.join(out_dir, file_name(split, file_index, num_files))
    count = write_records(
        path, scenario_records(seed, split, file_index, scenes_per_file, record_format, layout), compression
    )
    return FileResult(path, count, os.path.getsize(path))


def _write_file_star(job: tuple) -> FileResult:
    return write_file(*job)


def write_files(
    out_dir: str,
    *,
    num_files: int,
    scenes_per_file: int,
    seed: int,
    split: str = "training",
    workers: int | None = None,
    compression: str | None = None,
    record_format: str = "scenario",
    layout: str = "ascending",
) -> list[FileResult]:
    """Writes `num_files` files of `scenes_per_file` scenes each; the bytes do not depend on `workers`.

    Args:
      out_dir: directory to write into (created if missing).
      num_files: F, the number of files.
      scenes_per_file: S, scenes in each file.
      seed: the dataset seed.
      split: "training", "validation" or "testing" (11 steps per scene).
      workers: processes; default min(F, cpu count). 1 runs in this process.
      compression: None or "GZIP".
      record_format: "scenario" (Scenario protos) or "tf_example" (WOMD's tf.Example records).
      layout: "ascending" (as protobuf serializers write), "descending" or "shuffled" (see
        kraken.womd.encode.relayout_scenario): the same scenes in another valid byte layout.

    Returns:
      One FileResult per file, in file order.

    Raises:
      ValueError: for a bad argument.
    """
    if split not in SPLITS:
        raise UserError(f"split should be one of {SPLITS}, got {split!r}")
    if num_files < 1 or scenes_per_file < 0 or seed < 0:
        raise UserError(
            f"files should be >= 1, scenes per file >= 0 and seed >= 0, got {num_files}, {scenes_per_file}, {seed}"
        )
    if record_format not in FORMATS:
        raise UserError(f"record_format should be one of {FORMATS}, got {record_format!r}")
    from kraken.womd.encode import LAYOUTS

    if layout not in LAYOUTS:
        raise UserError(f"layout should be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if layout != "ascending" and record_format != "scenario":
        raise UserError(
            f"layout applies to scenario records only, got layout {layout!r} with record_format {record_format!r}"
        )
    if workers is None:
        workers = min(num_files, os.cpu_count() or 1)
    if workers < 1:
        raise UserError(f"workers should be >= 1, got {workers}")
    os.makedirs(out_dir, exist_ok=True)
    jobs = [
        (out_dir, seed, split, i, num_files, scenes_per_file, compression, record_format, layout)
        for i in range(num_files)
    ]
    if workers == 1 or num_files == 1:
        return [write_file(*job) for job in jobs]
    # spawn: no inherited threads or state, the same on every platform.
    with multiprocessing.get_context("spawn").Pool(min(workers, num_files)) as pool:
        return pool.map(_write_file_star, jobs, chunksize=1)
