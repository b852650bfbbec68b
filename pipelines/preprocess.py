"""`kraken preprocess` (or `python -m pipelines.preprocess`): WOMD scenario TFRecords -> WebDataset / Zarr training shards.

Examples:
  kraken preprocess --input 'data/sample/*.tfrecord-*' --output data/shards \\
      --runner=FnApiRunner --direct_running_mode=multi_processing --direct_num_workers=2
  kraken preprocess --input 'data/sample/*.tfrecord-*' --output data/shards-200px \\
      --config configs/featurize/200px.toml
  python -m pipelines.preprocess --input a.tfrecord --input 'more/*.tfrecord' --output out \\
      --formats wds --split validation --scenes-per-shard 128
  python -m pipelines.preprocess \\
      --input 'gs://waymo_open_dataset_motion_v_1_2_0/uncompressed/scenario/training/training.tfrecord-*' \\
      --output gs://MY_BUCKET/kraken/training --runner=DataflowRunner --project=MY_PROJECT \\
      --region=us-central1 --temp_location=gs://MY_BUCKET/tmp --setup_file=./setup.py
  kraken preprocess --input 's3://kin/womd/*' --output s3://kout/run --s3_endpoint_url=http://127.0.0.1:9000

--config FILE chooses the featurizer (raster size, resolution, rotation to the SDC, history and
future length, gap limit; configs/featurize/default.toml documents every field); without it,
the defaults. Every option this parser does not know goes to Beam's PipelineOptions (--runner, --project,
--direct_num_workers, ...). `--runner=DirectRunner` (or none) runs on the FnApiRunner, the batch
engine DirectRunner falls back to anyway, because DirectRunner would first try to download the
Prism runner. `--runner=DaskRunner --dask_client_address=HOST:8786` runs on a dask.distributed
cluster (without an address, on a LocalCluster of this machine's cores). s3:// inputs and
outputs take Beam's S3Options (--s3_endpoint_url for an S3-compatible server, --s3_region_name,
...; credentials from the usual AWS variables or files), gs:// ones Beam's GCP options; see
docs/CLOUD.md. A rerun into the same --output resumes: finished shards are skipped. A run into
an --output that holds another configuration's results is refused, and so is a second run into
an --output another run is writing (pipelines/lock.py).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from kraken.paths import is_remote

__all__ = [
    "main",
    "run",
    "run_parsed",
    "add_arguments",
    "make_parser",
    "make_runner",
    "pipeline_options",
    "default_plan",
    "summary_text",
]

DEFAULT_SCENES_PER_SHARD = 256
LOG_LEVELS = ("debug", "info", "warning", "error", "critical")
_FNAPI = "FnApiRunner"
# Beam knows its Dask runner only by its full name.
_DASK = "apache_beam.runners.dask.dask_runner.DaskRunner"


def make_parser(prog: str = "python -m pipelines.preprocess") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description=__doc__.splitlines()[0],
        epilog=__doc__.split("\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser)
    return parser


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of preprocessing (also `kraken preprocess`'s); Beam's are not among them."""
    parser.add_argument(
        "--input", action="append", required=True, help="TFRecord file or glob, local, gs:// or s3:// (repeatable)"
    )
    parser.add_argument("--output", required=True, help="output folder or URL (gs://, s3://)")
    parser.add_argument("--formats", default="wds,zarr", help="comma-separated subset of wds,zarr (default: both)")
    parser.add_argument("--split", choices=("training", "validation", "testing"), default="training")
    parser.add_argument(
        "--input-format",
        choices=("auto", "scenario", "tf_example"),
        default="auto",
        help="WOMD record format: scenario/ or tf_example/ files (default auto: each file "
        "as its first record's format)",
    )
    parser.add_argument(
        "--scenes-per-shard",
        type=int,
        default=DEFAULT_SCENES_PER_SHARD,
        help=f"records per shard (default {DEFAULT_SCENES_PER_SHARD})",
    )
    parser.add_argument(
        "--log-level",
        choices=LOG_LEVELS,
        default="critical",
        help="Beam's log level, in the launcher and the local workers (default critical: "
        "only our progress, summary and failure lines; warning or debug show Beam's "
        "start-up warnings and more)",
    )
    parser.add_argument(
        "--plan",
        choices=("pipeline", "launcher"),
        default=None,
        help="where the shard plan (scan, layout, duplicate ids) is made: 'pipeline', by "
        "the workers, or 'launcher', here while the pipeline is built, one task per "
        "element (default: launcher on --runner=DaskRunner, whose GroupByKey would put "
        "every task in one partition; pipeline on every other runner)",
    )
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="featurizer config, TOML (configs/featurize/*.toml; default: the built-in "
        "defaults, as configs/featurize/default.toml)",
    )


def pipeline_options(beam_args: list[str], log_level: str = "critical"):
    """PipelineOptions from the arguments preprocess does not know, DirectRunner -> FnApiRunner,
    DaskRunner -> Beam's Dask runner; workers log at `log_level` unless the arguments say."""
    from apache_beam.options.pipeline_options import PipelineOptions, StandardOptions, WorkerOptions

    options = PipelineOptions(beam_args)
    standard = options.view_as(StandardOptions)
    if standard.runner in (None, "DirectRunner", "SwitchingDirectRunner"):
        standard.runner = _FNAPI
    elif standard.runner in ("DaskRunner", _DASK):
        standard.runner = _DASK
        from apache_beam.runners.dask.dask_runner import DaskOptions

        dask = options.view_as(DaskOptions)
        if dask.npartitions is None and dask.partition_size is None:
            dask.partition_size = 1  # each shard task its own Dask partition (pipelines.read.PlanShards)
    worker = options.view_as(WorkerOptions)
    if not any(a.startswith("--default_sdk_harness_log_level") for a in beam_args):
        # Workers log every bundle at INFO; progress is in the summaries, counters and summary.
        worker.default_sdk_harness_log_level = log_level.upper()
    return options


def default_plan(options) -> str:
    """Where the shard plan is made when --plan is not given: "launcher" on Beam's Dask runner
    (pipelines.read.PlanShards says why), "pipeline" on any other."""
    from apache_beam.options.pipeline_options import StandardOptions

    return "launcher" if options.view_as(StandardOptions).runner == _DASK else "pipeline"


def make_runner(options):
    """The runner object for `options`: an FnApiRunner that hands the options to its workers
    (as DirectRunner does) for --runner=FnApiRunner, else None (Beam picks it by name).

    With --direct_running_mode=multi_processing its workers are `python -m pipelines.worker`
    processes (Beam's own command with our log set-up first); the option is then handed to
    Beam as in_memory, because Beam replaces any worker command it is given in
    multi_processing mode (the worker count still applies: it starts that many processes)."""
    from apache_beam.options.pipeline_options import DirectOptions, StandardOptions

    if options.view_as(StandardOptions).runner != _FNAPI:
        return None
    from apache_beam.portability.api import beam_provision_api_pb2
    from apache_beam.runners.portability.fn_api_runner import fn_runner
    from apache_beam.runners.portability.portable_runner import JobServiceHandle
    from apache_beam.transforms import environments

    environment = None
    direct = options.view_as(DirectOptions)
    if direct.direct_running_mode == "multi_processing":
        direct.direct_running_mode = "in_memory"
        environment = environments.SubprocessSDKEnvironment.from_command_string(f"{sys.executable} -m pipelines.worker")
    encoded = JobServiceHandle.encode_pipeline_options(options.get_all_options())
    info = fn_runner.ExtendedProvisionInfo(beam_provision_api_pb2.ProvisionInfo(pipeline_options=encoded))
    return fn_runner.FnApiRunner(default_environment=environment, provision_info=info)


def _inspect_hint(manifest: dict, output: str) -> str:
    tars = [f["path"] for s in manifest["shards"] for f in s["files"] if f["path"].endswith(".tar")]
    hint = f"kraken inspect ls {output}"
    return f"{hint}   (or: tar tvf {output}/shards/{tars[0]} | head)" if tars and not is_remote(output) else hint


def run(argv: list[str] | None = None) -> int:
    """Runs the pipeline; returns the exit status (2 for a refused or bad invocation, 1 for a
    run that failed on its output, e.g. a full disk)."""
    args, beam_args = make_parser().parse_known_args(argv)
    return run_parsed(args, beam_args)


def run_parsed(args: argparse.Namespace, beam_args: list[str]) -> int:
    """`run` after argument parsing: `args` of add_arguments, `beam_args` for PipelineOptions."""
    from pipelines.worker import LOG_LEVEL_ENV, fix_mmap_threshold, prepare_process, quiet_logging

    prepare_process()  # no GPUs, here and in the local runner's workers (they inherit it)
    fix_mmap_threshold()
    os.environ[LOG_LEVEL_ENV] = args.log_level  # for the local workers, before their Beam import
    quiet_logging(args.log_level)
    import apache_beam as beam
    from apache_beam.io.filesystems import FileSystems

    from kraken.features import FeaturizeConfig
    from kraken.features.config import load_featurize_config
    from pipelines.job import PreprocessJob
    from pipelines.lock import output_lock
    from pipelines.manifest import OutputConflict, check_output
    from pipelines.progress import Progress, plan_path
    from pipelines.read import match_inputs
    from pipelines.write import complete_shards, read_text, remove_staging

    options = pipeline_options(beam_args, args.log_level)
    # Beam's filesystems take their configuration (S3Options' endpoint and keys, GCP's project
    # and credentials) from the options set here; Beam sets them itself only once a Pipeline is
    # built, and the inputs are matched, the output claimed and locked before that.
    FileSystems.set_options(options)
    output = args.output.rstrip("/") if is_remote(args.output) else os.path.abspath(args.output)
    try:
        config = load_featurize_config(args.config) if args.config else FeaturizeConfig()
        inputs = match_inputs(args.input)
        job = PreprocessJob(
            inputs=tuple(inputs),
            output=output,
            split=args.split,
            formats=tuple(f.strip() for f in args.formats.split(",") if f.strip()),
            scenes_per_shard=args.scenes_per_shard,
            config=config,
            input_format=args.input_format,
            plan=args.plan or default_plan(options),
        )
    except (ValueError, OSError) as err:  # a bad option or config; inputs missing or their store unreachable
        print(f"preprocess: {err}", file=sys.stderr)
        return 2
    try:
        with output_lock(output, options) as lock:
            check_output(output, job.identity())
            if lock is None:
                print(
                    f"preprocess: note: {output} is not locked against a second run (this store has no "
                    "conditional create here; see pipelines/lock.py)",
                    file=sys.stderr,
                )
            elif lock.get("took_over"):
                print(f"preprocess: note: took over the run lock of a dead run ({lock['took_over']})", file=sys.stderr)
            remove_staging(output)
            complete = complete_shards(output, job.split)
            print(
                f"preprocess: {len(inputs)} input files, {sum(f.size for f in inputs)} bytes -> {output} "
                f"(config {job.config.config_hash()}, {len(complete)} shards already complete)",
                flush=True,
            )
            start = time.perf_counter()
            failure = _run_pipeline(beam, make_runner(options), options, job, complete, Progress)
            if failure is not None:
                print(
                    f"preprocess: failed: {failure}\n  the shards committed so far are kept (each has its "
                    "summary); fix the cause and rerun the same command to resume",
                    file=sys.stderr,
                )
                return 1
            seconds = time.perf_counter() - start
            remove_staging(output)
            _remove(plan_path(output))
            manifest = json.loads(read_text(f"{output}/manifest.json"))
    except OutputConflict as err:  # another configuration's output, or another run is writing it
        print(f"preprocess: refused: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # OUTPUT cannot be created, locked or read
        print(f"preprocess: {err}", file=sys.stderr)
        return 2
    print(summary_text(manifest, output, seconds, len(complete)))
    return 0


def _run_pipeline(beam, runner, options, job, complete: dict, progress) -> str | None:
    """Builds and runs the pipeline; returns None when it finished, else the reason of a failure
    that a rerun resumes from (re-raises anything else: a bug, whose traceback is the report)."""
    from pipelines.job import build_pipeline

    try:
        with progress(job.output, job.split), beam.Pipeline(runner=runner, options=options) as p:
            build_pipeline(p, job, complete)
    except Exception as err:  # noqa: BLE001 - explained or re-raised
        reason = _run_failure(err)
        if reason is None:
            raise
        return reason
    dask_client = getattr(p.result, "client", None)
    if dask_client is not None:
        dask_client.close()  # Beam's Dask runner leaves its client connected to the cluster
    return None


# How the local runners report a worker process that died (killed, out of memory).
_WORKER_DIED = ("Channel closed prematurely", "Worker subprocess exited")


def _run_failure(err: BaseException) -> str | None:
    """What went wrong, for the failures that a rerun resumes from: an OSError writing the output
    (a worker's error arrives as text inside Beam's) or a worker process that died; else None
    (a bug: the traceback is the report)."""
    if isinstance(err, OSError):
        return str(err)
    lines = [line.strip() for line in str(err).splitlines()]
    found = [
        line
        for line in lines
        if line.startswith(("OSError: [Errno", "PermissionError: [Errno", "FileNotFoundError: [Errno"))
    ]
    if found:
        return found[-1].split(": ", 1)[1]
    # Beam's own filesystem calls (a shard's summary looked up, an input opened) on a store
    # that failed: the message names the path and the store's error.
    found = [line for line in lines if line.startswith("apache_beam.io.filesystem.BeamIOError: ")]
    if found:
        return found[-1].split(": ", 1)[1]
    if any(marker in str(err) for marker in _WORKER_DIED):
        return (
            f"a worker process ended in the middle of a shard (killed, or out of memory?): {str(err).splitlines()[0]}"
        )
    return None


def _remove(path: str) -> None:
    from pipelines.write import delete_objects

    if is_remote(path):
        delete_objects([path])
    elif os.path.exists(path):
        os.remove(path)


def summary_text(manifest: dict, output: str, seconds: float, skipped: int) -> str:
    t = manifest["totals"]
    errors = ", ".join(f"{k} {v}" for k, v in t["errors_by_kind"].items()) or "none"
    per_scene = ", ".join(f"{k} {v / 1024:.1f} KiB" for k, v in t["bytes_per_scene"].items())
    rate = (t["records_in"] / seconds) if seconds > 0 else 0.0
    lines = [
        f"preprocess: done in {seconds:.1f} s",
        f"  scenes in {t['records_in']}, out {t['scenes_out']}, errors {t['errors']} ({errors}), "
        f"duplicates {t.get('duplicates', 0)}",
        f"  decode: {t.get('slow_decodes', 0)} of {t['scenes_out']} scenes took the slow pure-Python path"
        f" (0 for well-formed input)",
        f"  shards {t['shards']} ({skipped} skipped as already complete), bytes per scene: {per_scene or '-'}",
        f"  {rate:.1f} records/s end to end (this run)",
        f"  outputs: {output}/manifest.json, stats.json, dead_letter.jsonl, shards/",
        f"  look at one: {_inspect_hint(manifest, output)}",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    sys.exit(run(argv))


if __name__ == "__main__":
    main()
