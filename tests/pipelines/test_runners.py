"""The pipeline builds (graph constructed, DoFns pickled, not run) for the runners used at scale."""

from __future__ import annotations

import apache_beam as beam
import pytest

from pipelines.job import PreprocessJob, build_pipeline
from pipelines.preprocess import make_runner, pipeline_options
from pipelines.read import InputFile

pytestmark = pytest.mark.etl

BUCKET = "gs://waymo_open_dataset_motion_v_1_2_0/uncompressed/scenario/training"
RUNNERS = {
    "dataflow": [
        "--runner=DataflowRunner",
        "--project=my-project",
        "--region=us-central1",
        "--temp_location=gs://my-bucket/tmp",
        "--setup_file=./setup.py",
        "--machine_type=n2-standard-4",
        "--max_num_workers=64",
        "--experiments=use_runner_v2",
    ],
    "flink": [
        "--runner=FlinkRunner",
        "--flink_master=localhost:8081",
        "--environment_type=DOCKER",
        "--environment_config=ghcr.io/me/kraken-beam:0.1.0",
        "--parallelism=16",
    ],
    "spark": [
        "--runner=SparkRunner",
        "--spark_master_url=spark://localhost:7077",
        "--environment_type=DOCKER",
        "--environment_config=ghcr.io/me/kraken-beam:0.1.0",
    ],
}
LABELS = (
    "PlanShards",
    "PlanShards/ScanRecordFraming",
    "PlanShards/DistributeShardTasks",
    "BuildShards/ReadDecodeFeaturizeWrite",
    "WriteManifest/WriteManifestFiles",
)


@pytest.mark.parametrize("runner", sorted(RUNNERS))
def test_pipeline_builds_for(runner):
    from kraken.features import FeaturizeConfig

    options = pipeline_options(RUNNERS[runner])
    assert make_runner(options) is None  # these are picked by name, not built here
    inputs = tuple(InputFile(i, f"{BUCKET}/training.tfrecord-{i:05d}-of-01000", 1 << 30) for i in range(3))
    job = PreprocessJob(inputs, "gs://my-bucket/kraken/training", "training", ("wds", "zarr"), 256, FeaturizeConfig())
    # The real runner object, the graph translated to the portable API: no cluster, no credentials.
    p = beam.Pipeline(options=options)
    assert type(p.runner).__name__.lower().startswith(runner)
    build_pipeline(p, job, {5: "gs://my-bucket/kraken/training/shards/training-000005.summary.json"})
    proto = p.to_runner_api()
    labels = {t.unique_name for t in proto.components.transforms.values()}
    assert set(LABELS) <= labels


@pytest.mark.parametrize("args", [[], ["--runner=DirectRunner"], ["--runner=SwitchingDirectRunner"]])
def test_direct_runner_means_the_fnapi_runner(args):
    options = pipeline_options([*args, "--direct_num_workers=2"])
    assert options.get_all_options()["runner"] == "FnApiRunner"
    runner = make_runner(options)
    assert type(runner).__name__ == "FnApiRunner"
    assert type(runner._default_environment).__name__ == "EmbeddedPythonEnvironment"  # in-process workers
    # The workers get the options as DirectRunner would hand them over, the log level included.
    handed = runner._provision_info.provision_info.pipeline_options.fields
    assert handed["beam:option:direct_num_workers:v1"].string_value == "2"
    assert handed["beam:option:default_sdk_harness_log_level:v1"].string_value == "CRITICAL"


def test_dask_runner_is_beams_dask_runner_by_its_path():
    options = pipeline_options(["--runner=DaskRunner"])
    assert options.get_all_options()["runner"] == "apache_beam.runners.dask.dask_runner.DaskRunner"
    assert make_runner(options) is None


def test_worker_log_level_is_ours_unless_the_arguments_say():
    assert pipeline_options([], log_level="warning").get_all_options()["default_sdk_harness_log_level"] == "WARNING"
    given = pipeline_options(["--default_sdk_harness_log_level=DEBUG"], log_level="warning")
    assert given.get_all_options()["default_sdk_harness_log_level"] == "DEBUG"


def test_multi_processing_workers_run_our_worker_module():
    options = pipeline_options(["--direct_running_mode=multi_processing", "--direct_num_workers=2"])
    runner = make_runner(options)
    assert runner._default_environment.command_string.endswith(" -m pipelines.worker")
    # Handed to Beam as in_memory (Beam would replace our worker command otherwise).
    assert options.get_all_options()["direct_running_mode"] == "in_memory"
    handed = runner._provision_info.provision_info.pipeline_options.fields
    assert handed["beam:option:direct_running_mode:v1"].string_value == "in_memory"


def test_the_plan_is_made_in_the_launcher_by_default_only_on_dask():
    from pipelines.preprocess import default_plan, make_parser

    assert default_plan(pipeline_options(["--runner=DaskRunner"])) == "launcher"
    assert default_plan(pipeline_options([])) == "pipeline"
    assert default_plan(pipeline_options(RUNNERS["dataflow"])) == "pipeline"
    args, _ = make_parser().parse_known_args(["--input", "a", "--output", "b", "--plan", "launcher"])
    assert args.plan == "launcher"
    assert "--plan" in make_parser().format_help()
