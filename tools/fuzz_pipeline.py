"""Fuzz campaign: mutated WOMD records through the featurizer (stage 1) and the pipeline (stage 2).

Usage (ETL environment):
  CUDA_VISIBLE_DEVICES= .venv-etl/bin/python tools/fuzz_pipeline.py --seed 0 --records 2000 --out fuzz.json
  CUDA_VISIBLE_DEVICES= .venv-etl/bin/python tools/fuzz_pipeline.py --seed 1 --records 0 --no-probes --pipeline-runs 2

Sources: the real WOMD record (--womd, where it exists) and synthetic scenes of --synth-seeds,
each as a Scenario and as a tf.Example. Mutants: kraken.synth.mutate.mutant_at(sources, seed,
i), the mutators in turn; mutant i of a seed is the same in every campaign, so a finding is
reproduced from its seed and index alone (--save-findings writes its bytes too).

Stage 1 featurizes each mutant (pipelines.featurize.featurize_record, as its file's format
under --input-format auto) in --workers worker processes. A worker warms up (numba, imports),
then caps its address space at what it holds plus --memory-mib (RLIMIT_AS), and is killed when
a record takes more than --hang-s. Each mutant ends in a sample, a RecordError kind, or a
finding:
  exception          anything but a RecordError (the pipeline would dead-letter it as "unexpected"),
                     also from writing the sample to a tar shard
  unexpected_kind    a RecordError of kind "unexpected", or of a kind not in RecordError.KINDS
  unlocated          a RecordError that does not name the record's source and index
  non_finite_sample  a sample with NaN or inf in its agent arrays, vector map or meta
  tar_round_trip     a sample that a tar shard does not give back under its key, member for member
  slow               more than --time-s CPU seconds
  memory             a MemoryError under the address-space cap
  hang               no answer in --hang-s (the worker is killed and replaced)
  crash              the worker died (a signal: a segfault in compiled code, say)
Stage 1 also runs the probe records (probe_records: valid records built to be expensive, a
tf.Example of 12000 future steps, a Scenario of 5000 steps, a lane of 60000 points
zigzagging across the raster) once each, unmutated, with their allocations traced: a traced
peak above --memory-mib is a "memory" finding.

Stage 2 (--pipeline-runs) writes a folder of TFRecord files: valid records first (a-valid-*:
Scenario, tf.Example and the real record), then files of mutants interleaved with valid anchor
records (m-*: every mutant and anchor has its own scenario id), then files whose framing is
broken by each framing mutator (z-frame-*). It runs `python -m pipelines.preprocess` with 2
workers over the valid files alone and over all of them, and checks: both runs end with rc 0;
records_in = scenes_out + the dead letters of a record; every dead letter has a kind in
KINDS (and not "unexpected"); every record slot of the input (each record the TFRecord reader
yields or reports) is a sample or a dead letter, exactly once; every anchor the framing lets
through is a sample; and every sample of the valid files has the same tar member bytes, key by
key, as in the run over the valid files alone (the valid files sort first, so their records
keep their paths and indices).

The report (stdout, and --out as JSON) gives records tried per mutator, outcomes by kind and
the findings; apart from times it is the same for the same arguments. The exit status is 1
when there is a finding.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import multiprocessing
import os
import resource
import subprocess
import sys
import tempfile
import time
import traceback
from multiprocessing.connection import wait
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
SPLIT = "training"


# Sources ----------------------------------------------------------------------------------------


def source_records(womd: Path | None, seeds: list[int], scenes_per_seed: int) -> list[tuple[str, bytes]]:
    """(label, bytes) of the stage 1 sources: each scene as a Scenario and as a tf.Example."""
    from kraken.synth.scenario import generate_scene
    from kraken.synth.tf_example import tf_example_bytes_from_scene
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.tfrecord import read_records

    out = []
    if womd is not None and womd.exists():
        real = next(read_records(str(womd))).data
        out.append(("womd.scenario", real))
        out.append(("womd.tf_example", tf_example_bytes_from_scene(scene_from_scenario_bytes(real))))
    for seed in seeds:
        for index in range(scenes_per_seed):
            scene = generate_scene(seed, SPLIT, 0, index)
            out.append((f"synth-{seed}-{index}.scenario", scenario_bytes_from_scene(scene)))
            out.append((f"synth-{seed}-{index}.tf_example", tf_example_bytes_from_scene(scene)))
    return out


def _long_future_example(scene, future_steps: int) -> bytes:
    """The scene's tf.Example with `future_steps` future steps (its 80 repeated) for four agent
    slots and one signal slot: a few MB."""
    from kraken.synth.tf_example import example_bytes_from_features, tf_example_features_from_scene

    features = tf_example_features_from_scene(scene)
    slots, lights = len(features["state/id"]), len(features["traffic_light_state/current/state"])
    keep = sorted({int(np.flatnonzero(features["state/is_sdc"] == 1)[0]), 0, 1, 2})
    for key, value in list(features.items()):
        parts = key.split("/")
        if parts[0] == "state":
            value = np.asarray(value).reshape(slots, -1)[keep]
            features[key] = (
                np.resize(value.T, (future_steps, len(keep))).T if parts[1] == "future" else value
            ).reshape(-1)
        elif parts[0] == "traffic_light_state":
            value = np.asarray(value).reshape({"past": 10, "current": 1, "future": 80}[parts[1]], -1)
            value = value[:, :1] if value.shape[1] == lights else value
            features[key] = (
                np.resize(value, (future_steps, value.shape[1])) if parts[1] == "future" else value
            ).reshape(-1)
    return example_bytes_from_features(features)


def _long_scenario(scene, steps: int) -> bytes:
    """The scene's Scenario with its tracks' 91 steps repeated to `steps`, 0.1 s apart, and only
    the tracks to predict and the SDC kept (a few MB)."""
    from kraken.womd.encode import scenario_bytes_from_scene

    keep = np.unique(np.append(scene.tracks_to_predict, scene.sdc_track_index))
    tracks = scene.tracks
    columns = {
        name: np.resize(value[keep], (len(keep), steps)) if np.ndim(value) == 2 else value[keep]
        for name, value in vars(tracks).items()
    }
    row = {int(old): new for new, old in enumerate(keep)}
    return scenario_bytes_from_scene(
        dataclasses.replace(
            scene,
            timestamps=np.arange(steps) * 0.1,
            tracks=dataclasses.replace(tracks, **columns),
            sdc_track_index=row[scene.sdc_track_index],
            tracks_to_predict=np.array([row[int(t)] for t in scene.tracks_to_predict], np.int32),
            objects_of_interest=scene.objects_of_interest[np.isin(scene.objects_of_interest, tracks.id[keep])],
        )
    )


def _zigzag_map(scene, points: int) -> bytes:
    """The scene's Scenario with its first lane a polyline of `points` points zigzagging across
    the raster around the SDC (1 MB per 33k points)."""
    from kraken.scene import MapFeatureKind
    from kraken.womd.encode import scenario_bytes_from_scene

    rg, sdc, now = scene.roadgraph, scene.sdc_track_index, scene.current_time_index
    lane = int(np.flatnonzero(rg.kind == MapFeatureKind.LANE)[0])
    k = np.arange(points)
    zig = np.zeros((points, 3))
    zig[:, 0] = scene.tracks.x[sdc, now] + np.where(k % 2, 60.0, -60.0)
    zig[:, 1] = scene.tracks.y[sdc, now] + np.where(k % 4 < 2, 60.0, -60.0)
    offsets, values = rg.points.offsets, rg.points.values
    values = np.concatenate([values[: offsets[lane]], zig, values[offsets[lane + 1] :]])
    lengths = np.diff(offsets)
    lengths[lane] = points
    moved = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    roadgraph = dataclasses.replace(rg, points=dataclasses.replace(rg.points, offsets=moved, values=values))
    return scenario_bytes_from_scene(dataclasses.replace(scene, roadgraph=roadgraph))


def probe_records() -> list[tuple[str, bytes]]:
    """(label, bytes) of valid records built to be expensive: long windows, long tracks, a dense
    map. Each runs once, unmutated, with its allocations traced (tracemalloc)."""
    from kraken.synth.scenario import generate_scene

    scene = generate_scene(0, SPLIT, 0, 0)
    return [
        ("probe-future-12000-steps.tf_example", _long_future_example(scene, 12000)),
        ("probe-5000-steps.scenario", _long_scenario(scene, 5000)),
        ("probe-zigzag-60000-points.scenario", _zigzag_map(scene, 60000)),
    ]


# Stage 1: one mutant through the featurizer --------------------------------------------------


def _where(err: BaseException) -> str:
    """file:line of the innermost frame of this repository in the exception's traceback."""
    frames = [f for f in traceback.extract_tb(err.__traceback__) if f.filename.startswith(str(REPO))]
    if not frames:
        return "?"
    frame = frames[-1]
    return f"{Path(frame.filename).relative_to(REPO)}:{frame.lineno}"


def _non_finite(sample) -> str | None:
    """The first agent array, vector map array or meta value of a sample holding NaN or inf where
    it is valid."""
    for name, valid in (("current", None), ("history", sample.history_valid), ("future", sample.future_valid)):
        values = getattr(sample, name)
        if values is None:
            continue
        bad = ~np.isfinite(values)
        if valid is not None:
            bad &= valid[..., None]
        if bad.any():
            return name
    vectors = {
        "roadgraph.points": getattr(getattr(sample, "roadgraph", None), "points", None),
        "signals.stop_point": getattr(getattr(sample, "signals", None), "stop_point", None),
    }
    for name, values in vectors.items():  # the vector map, in samples that hold one
        values = getattr(values, "values", values)
        if values is not None and not np.all(np.isfinite(values)):
            return name
    for key in ("origin", "raster_angle"):
        if not np.all(np.isfinite(sample.meta[key])):
            return f"meta.{key}"
    return None


def _tar_round_trip(key: str, members: dict, path: str) -> str | None:
    """What goes wrong when the sample is written to a tar shard and read back, or None."""
    from kraken.format.tar import TarShardWriter, read_tar_file, tar_samples

    with TarShardWriter(path) as tar:
        tar.write(key, members)
    back = list(tar_samples(read_tar_file(path)))
    if back != [(key, members)]:
        return f"wrote {key!r} with {sorted(members)}, read back {[(k, sorted(m)) for k, m in back]}"[:300]
    return None


def featurize_checked(rec, fmt: str, time_s: float, tar_path: str, memory_bytes: int | None = None) -> tuple:
    """Featurizes one record (and writes its sample to a tar at `tar_path` and reads it back).

    Args:
      memory_bytes: trace the allocations (tracemalloc) and call a peak above this a finding.

    Returns:
      (outcome: "sample", a RecordError kind or the class of failure; finding: a dict or None;
      CPU seconds; traced peak bytes or None).
    """
    import tracemalloc

    from kraken.errors import RecordError
    from kraken.features import FeaturizeConfig
    from pipelines.featurize import featurize_record

    finding = None
    if memory_bytes:
        tracemalloc.start()
    start = time.process_time()
    try:
        encoded = featurize_record(rec, FeaturizeConfig(), SPLIT, fmt, auto=True)
        outcome = "sample"
        where = _non_finite(encoded.sample)
        if where:
            finding = {"class": "non_finite_sample", "type": "", "where": where, "message": ""}
        elif problem := _tar_round_trip(encoded.key, encoded.members, tar_path):
            finding = {"class": "tar_round_trip", "type": "", "where": "", "message": problem}
    except RecordError as err:
        outcome = err.kind
        if err.kind not in RecordError.KINDS or err.kind == "unexpected":
            finding = {"class": "unexpected_kind", "type": err.kind, "where": _where(err), "message": str(err)[:300]}
        elif err.path != rec.source or err.record != rec.record:
            finding = {"class": "unlocated", "type": err.kind, "where": _where(err), "message": str(err)[:300]}
    except MemoryError as err:
        outcome = "memory"
        finding = {"class": "memory", "type": "MemoryError", "where": _where(err), "message": str(err)[:300]}
    except Exception as err:  # noqa: BLE001 - what the fuzzer looks for
        outcome = "exception"
        finding = {"class": "exception", "type": type(err).__name__, "where": _where(err), "message": str(err)[:300]}
    cpu = time.process_time() - start
    peak = None
    if memory_bytes:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        if finding is None and peak > memory_bytes:
            finding = {"class": "memory", "type": "", "where": "", "message": f"{peak / 2**20:.0f} MiB traced peak"}
    if finding is None and cpu > time_s:
        finding = {"class": "slow", "type": "", "where": "", "message": f"{cpu:.2f} s CPU"}
    return outcome, finding, cpu, peak


def try_job(
    job: tuple, records, formats, labels, probes, seed: int, time_s: float, memory_mib: int, tar_path: str
) -> dict:
    """One stage 1 job: ("mutant", i), mutant i of the sources; ("probe", k), probe record k."""
    from kraken.synth.mutate import mutant_at
    from kraken.womd.records import record_format
    from pipelines.read import ScenarioRecord

    what, index = job
    if what == "mutant":
        name, source, data = mutant_at(records, seed, index)
        label, fmt, trace = labels[source], formats[source], None
    else:
        (label, data), name = probes[index], "probe"
        fmt, trace = record_format(data), memory_mib * 2**20
    rec = ScenarioRecord(f"fuzz/{label}", 0, index, data)
    outcome, finding, cpu, peak = featurize_checked(rec, fmt, time_s, tar_path, trace)
    return {
        "job": what,
        "index": index,
        "mutator": name,
        "source": label,
        "outcome": outcome,
        "finding": finding,
        "cpu_s": cpu,
        "peak_mib": None if peak is None else round(peak / 2**20),
    }


def _vm_size() -> int:
    """This process's virtual memory size in bytes (VmSize, /proc/self/status)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmSize in /proc/self/status")


def _serve(conn, records, formats, labels, probes, seed, time_s, memory_mib) -> None:
    """A stage 1 worker: warm up, cap the address space, then answer jobs until None."""
    import warnings

    from kraken.features import FeaturizeConfig
    from pipelines.featurize import featurize_record
    from pipelines.read import ScenarioRecord

    warnings.simplefilter("ignore")  # overflow in a mutant's numbers; the outcome says what came of it
    for fmt in sorted(set(formats)):
        i = formats.index(fmt)
        featurize_record(ScenarioRecord("warm-up", 0, 0, records[i]), FeaturizeConfig(), SPLIT, fmt, auto=True)
    limit = _vm_size() + memory_mib * 2**20
    resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))
    conn.send("ready")
    with tempfile.TemporaryDirectory(prefix="kraken-fuzz-tar-") as tmp:
        while (job := conn.recv()) is not None:
            conn.send(
                try_job(
                    job, records, formats, labels, probes, seed, time_s, memory_mib, os.path.join(tmp, "sample.tar")
                )
            )


class _Worker:
    """One stage 1 worker process and the job it is working on."""

    def __init__(self, context, args):
        self.context, self.args = context, args
        self.start()

    def start(self) -> None:
        self.conn, child = self.context.Pipe()
        self.process = self.context.Process(target=_serve, args=(child, *self.args), daemon=True)
        self.process.start()
        child.close()
        if self.conn.recv() != "ready":
            raise RuntimeError("a stage 1 worker did not start")
        self.job, self.since = None, 0.0

    def give(self, job: tuple) -> None:
        self.job, self.since = job, time.monotonic()
        self.conn.send(job)

    def replace(self) -> None:
        self.process.kill()
        self.process.join()
        self.start()

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except OSError:
            pass
        self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.kill()


def run_stage1(
    sources: list[tuple[str, bytes]],
    probes: list[tuple[str, bytes]],
    seed: int,
    count: int,
    workers: int,
    time_s: float,
    hang_s: float,
    memory_mib: int,
) -> list[dict]:
    """The result of every probe, then of every mutant, in index order."""
    from kraken.womd.records import record_format

    labels = [label for label, _ in sources]
    records = [data for _, data in sources]
    formats = [record_format(data) for data in records]
    context = multiprocessing.get_context("spawn")
    pool = [_Worker(context, (records, formats, labels, probes, seed, time_s, memory_mib)) for _ in range(workers)]
    jobs = [("probe", k) for k in range(len(probes))] + [("mutant", i) for i in range(count)]
    pending = jobs[::-1]
    results = []
    started, next_report = time.monotonic(), 1000
    try:
        for worker in pool:
            if pending:
                worker.give(pending.pop())
        while any(w.job is not None for w in pool):
            busy = {w.conn: w for w in pool if w.job is not None}
            for conn in wait(list(busy), timeout=1.0):
                worker = busy[conn]
                try:
                    results.append(conn.recv())
                except (EOFError, OSError):
                    worker.process.join()
                    results.append(
                        _lost(
                            sources,
                            probes,
                            seed,
                            worker.job,
                            "crash",
                            f"the worker died (exit code {worker.process.exitcode})",
                        )
                    )
                    worker.replace()
                worker.job = None
                if pending:
                    worker.give(pending.pop())
            for worker in pool:
                if worker.job is not None and time.monotonic() - worker.since > hang_s:
                    results.append(_lost(sources, probes, seed, worker.job, "hang", f"no answer in {hang_s:g} s"))
                    worker.replace()
                    if pending:
                        worker.give(pending.pop())
            if len(results) >= next_report:
                print(f"  stage 1: {len(results)} of {len(jobs)} ({time.monotonic() - started:.0f} s)", file=sys.stderr)
                next_report += 1000
    finally:
        for worker in pool:
            worker.stop()
    return sorted(results, key=lambda r: (r["job"] != "probe", r["index"]))


def _lost(sources, probes, seed: int, job: tuple, what: str, message: str) -> dict:
    """The result of a job whose worker hung or died."""
    from kraken.synth.mutate import mutant_at

    kind, index = job
    if kind == "mutant":
        name, source, _ = mutant_at([d for _, d in sources], seed, index)
        label = sources[source][0]
    else:
        name, label = "probe", probes[index][0]
    return {
        "job": kind,
        "index": index,
        "mutator": name,
        "source": label,
        "outcome": what,
        "cpu_s": None,
        "peak_mib": None,
        "finding": {"class": what, "type": "", "where": "", "message": message},
    }


def summarize_stage1(results: list[dict]) -> dict:
    """Mutants tried per mutator and outcome, the findings grouped by (class, type, where), the
    slowest mutants, and each probe's result."""
    by_mutator: dict = collections.defaultdict(collections.Counter)
    by_outcome: collections.Counter = collections.Counter()
    groups: dict = {}
    mutants = [r for r in results if r["job"] == "mutant"]
    for r in mutants:
        by_mutator[r["mutator"]][r["outcome"]] += 1
        by_outcome[r["outcome"]] += 1
        f = r["finding"]
        if f is not None:
            signature = (f["class"], f["type"], f["where"])
            group = groups.setdefault(
                signature,
                {
                    "class": f["class"],
                    "type": f["type"],
                    "where": f["where"],
                    "count": 0,
                    "mutators": collections.Counter(),
                    "examples": [],
                },
            )
            group["count"] += 1
            group["mutators"][r["mutator"]] += 1
            if len(group["examples"]) < 5:
                group["examples"].append(
                    {"index": r["index"], "mutator": r["mutator"], "source": r["source"], "message": f["message"]}
                )
    timed = sorted((r for r in mutants if r["cpu_s"] is not None), key=lambda r: -r["cpu_s"])
    probes = [
        {k: r[k] for k in ("source", "outcome", "cpu_s", "peak_mib", "finding")} for r in results if r["job"] == "probe"
    ]
    return {
        "records": len(mutants),
        "probes": probes,
        "by_mutator": {k: dict(sorted(v.items())) for k, v in sorted(by_mutator.items())},
        "by_outcome": dict(sorted(by_outcome.items())),
        "max_cpu_s": timed[0]["cpu_s"] if timed else 0.0,
        "slowest": [{k: r[k] for k in ("index", "mutator", "source", "outcome", "cpu_s")} for r in timed[:5]],
        "findings": [
            {**g, "mutators": dict(sorted(g["mutators"].items()))}
            for _, g in sorted(groups.items(), key=lambda item: -item[1]["count"])
        ],
    }


# Stage 2: mutants among valid records through the pipeline --------------------------------------


def _write(path: Path, records: list[bytes]) -> None:
    from kraken.womd.tfrecord import write_records

    write_records(str(path), records)


def write_pipeline_inputs(folder: Path, seed: int, run: int, mutants: int, womd: Path | None) -> dict:
    """Writes the stage 2 input files; returns what the checks need: the valid files' names, the
    anchors (scenario id -> (path, record index)) and the mutants made per mutator."""
    from kraken.synth.mutate import FRAMING_MUTATORS, MUTATORS, mutate
    from kraken.synth.scenario import generate_scene
    from kraken.synth.tf_example import tf_example_bytes_from_scene
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.tfrecord import read_records, record_frame

    encoders = {"scenario": scenario_bytes_from_scene, "tf_example": tf_example_bytes_from_scene}
    folder.mkdir(parents=True)
    real = None
    if womd is not None and womd.exists():
        real = scene_from_scenario_bytes(next(read_records(str(womd))).data)
    # Valid files. File indices 100 + run, ... keep the synthetic ids apart from stage 1's and
    # from the other runs'.
    valid = {
        "a-valid-0.tfrecord": [scenario_bytes_from_scene(generate_scene(seed, SPLIT, 100 + run, i)) for i in range(4)],
        "a-valid-1.tfrecord": [
            tf_example_bytes_from_scene(generate_scene(seed, SPLIT, 200 + run, i)) for i in range(3)
        ],
    }
    if real is not None:
        valid["a-valid-2.tfrecord"] = [scenario_bytes_from_scene(real)]
    for name, records in valid.items():
        _write(folder / name, records)

    pool = [generate_scene(seed, SPLIT, 300 + run, k) for k in range(3)] + ([real] if real is not None else [])
    names = list(MUTATORS)
    anchors = {}  # scenario id -> (path, record index)
    per_file = 12

    def anchor(fmt: str, path: Path, index: int) -> bytes:
        sid = f"fzanchor{run:03d}{len(anchors):05d}"
        anchors[sid] = (str(path), index)
        return encoders[fmt](dataclasses.replace(pool[len(anchors) % 3], scenario_id=sid))

    used = collections.Counter()
    for fmt_index, fmt in enumerate(encoders):
        # One file per format's share of the mutants: anchor, mutant, mutant, anchor, ...
        share = [i for i in range(mutants) if i % 2 == fmt_index]
        for part in range(0, len(share), per_file):
            path = folder / f"m-{fmt}-{part // per_file:02d}.tfrecord"
            records = []
            for j, i in enumerate(share[part : part + per_file]):
                if j % 2 == 0:
                    records.append(anchor(fmt, path, len(records)))
                name = names[(i // 2) % len(names)]
                rng = np.random.default_rng([seed, 2, run, i])
                scene = pool[int(rng.integers(len(pool)))]
                data = encoders[fmt](dataclasses.replace(scene, scenario_id=f"fzmutant{run:03d}{i:05d}"))
                donor = encoders[fmt](pool[(i + 1) % 3])
                records.append(mutate(name, data, rng, donor))
                used[name] += 1
            _write(path, records)
    for k, (name, mutator) in enumerate(FRAMING_MUTATORS.items()):
        rng = np.random.default_rng([seed, 3, run, k])
        path = folder / f"z-frame-{name}.tfrecord"
        body = b"".join(record_frame(anchor("scenario", path, r)) for r in range(3))
        path.write_bytes(mutator(body, rng))
        used[name] += 1
    return {"valid": sorted(valid), "anchors": anchors, "mutators": dict(sorted(used.items()))}


def run_preprocess(inputs: list[str], output: Path, timeout_s: float) -> tuple[int, str, float]:
    """`python -m pipelines.preprocess` over `inputs` with 2 workers: (rc, output tail, seconds)."""
    argv = [
        sys.executable,
        "-m",
        "pipelines.preprocess",
        "--output",
        str(output),
        "--scenes-per-shard",
        "4",
        "--formats",
        "wds",
        "--direct_num_workers=2",
        "--direct_running_mode=multi_processing",
    ]
    for pattern in inputs:
        argv += ["--input", pattern]
    start = time.monotonic()
    try:
        done = subprocess.run(
            argv,
            cwd=REPO,
            env=dict(os.environ, CUDA_VISIBLE_DEVICES=""),
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        rc, text = done.returncode, done.stdout + done.stderr
    except subprocess.TimeoutExpired as err:
        rc, text = -1, f"timed out after {timeout_s:g} s\n{err.stdout or ''}{err.stderr or ''}"
    return rc, text[-2000:], time.monotonic() - start


def shard_samples(output: Path) -> list[tuple[str, dict[str, bytes]]]:
    """(key, {member suffix: bytes}) of every sample in the output's tar shards, in shard order."""
    from kraken.format.tar import read_tar_file, tar_samples

    return [
        sample for path in sorted((output / "shards").glob("*.tar")) for sample in tar_samples(read_tar_file(str(path)))
    ]


def _slots(folder: Path) -> tuple[set, set]:
    """(path, record) of each record the TFRecord reader yields, and of each it reports as
    broken, over every file."""
    from kraken.womd.tfrecord import read_records

    yielded, reported = set(), set()
    for path in sorted(folder.iterdir()):
        errors = []
        yielded.update(
            (str(path), rec.index) for rec in read_records(str(path), handler=lambda e: errors.append(e) or True)
        )
        reported.update((str(path), err.record) for err in errors if err.record is not None)
    return yielded, reported


def check_pipeline(work: Path, seed: int, run: int, mutants: int, womd: Path | None, timeout_s: float) -> dict:
    """One stage 2 run (write inputs, the two pipeline runs, the checks): its figures and findings."""
    from kraken.errors import RecordError

    folder = work / "in"
    plan = write_pipeline_inputs(folder, seed, run, mutants, womd)
    findings = []
    rc_ref, log_ref, s_ref = run_preprocess([str(folder / "a-valid-*")], work / "ref", timeout_s)
    rc, log, s_fuzz = run_preprocess([str(folder / "*")], work / "fuzz", timeout_s)
    report = {
        "run": run,
        "files": len(list(folder.iterdir())),
        "mutants": mutants,
        "anchors": len(plan["anchors"]),
        "mutators": plan["mutators"],
        "seconds": {"reference": round(s_ref, 1), "fuzz": round(s_fuzz, 1)},
    }
    if rc_ref != 0 or rc != 0:
        findings.append({"class": "pipeline_failed", "message": f"rc {rc_ref} / {rc}: {log_ref[-600:]} {log[-1200:]}"})
        return {**report, "findings": findings}
    out = work / "fuzz"
    manifest = json.loads((out / "manifest.json").read_text())
    dead = [json.loads(line) for line in (out / "dead_letter.jsonl").read_text().splitlines()]
    totals = manifest["totals"]
    per_record = [e for e in dead if e["record"] is not None]
    report.update(
        records_in=totals["records_in"],
        scenes_out=totals["scenes_out"],
        dead_letters=len(dead),
        dead_by_kind=dict(sorted(collections.Counter(e["kind"] for e in dead).items())),
    )
    if totals["records_in"] != totals["scenes_out"] + len(per_record):
        findings.append(
            {
                "class": "accounting",
                "message": f"records_in {totals['records_in']} != scenes_out "
                f"{totals['scenes_out']} + {len(per_record)} dead letters of a record",
            }
        )
    for e in dead:
        if e["kind"] not in RecordError.KINDS or e["kind"] == "unexpected":
            findings.append(
                {
                    "class": "unexpected_dead_letter",
                    "message": f"{e['source']} record {e['record']}: {e['message'][:400]}",
                }
            )
    listed = shard_samples(out)
    samples = dict(listed)
    if len(samples) != len(listed):
        findings.append(
            {"class": "accounting", "message": f"{len(listed) - len(samples)} keys in more than one sample"}
        )
    seen = collections.Counter()
    where = {}
    for key, members in samples.items():
        meta = json.loads(members["meta.json"])
        seen[(meta["source"], meta["record"])] += 1
        where[key] = (meta["source"], meta["record"])
    seen.update((e["source"], e["record"]) for e in per_record)
    yielded, reported = _slots(folder)
    expected = yielded | reported
    twice = sorted(slot for slot, n in seen.items() if n > 1)
    if set(seen) != expected or twice:
        findings.append(
            {
                "class": "accounting",
                "message": f"slots missing {sorted(expected - set(seen))[:5]}, "
                f"not in the input {sorted(set(seen) - expected)[:5]}, counted twice {twice[:5]}",
            }
        )
    # An anchor is a valid record with an id of its own: a sample wherever the framing lets it through.
    for sid, slot in plan["anchors"].items():
        if slot in yielded and where.get(sid) != slot:
            entry = next((e for e in per_record if (e["source"], e["record"]) == slot), None)
            findings.append(
                {
                    "class": "anchor_lost",
                    "message": f"{slot[0]} record {slot[1]} ({sid}): "
                    + (entry["message"][:300] if entry else f"sample at {where.get(sid)}"),
                }
            )
    reference = dict(shard_samples(work / "ref"))
    for key, members in sorted(reference.items()):
        if samples.get(key) != members:
            findings.append(
                {
                    "class": "valid_sample_differs",
                    "message": f"sample {key}: "
                    f"{'missing' if key not in samples else 'member bytes differ'} in the run with mutants",
                }
            )
    report.update(valid_samples=len(reference), samples=len(samples), findings=findings)
    return report


# Report -------------------------------------------------------------------------------------------


def print_report(report: dict) -> None:
    s1 = report.get("stage1")
    if s1:
        print(
            f"stage 1: {s1['records']} mutants of {s1['sources']} sources, seed {report['seed']}, "
            f"{s1['seconds']:.0f} s ({s1['workers']} workers), max CPU per record {s1['max_cpu_s']:.2f} s"
        )
        outcomes = sorted(s1["by_outcome"])
        width = max(len(m) for m in s1["by_mutator"])
        print("  " + " " * width + "".join(f"{o[:14]:>15}" for o in outcomes))
        for mutator, counts in s1["by_mutator"].items():
            print(f"  {mutator:<{width}}" + "".join(f"{counts.get(o, 0):>15}" for o in outcomes))
        print(f"  {'all':<{width}}" + "".join(f"{s1['by_outcome'][o]:>15}" for o in outcomes))
        slowest = ", ".join(
            f"{r['index']} ({r['mutator']} of {r['source']}, {r['outcome']}) {r['cpu_s']:.2f} s"
            for r in s1["slowest"][:3]
        )
        print(f"  slowest: {slowest}")
        print(f"  findings: {sum(f['count'] for f in s1['findings'])} in {len(s1['findings'])} groups")
        for f in s1["findings"]:
            example = f["examples"][0]
            print(
                f"    {f['count']:>6} {f['class']} {f['type']} at {f['where']} (mutators {f['mutators']}); "
                f"e.g. index {example['index']} ({example['mutator']} of {example['source']}): {example['message'][:200]}"
            )
        for p in s1["probes"]:
            cpu = "-" if p["cpu_s"] is None else f"{p['cpu_s']:.2f} s"
            found = (
                "" if p["finding"] is None else f"; FINDING {p['finding']['class']}: {p['finding']['message'][:200]}"
            )
            print(f"  probe {p['source']}: {p['outcome']}, {cpu} CPU, traced peak {p['peak_mib']} MiB{found}")
    for run in report.get("stage2", []):
        print(
            f"stage 2 run {run['run']}: {run['files']} files, {run['mutants']} content mutants, {run['anchors']} anchors; "
            f"{run['seconds']['reference']:.0f} s + {run['seconds']['fuzz']:.0f} s"
        )
        if "records_in" in run:
            print(
                f"  records in {run['records_in']}, scenes out {run['scenes_out']}, dead letters {run['dead_letters']} "
                f"{run['dead_by_kind']}; valid samples compared: {run['valid_samples']}"
            )
        print(f"  findings: {len(run['findings'])}")
        for f in run["findings"]:
            print(f"    {f['class']}: {f['message'][:400]}")


def _save_findings(folder: Path, sources, seed: int, summary: dict) -> None:
    from kraken.synth.mutate import mutant_at

    folder.mkdir(parents=True, exist_ok=True)
    records = [d for _, d in sources]
    for group in summary["findings"]:
        for example in group["examples"][:1]:
            name, _, data = mutant_at(records, seed, example["index"])
            (folder / f"seed{seed}-{example['index']}-{name}.bin").write_bytes(data)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog=__doc__.split("\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--seed", type=int, default=0, help="campaign seed (default 0)")
    parser.add_argument(
        "--records", type=int, default=2000, help="stage 1 mutants (default 2000; 0 and --no-probes skip stage 1)"
    )
    parser.add_argument(
        "--synth-seeds", default="0,1,2", help="synthetic source seeds, comma-separated (default 0,1,2)"
    )
    parser.add_argument("--scenes-per-seed", type=int, default=2, help="synthetic source scenes per seed (default 2)")
    parser.add_argument(
        "--womd",
        type=Path,
        default=os.environ.get("KRAKEN_WOMD_RECORD"),
        help="a real WOMD TFRecord, its first record a source where it exists (default: $KRAKEN_WOMD_RECORD)",
    )
    parser.add_argument(
        "--no-probes",
        dest="probes",
        action="store_false",
        help="leave out the probe records (probe_records) of stage 1",
    )
    parser.add_argument("--workers", type=int, default=2, help="stage 1 worker processes (default 2)")
    # The costliest valid record found, a 2.4 MB Scenario whose 60,000-point lane zigzags across
    # the raster, takes ~2.3 s: the lane drawing is linear in the length of lane inside the raster.
    parser.add_argument("--time-s", type=float, default=5.0, help="CPU seconds a record may take (default 5)")
    parser.add_argument(
        "--hang-s", type=float, default=30.0, help="wall seconds before a worker is killed (default 30)"
    )
    parser.add_argument("--memory-mib", type=int, default=1024, help="address space a record may add (default 1024)")
    parser.add_argument("--pipeline-runs", type=int, default=1, help="stage 2 pipeline runs (default 1; 0 skips)")
    parser.add_argument("--pipeline-mutants", type=int, default=48, help="content mutants per stage 2 run (default 48)")
    parser.add_argument("--pipeline-timeout-s", type=float, default=900.0, help="limit per pipeline run (default 900)")
    parser.add_argument(
        "--work", type=Path, help="folder for the stage 2 inputs and outputs (default: a temporary one)"
    )
    parser.add_argument("--save-findings", type=Path, metavar="DIR", help="write the first mutant of each finding here")
    parser.add_argument("--out", type=Path, help="write the report here, as JSON")
    args = parser.parse_args(argv)

    report: dict = {"seed": args.seed}
    if args.records or args.probes:
        seeds = [int(s) for s in args.synth_seeds.split(",") if s]
        sources = source_records(args.womd, seeds, args.scenes_per_seed)
        start = time.monotonic()
        probes = probe_records() if args.probes else []
        results = run_stage1(
            sources, probes, args.seed, args.records, args.workers, args.time_s, args.hang_s, args.memory_mib
        )
        summary = summarize_stage1(results)
        report["stage1"] = {
            **summary,
            "sources": len(sources),
            "workers": args.workers,
            "seconds": time.monotonic() - start,
        }
        if args.save_findings and summary["findings"]:
            _save_findings(args.save_findings, sources, args.seed, summary)
    if args.pipeline_runs:
        report["stage2"] = []
        with tempfile.TemporaryDirectory(prefix="kraken-fuzz-") as tmp:
            work = args.work or Path(tmp)
            for run in range(args.pipeline_runs):
                report["stage2"].append(
                    check_pipeline(
                        work / f"run{run}", args.seed, run, args.pipeline_mutants, args.womd, args.pipeline_timeout_s
                    )
                )
    print_report(report)
    if args.out:
        args.out.write_text(json.dumps(report, indent=1, sort_keys=True) + "\n")
    stage1 = report.get("stage1", {})
    found = (
        sum(len(r["findings"]) for r in report.get("stage2", []))
        + len(stage1.get("findings", []))
        + sum(p["finding"] is not None for p in stage1.get("probes", []))
    )
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
