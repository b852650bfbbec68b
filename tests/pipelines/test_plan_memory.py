"""The launcher's memory while the pipeline plans: the per-record framing of every input passes
through it on the local runner, and its peak must not follow the record count."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytestmark = pytest.mark.etl

# The planner alone, as a run with every shard already complete does it, on the multi-process
# local runner: the launcher here is this process, set up as pipelines.preprocess sets it up.
_PLAN_ONLY = """
import sys
from pipelines.worker import fix_mmap_threshold
fix_mmap_threshold()
import apache_beam as beam
from pipelines.preprocess import make_runner, pipeline_options
from kraken.features import FeaturizeConfig
from pipelines.duplicates import SettleCopies
from pipelines.read import PlanShards, match_inputs

files = match_inputs([sys.argv[1]])
shards = -(-sum(int(line) for line in sys.argv[2:]) // 1000)
options = pipeline_options(["--direct_running_mode=multi_processing", "--direct_num_workers=2"])
with beam.Pipeline(runner=make_runner(options), options=options) as p:
    plan = p | PlanShards(files, 1000, SettleCopies(FeaturizeConfig(), "training"), frozenset(range(shards)))
    _ = plan["layout"] | beam.Map(lambda layout: layout.total)
for line in open("/proc/self/status"):
    if line.startswith("VmHWM:"):
        print(int(line.split()[1]) // 1024)
"""


def _scenario_with_only_an_id(i: int) -> bytes:
    sid = f"{(i * 2654435761) % 2**64:016x}".encode()  # 16 hex digits, as WOMD's
    return b"\x2a" + bytes([len(sid)]) + sid  # Scenario field 5, scenario_id


def test_planning_100k_records_costs_the_launcher_little_more_than_10k(tmp_path, repo_root):
    from kraken.womd.tfrecord import write_records

    def peak_mib(per_file: int) -> int:
        folder = tmp_path / f"in{per_file}"
        folder.mkdir()
        for f in range(10):
            write_records(
                str(folder / f"part-{f:02d}.tfrecord"),
                [_scenario_with_only_an_id(f * per_file + r) for r in range(per_file)],
            )
        done = subprocess.run(
            [sys.executable, "-c", _PLAN_ONLY, str(folder / "*"), *[str(per_file)] * 10],
            cwd=repo_root,
            capture_output=True,
            text=True,
            check=True,
        )
        return int(done.stdout.split()[-1])

    small, large = peak_mib(1_000), peak_mib(10_000)
    # Measured: +3-5 MiB; with the framing in the layout output, pickled raw and glibc's
    # default mmap threshold, +25-30 MiB.
    assert large - small < 12, f"launcher peak {small} MiB planning 10k records, {large} MiB planning 100k"
