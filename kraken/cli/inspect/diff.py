"""`kraken inspect diff OUTPUT_A OUTPUT_B`: do two pipeline outputs hold the same scenes?

Examples:
  kraken inspect diff data/shards-a data/shards-b
  kraken inspect diff data/shards-a data/shards-b --json --limit 10

Scenes are matched by scenario id, whatever shard holds them. Identical member bytes mean an
identical scene; otherwise both are decoded and each differing field is reported: meta keys by
value, arrays by how many elements differ and the largest and mean absolute difference.
Exit status 0 when the outputs hold the same scenes with the same content, 1 otherwise.
"""

from __future__ import annotations

from kraken.cli.inspect._common import add_json, emit_json, open_output

__all__ = ["add_parser", "run"]


def add_parser(verbs) -> None:
    p = verbs.add_parser("diff", help="compare the scenes of two outputs", description=__doc__.splitlines()[0])
    p.add_argument("output_a", metavar="OUTPUT_A")
    p.add_argument("output_b", metavar="OUTPUT_B")
    p.add_argument("--limit", type=int, default=0, help="stop after this many differing scenes (default: all)")
    add_json(p)


def _what(f: dict) -> str:
    if "elements_differ" in f:
        text = f"{f['elements_differ']}/{f['elements']} elements differ"
        if "max_abs_diff" in f:
            text += f", max |diff| {f['max_abs_diff']:.6g}, mean {f['mean_abs_diff']:.3g}"
        return text
    return f["what"]


def run(args) -> int:
    from kraken.inspect.check import diff_outputs

    r = diff_outputs(open_output(args.output_a), open_output(args.output_b), limit=args.limit)
    if args.json:
        emit_json(r)
        return 0 if r["same"] else 1
    print(f"A {r['a']}: {r['scenes_a']} scenes; B {r['b']}: {r['scenes_b']} scenes")
    for key, (va, vb) in r["manifest_differs"].items():
        print(f"  manifest {key}: {va!r} vs {vb!r}")
    print(
        f"  common {r['common']} ({r['identical']} identical, {len(r['differ'])} differ), "
        f"only in A {len(r['only_in_a'])}, only in B {len(r['only_in_b'])}"
    )
    for label, ids in (("only in A", r["only_in_a"]), ("only in B", r["only_in_b"])):
        if ids:
            print(f"  {label}: {' '.join(ids[:20])}{' ...' if len(ids) > 20 else ''}")
    for d in r["differ"]:
        print(f"  {d['scenario_id']} ({d['shard_a']} / {d['shard_b']}):")
        for f in d["fields"]:
            print(f"    {f['field']:<16} {_what(f)}")
    print("same scenes, same content" if r["same"] else "outputs differ")
    return 0 if r["same"] else 1
