"""`kraken inspect validate OUTPUT`: check a pipeline output against its manifest and the contract.

Examples:
  kraken inspect validate data/shards
  kraken inspect validate data/shards --json

Checks: every shard file's sha256 (Zarr stores: the tree sha256) and size against the
manifest; shard summaries against the manifest; the contract version; every sample decodes
(dtypes and shapes, kraken.format) with finite floats, one SDC, the manifest's config hash and
split; tar, summary and Zarr store hold the same scenes; no scene twice; totals, stats.json
and dead_letter.jsonl agree. Exit status 1, with one line per problem, when anything is wrong.
"""

from __future__ import annotations

from kraken.cli.inspect._common import add_json, emit_json, open_output

__all__ = ["add_parser", "run"]


def add_parser(verbs) -> None:
    p = verbs.add_parser(
        "validate",
        help="checksums, contract, decodability and consistency of an output",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("output", metavar="OUTPUT", help="pipeline output folder")
    p.add_argument(
        "--no-zarr", action="store_true", help="do not decode the Zarr stores (their checksums are still checked)"
    )
    add_json(p)


def run(args) -> int:
    from kraken.inspect.check import validate_output

    report = validate_output(open_output(args.output), check_zarr=not args.no_zarr)
    if args.json:
        emit_json(report)
    else:
        head = (
            f"{report['output']}: {report['shards']} shards, {report['scenes']} scenes "
            f"({report['scenes_decoded']} decoded), {report['dead_letters']} dead letters"
        )
        if report["ok"]:
            print(f"{head}: OK")
        else:
            print(f"{head}: {len(report['problems'])} problem(s)")
            for p in report["problems"]:
                print(f"  {p}")
    return 0 if report["ok"] else 1
