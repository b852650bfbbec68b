"""The preprocessing pipeline, step by step: WOMD scenario TFRecords -> per-scene training shards.

    PlanShards    match, scan framing, plan the shard layout, one task per shard    (read.py)
    BuildShards   per shard: read its records, decode, featurize, encode         (build.py)
                  (featurize.py), write tar / zarr + summary atomically          (write.py)
    WriteManifest manifest.json, stats.json, dead_letter.jsonl                   (manifest.py)

Unreadable files leave PlanShards on its file-errors output; bad records end in their shard's
dead letters, tagged with the stage (read or decode) that refused them. All end up in
dead_letter.jsonl, counted in the manifest and in Beam counters (namespace "kraken").
"""

from __future__ import annotations

import dataclasses

import apache_beam as beam

from kraken.errors import UserError
from pipelines.build import BuildShards
from pipelines.duplicates import SettleCopies
from pipelines.manifest import WriteManifest, code_version
from pipelines.progress import write_plan
from pipelines.read import InputFile, PlanShards
from pipelines.write import FORMATS, ReadShardSummaries

__all__ = ["PreprocessJob", "build_pipeline", "PLANS"]

PLANS = ("pipeline", "launcher")  # where PlanShards runs (PreprocessJob.plan)


@dataclasses.dataclass(frozen=True)
class PreprocessJob:
    """Everything one run is about.

    Attributes:
      inputs: the sorted input files (pipelines.read.match_inputs).
      output: OUTPUT folder or URL.
      split: "training", "validation" or "testing" (written into every sample's meta).
      formats: a subset of ("wds", "zarr").
      scenes_per_shard: records per shard.
      config: the kraken.features.FeaturizeConfig.
      input_format: "auto" (each file as its first record's format), "scenario" or "tf_example".
      plan: where the shard plan is made: "pipeline" (by the workers) or "launcher" (here, while
        the pipeline is built; what Beam's Dask runner needs, see pipelines.read.PlanShards).
    """

    inputs: tuple[InputFile, ...]
    output: str
    split: str
    formats: tuple[str, ...]
    scenes_per_shard: int
    config: object
    input_format: str = "auto"
    plan: str = "pipeline"

    def __post_init__(self):
        if self.split not in ("training", "validation", "testing"):
            raise UserError(f"split should be training, validation or testing, got {self.split!r}")
        bad = [f for f in self.formats if f not in FORMATS]
        if bad or not self.formats:
            raise UserError(
                f"formats should be a non-empty subset of {','.join(FORMATS)}, got {','.join(self.formats)}"
            )
        if self.scenes_per_shard < 1:
            raise UserError(f"scenes_per_shard should be >= 1, got {self.scenes_per_shard}")
        if self.input_format not in ("auto", "scenario", "tf_example"):
            raise UserError(f"input_format should be auto, scenario or tf_example, got {self.input_format!r}")
        if self.plan not in PLANS:
            raise UserError(f"plan should be {' or '.join(PLANS)}, got {self.plan!r}")

    def identity(self) -> dict:
        """What must match for two runs to share an OUTPUT (the marker file's content)."""
        from kraken.format import CONTRACT_VERSION

        return {
            "config_hash": self.config.config_hash(),
            "contract_version": CONTRACT_VERSION,
            "split": self.split,
            "scenes_per_shard": self.scenes_per_shard,
            "formats": list(self.formats),
            "inputs": [[f.path, f.size] for f in self.inputs],
        }

    def header(self) -> dict:
        """The manifest's description of the run (no timestamps, nothing about the runner)."""
        from kraken.format import CONTRACT_VERSION

        return {
            "contract_version": CONTRACT_VERSION,
            "config_hash": self.config.config_hash(),
            "config": self.config.to_dict(),
            "code_version": code_version(),
            "split": self.split,
            "scenes_per_shard": self.scenes_per_shard,
            "formats": list(self.formats),
        }


def build_pipeline(p: beam.Pipeline, job: PreprocessJob, complete: dict[int, str]) -> beam.PCollection:
    """Adds the preprocessing steps to `p`.

    Args:
      p: the pipeline.
      job: what to do.
      complete: shard number -> summary path of the shards an earlier run finished; they are
        neither read nor written again, their summaries feed the manifest.

    Returns:
      The manifest's totals (one dict), once everything is written.
    """
    attrs = {"config_hash": job.config.config_hash(), "split": job.split}
    settle = SettleCopies(job.config, job.split, job.input_format)
    plan = p | "PlanShards" >> PlanShards(
        list(job.inputs), job.scenes_per_shard, settle, frozenset(complete), in_launcher=job.plan == "launcher"
    )
    _ = plan["layout"] | "RecordPlanForProgress" >> beam.Map(write_plan, job.output, frozenset(complete))
    written = plan["tasks"] | "BuildShards" >> BuildShards(
        job.output, job.split, job.formats, attrs, job.config, job.input_format
    )
    earlier = p | "ReadCompleteShardSummaries" >> ReadShardSummaries(list(complete.values()))
    summaries = (written, earlier) | "GatherShardSummaries" >> beam.Flatten()
    return {"summaries": summaries, "file_errors": plan["file_errors"], "layout": plan["layout"]} | (
        "WriteManifest" >> WriteManifest(job.output, job.identity(), job.header())
    )
