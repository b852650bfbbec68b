"""The files of the scoring commands (eval, tune-gmp, submit, ablate); not a subcommand.

Ground truth: finding the files of --data and decoding them into
kraken.metrics.ground_truth.GroundTruth. Settings: GMP and joint-prediction configs as JSON.
The metrics package itself reads and writes no files.

--data names raw WOMD TFRecords (exact ground truth: every state, velocities included) or
shards (Zarr stores or tars, read through kraken.format; a pipeline output's through its
manifest: approximate future velocities, see kraken.metrics.ground_truth), as files, globs
or folders.
"""

from __future__ import annotations

import glob
import json
import os
from collections.abc import Callable, Iterable, Iterator

from kraken.errors import UserError
from kraken.metrics.gmp import GmpConfig
from kraken.metrics.ground_truth import GroundTruth, ground_truth_from_sample, ground_truth_from_scene
from kraken.metrics.joint import JointConfig, joint_config_from_dict
from kraken.metrics.tune import gmp_config_from_dict, gmp_config_to_dict

__all__ = ["data_paths", "load_ground_truth", "load_gmp_config", "save_gmp_config", "load_joint_config"]


def data_paths(spec: str | Iterable[str]) -> list[str]:
    """Expands --data: TFRecord files or globs, `*.zarr` or `*.tar` shards, a pipeline output
    (its manifest.json or folder: the stores it lists, else its tars), or folders holding
    TFRecords or stores (recursively)."""
    from kraken.format.manifest import MANIFEST, decode_manifest, shard_paths

    specs = [spec] if isinstance(spec, str) else list(spec)
    out: list[str] = []
    for s in specs:
        matches = sorted(glob.glob(s)) or [s]
        for m in matches:
            manifest = os.path.join(m, MANIFEST) if os.path.isdir(m) else m
            if os.path.basename(manifest) == MANIFEST and os.path.isfile(manifest):
                with open(manifest, "rb") as f:
                    listed = decode_manifest(f.read(), manifest)
                out += [
                    os.path.join(os.path.dirname(manifest), rel)
                    for rel, _ in shard_paths(listed, "zarr") or shard_paths(listed, "wds")
                ]
                continue
            if m.rstrip("/").endswith(".zarr") or not os.path.isdir(m):
                if not os.path.exists(m):
                    raise FileNotFoundError(f"--data: no such file or folder: {m}")
                out.append(m.rstrip("/"))
                continue
            found = []
            for root, dirs, files in os.walk(m):
                for d in sorted(dirs):
                    if d.endswith(".zarr"):
                        found.append(os.path.join(root, d))
                dirs[:] = [d for d in sorted(dirs) if not d.endswith(".zarr")]
                found += [os.path.join(root, f) for f in sorted(files) if ".tfrecord" in f]
            if not found:
                raise FileNotFoundError(f"--data: no *.zarr shard or *.tfrecord* file under {m}")
            out += found
    return out


def _iter_ground_truth(path: str) -> Iterator[tuple[str, Callable[[], GroundTruth]]]:
    """(scenario id, a function decoding its ground truth) for each scenario of one path: ids are
    read without decoding, so that only the wanted scenarios are decoded."""
    if path.endswith(".zarr"):
        from kraken.format.zarr_store import ZarrShard

        shard = ZarrShard(path)
        for i in range(len(shard)):
            yield shard.scenario_ids[i], (lambda i=i: ground_truth_from_sample(shard[i]))
    elif path.endswith(".tar"):
        from kraken.format import decode_members
        from kraken.format.tar import read_tar_file, tar_samples

        for key, members in tar_samples(read_tar_file(path)):
            yield key, (lambda m=members, k=key: ground_truth_from_sample(decode_members(m, where=f"{path}:{k}")))
    else:
        from kraken.womd.records import peek_scenario_id, resolve_format, scene_from_record
        from kraken.womd.tfrecord import read_records

        fmt = resolve_format("auto", path)  # Scenario or tf.Example, as the file's first record
        for record in read_records(path):
            sid = peek_scenario_id(record.data)
            yield (
                sid,
                (
                    lambda data=record.data, i=record.index: ground_truth_from_scene(
                        scene_from_record(data, fmt, path=path, record=i, auto=True)
                    )
                ),
            )


def load_ground_truth(data, scenario_ids: Iterable[str] | None = None) -> dict[str, GroundTruth]:
    """Ground truth of the scenarios in `data` (see data_paths), only those in `scenario_ids` when given.

    Raises:
      FileNotFoundError: a path or folder of `data` holds nothing to read.
      UserError: a requested scenario is not in the data.
      RecordError: a TFRecord that cannot be read or decoded (naming file and record).
    """
    wanted = None if scenario_ids is None else set(scenario_ids)
    out: dict[str, GroundTruth] = {}
    for path in data_paths(data):
        for sid, make in _iter_ground_truth(path):
            if (wanted is None or sid in wanted) and sid not in out:
                out[sid] = make()
    if wanted is not None and wanted - set(out):
        missing = sorted(wanted - set(out))
        raise UserError(f"{len(missing)} predicted scenarios are not in --data (first: {missing[:3]})")
    return out


def _read_config(path: str, from_dict):
    """from_dict(the file's JSON), the file named in the error when it is not JSON or not a config."""
    with open(path) as f:
        try:
            return from_dict(json.load(f))
        except (ValueError, TypeError) as err:  # JSON syntax, unknown keys or bad values: the user's file
            raise UserError(f"{path}: {err}") from err


def load_gmp_config(path: str) -> GmpConfig:
    """Reads a GMP config JSON file (kraken tune-gmp writes one).

    Raises:
      UserError: the file is not JSON or not a GMP config (naming the file).
    """
    return _read_config(path, gmp_config_from_dict)


def save_gmp_config(path: str, config: GmpConfig, extra: dict | None = None) -> None:
    data = gmp_config_to_dict(config)
    if extra:
        data["tuning"] = extra
    with open(path, "w") as f:
        json.dump(data, f, indent=1)
        f.write("\n")


def load_joint_config(path: str) -> JointConfig:
    """Reads a JointConfig JSON file.

    Raises:
      UserError: the file is not JSON or not a joint config (naming the file).
    """
    return _read_config(path, joint_config_from_dict)
