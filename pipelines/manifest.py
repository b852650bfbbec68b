"""Writes what a run leaves beside its shards: manifest.json, stats.json, dead_letter.jsonl, the marker.

Their names and contents are kraken.format.manifest's (the one place for the output layout,
shared with every reader); this module claims OUTPUT and writes them from the Beam job.

OUTPUT/
    kraken-output.json   written first, before any shard: the run's identity (featurize config
                         hash, split, scenes per shard, formats, contract version, inputs with
                         sizes). A later run into the same OUTPUT must have the same identity,
                         or it is refused: its shards would silently mix with these.
    manifest.json        inputs (path, bytes, records), every shard (scenes, first record,
                         each file with bytes and sha256; a Zarr store as its file count,
                         bytes and a tree sha256, its files listed in the shard summary),
                         totals, config and its hash, code and contract version. No timestamps
                         and nothing about the runner: the same inputs and config give the
                         same bytes.
    stats.json           pipelines.stats.finalize_stats
    dead_letter.jsonl    one JSON object per failed record or file, sorted by (source,
                         record, stage, kind)

All three are derived from the shard summaries, so a resumed run writes exactly what an
uninterrupted one does.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import subprocess

import apache_beam as beam
from apache_beam.io.filesystems import FileSystems
from apache_beam.transforms import combiners

import kraken
from kraken.format.manifest import MANIFEST, MARKER, build_manifest, encode_json, sorted_dead_letters
from kraken.paths import is_remote
from pipelines.stats import SceneStatsFn, error_stats
from pipelines.write import exists, list_objects, read_text, summary_path, write_text

__all__ = [
    "OutputConflict",
    "code_version",
    "check_output",
    "WriteManifest",
]


class OutputConflict(ValueError):
    """OUTPUT holds the results of a different configuration or input (or is not ours)."""


@functools.lru_cache(maxsize=1)
def code_version() -> dict:
    """kraken.__version__, plus `git describe` of the checkout the code runs from, if any."""
    out = {"kraken": kraken.__version__}
    root = os.path.dirname(os.path.dirname(os.path.abspath(kraken.__file__)))
    try:
        described = subprocess.run(
            ["git", "-C", root, "describe", "--always", "--dirty", "--tags"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        described = ""
    if described:
        out["git"] = described
    return out


def check_output(output: str, identity: dict) -> None:
    """Refuses an OUTPUT that holds another run's results; claims an empty or new one.

    Raises:
      OutputConflict: naming what differs.
    """
    marker_path = FileSystems.join(output, MARKER)
    if exists(marker_path):
        theirs = json.loads(read_text(marker_path))
        if theirs != identity:
            keys = sorted(set(theirs) | set(identity))
            diffs = [k for k in keys if theirs.get(k) != identity.get(k)]
            detail = "; ".join(f"{k}: {_short(theirs.get(k))} there, {_short(identity.get(k))} here" for k in diffs)
            raise OutputConflict(
                f"--output {output} holds the results of a different configuration ({detail}). "
                "Write to another --output, or delete that one to start over."
            )
        return
    ours = {".kraken-run.lock", ".kraken-plan.json"}  # pipelines.lock, pipelines.progress
    if not is_remote(output):
        theirs = set(os.listdir(output)) - ours if os.path.isdir(output) else set()
    else:  # a few names are enough to tell (a bucket root may hold millions)
        theirs = {url[len(output) + 1 :] for url in list_objects(f"{output}/", limit=len(ours) + 1)} - ours
    if theirs:
        what = "folder" if not is_remote(output) else "prefix"
        raise OutputConflict(
            f"--output {output} is a non-empty {what} without {MARKER} (it holds {sorted(theirs)[0]}): it is not "
            "the output of this pipeline, and nothing in it will be overwritten. Choose an empty or new "
            f"{what}."
        )
    write_text(marker_path, encode_json(identity))


def _short(value) -> str:
    text = json.dumps(value, sort_keys=True)
    return (
        text
        if len(text) <= 80
        else f"{text[:38]}...{text[-38:]} (sha256 {hashlib.sha256(text.encode()).hexdigest()[:12]})"
    )


class WriteManifest(beam.PTransform):
    """{"summaries", "file_errors", "layout"} -> writes manifest.json, stats.json, dead_letter.jsonl."""

    def __init__(self, output: str, identity: dict, header: dict):
        super().__init__()
        self._output = output
        self._identity = identity
        self._header = header

    def expand(self, pcolls):
        summaries, file_errors, layout = pcolls["summaries"], pcolls["file_errors"], pcolls["layout"]
        stats = (
            (
                summaries | "TakeShardStats" >> beam.Map(lambda s: s["stats"]),
                file_errors | "CountFileErrors" >> beam.Map(lambda e: error_stats(e["kind"])),
            )
            | "GatherStats" >> beam.Flatten()
            | "CombineStats" >> beam.CombineGlobally(SceneStatsFn())
        )
        all_summaries = summaries | "CollectShardSummaries" >> combiners.ToList()
        all_errors = file_errors | "CollectFileErrors" >> combiners.ToList()
        return (
            summaries.pipeline
            | "StartManifest" >> beam.Create([None])
            | "WriteManifestFiles"
            >> beam.Map(
                self._write,
                beam.pvalue.AsSingleton(all_summaries),
                beam.pvalue.AsSingleton(all_errors),
                beam.pvalue.AsSingleton(layout),
                beam.pvalue.AsSingleton(stats),
            )
        )

    def _write(self, _, summaries, file_errors, layout, stats):
        manifest = build_manifest(self._identity, self._header, summaries, file_errors, layout, stats)
        join = FileSystems.join
        # The dead letters come from the summary files, a shard at a time: they do not travel
        # with the summaries (an input of 20k bad records cost the launcher 50 MiB that way).
        shard_dead = (
            json.loads(read_text(summary_path(self._output, manifest["split"], s["shard"])))["dead_letter"]
            if s["errors"]
            else []
            for s in manifest["shards"]
        )
        write_text(
            join(self._output, "dead_letter.jsonl"),
            (json.dumps(e, sort_keys=True) + "\n" for e in sorted_dead_letters(shard_dead, file_errors)),
        )
        write_text(join(self._output, "stats.json"), encode_json(stats))
        # Last: a manifest that exists describes a finished run.
        write_text(join(self._output, MANIFEST), encode_json(manifest))
        return manifest["totals"]
