"""`kraken inspect ls OUTPUT`: what a pipeline output holds, from its manifest, shards checked by size.

Examples:
  kraken inspect ls data/shards
  kraken inspect ls data/shards --json

Exit status 1 when a shard is missing, differs in size from the manifest, has no summary, or
a shard on disk is not in the manifest (full checksums: `kraken inspect validate`).
"""

from __future__ import annotations

from kraken.cli.inspect._common import add_json, emit_json, fmt_bytes, open_output

__all__ = ["add_parser", "run", "format_ls"]


def add_parser(verbs) -> None:
    p = verbs.add_parser(
        "ls",
        help="splits, shards, scenes, bytes, formats, contract and config of an output",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("output", metavar="OUTPUT", help="pipeline output folder (holding manifest.json)")
    add_json(p)


def format_ls(r: dict) -> str:
    code = r.get("code_version") or {}
    cfg = r.get("config") or {}
    raster, agents = cfg.get("raster", {}), cfg.get("agents", {})
    lines = [
        f"{r['output']}: split {r['split']}, {r['scenes']} scenes in {r['num_shards']} shards "
        f"({r['scenes_per_shard']} per shard), formats {','.join(r['formats'] or [])}",
        f"  contract v{r['contract_version']}, manifest v{r['manifest_version']}, kraken {code.get('kraken', '?')}"
        f"{' (git ' + code['git'] + ')' if code.get('git') else ''}, config {r['config_hash']}",
        f"  config: raster {raster.get('size')} px x {raster.get('resolution')} m, rotate_to_sdc "
        f"{raster.get('rotate_to_sdc')}; history {agents.get('history_steps')}, future {agents.get('future_steps')}, "
        f"max_gap {agents.get('max_gap')}",
        f"  inputs: {r['inputs']} files, {fmt_bytes(r['input_bytes'])}, {r['records_in']} records -> "
        f"{r['scenes']} scenes, {r['errors']} errors"
        + (f" ({', '.join(f'{k} {v}' for k, v in r['errors_by_kind'].items())})" if r["errors_by_kind"] else ""),
        "  bytes: "
        + ", ".join(
            f"{fmt} {fmt_bytes(n)} ({fmt_bytes(r['bytes_per_scene'].get(fmt))}/scene)"
            for fmt, n in r["bytes_by_format"].items()
        ),
        f"  {'shard':<24} {'scenes':>6} {'errors':>6} {'wds':>10} {'zarr':>10}  status",
    ]
    for s in r["shards"]:
        lines.append(
            f"  {s['name']:<24} {s['scenes']:>6} {s['errors']:>6} {fmt_bytes(s['bytes'].get('wds')):>10} "
            f"{fmt_bytes(s['bytes'].get('zarr')):>10}  {s['status']}"
        )
    for name in r["extra_on_disk"]:
        lines.append(f"  {name:<24} NOT IN THE MANIFEST")
    lines.append(
        f"{len(r['problems'])} problem(s)" if r["problems"] else "all shards present, sizes match the manifest"
    )
    return "\n".join(lines)


def run(args) -> int:
    from kraken.inspect.reports import ls_report

    report = ls_report(open_output(args.output))
    if args.json:
        emit_json(report)
    else:
        print(format_ls(report))
    return 1 if report["problems"] else 0
