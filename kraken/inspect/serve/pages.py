"""The app's HTML pages, built on the server from plain dicts (every value escaped)."""

from __future__ import annotations

import html
import json
import urllib.parse
from collections.abc import Iterable

from kraken.inspect.reports import fmt_bytes
from kraken.inspect.serve.catalog import COUNT_COLUMNS, SORT_COLUMNS

__all__ = ["page", "index_page", "scene_page", "dead_letters_page", "stats_page", "error_page", "fmt_bytes"]

esc = html.escape


def page(title: str, body: str, *, scripts: tuple[str, ...] = ()) -> str:
    tags = "".join(f'<script src="/static/{esc(s)}" defer></script>' for s in scripts)
    return (
        f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{esc(title)}</title>'
        f'<link rel="stylesheet" href="/static/app.css">{tags}</head><body>'
        f'<nav><a href="/">index</a> <a href="/dead-letters">dead letters</a> <a href="/stats">stats</a></nav>'
        f"{body}</body></html>"
    )


def error_page(status: int, message: str) -> str:
    return page(f"{status}", f'<h1>{status}</h1><p class="error" id="error">{esc(message)}</p>')


def _dl(pairs) -> str:
    return "<dl>" + "".join(f"<dt>{esc(str(k))}</dt><dd>{v}</dd>" for k, v in pairs) + "</dl>"


def _query_link(params: dict, **changes) -> str:
    merged = {k: v for k, v in {**params, **changes}.items() if v not in ("", None, False, 0, "0")}
    return "/?" + urllib.parse.urlencode(merged)


def index_page(ls: dict, table: dict, query, params: dict, catalog) -> str:
    m = ls
    run = _dl(
        [
            ("output", esc(str(m["output"]))),
            ("split", esc(str(m.get("split")))),
            ("scenes", f"{m.get('scenes')} in {m.get('num_shards')} shards ({m.get('scenes_per_shard')} per shard)"),
            ("contract", f"v{esc(str(m.get('contract_version')))}, manifest v{esc(str(m.get('manifest_version')))}"),
            ("code", esc(json.dumps(m.get("code_version")))),
            (
                "config",
                f"{esc(str(m.get('config_hash')))} <code>{esc(json.dumps(m.get('config'), sort_keys=True))}</code>",
            ),
            ("formats", esc(", ".join(m.get("formats") or []))),
            ("inputs", f"{m.get('inputs')} files, {fmt_bytes(m.get('input_bytes'))}, {m.get('records_in')} records"),
            (
                "errors",
                f"{m.get('errors')} {esc(json.dumps(m.get('errors_by_kind') or {}, sort_keys=True))}"
                f' (<a href="/dead-letters">dead letters</a>)',
            ),
            (
                "bytes",
                esc(
                    ", ".join(
                        f"{k} {fmt_bytes(v)} ({fmt_bytes(m.get('bytes_per_scene', {}).get(k))}/scene)"
                        for k, v in (m.get("bytes_by_format") or {}).items()
                    )
                ),
            ),
        ]
    )
    extra = {k: v for k, v in m.get("manifest_extra", {}).items()}
    if extra:
        run += "<p>totals and other manifest keys: " + esc(json.dumps(extra, sort_keys=True)[:2000]) + "</p>"
    shard_rows = []
    for s in m["shards"]:
        problem = catalog.shard_errors.get(s["name"])
        status = s["status"] if not problem else (s["status"] + "; " if s["status"] != "ok" else "") + problem
        cls = "ok" if status == "ok" else "bad"
        shard_rows.append(
            f'<tr class="{cls}" data-shard="{esc(s["name"])}"><td><a href="{esc(_query_link({}, shard=s["name"]))}">'
            f"{esc(s['name'])}</a></td><td>{s['scenes']}</td><td>{s['errors']}</td>"
            f"<td>{fmt_bytes(s['bytes'].get('wds'))}</td><td>{fmt_bytes(s['bytes'].get('zarr'))}</td>"
            f'<td class="status">{esc(status)}</td></tr>'
        )
    shards = (
        '<table id="shards"><thead><tr><th>shard</th><th>scenes</th><th>errors</th><th>wds</th><th>zarr</th>'
        f"<th>status</th></tr></thead><tbody>{''.join(shard_rows)}</tbody></table>"
    )
    if m.get("extra_on_disk"):
        shards += "<p>on disk but not in the manifest: " + esc(", ".join(m["extra_on_disk"])) + "</p>"

    def header(col):
        desc = query.sort == col and not query.desc
        arrow = (" ▼" if query.desc else " ▲") if query.sort == col else ""
        return f'<th><a href="{esc(_query_link(params, sort=col, desc="1" if desc else "", page=""))}">{col}{arrow}</a></th>'

    cols = ("scenario_id", "shard", "split", *COUNT_COLUMNS, "dead_letters")
    head = "".join(header(c) if c in SORT_COLUMNS else f"<th>{c}</th>" for c in cols)
    body = []
    for r in table["rows"]:
        counts = r.counts or {}
        cells = "".join(f'<td class="n">{counts.get(c, "…")}</td>' for c in COUNT_COLUMNS)
        body.append(
            f'<tr data-id="{esc(r.scenario_id)}"><td><a href="/scene/{urllib.parse.quote(r.scenario_id)}">'
            f"{esc(r.scenario_id)}</a></td><td>{esc(r.shard)}</td><td>{esc(str(m.get('split')))}</td>{cells}"
            f'<td class="n">{r.dead_letters}</td></tr>'
        )
    form = (
        '<form id="filter" method="get" action="/">'
        f'<label>id contains <input name="q" value="{esc(query.q)}" size="18"></label> '
        f'<label>shard <input name="shard" value="{esc(query.shard)}" size="16"></label> '
        f'<label>agents ≥ <input name="min_agents" type="number" min="0" value="{query.min_agents or ""}" size="4"></label> '
        f'<label>to predict ≥ <input name="min_predict" type="number" min="0" value="{query.min_predict or ""}" size="4"></label> '
        f'<label><input name="interest" type="checkbox" value="1"{" checked" if query.interest else ""}> objects of interest</label> '
        f'<label><input name="dead" type="checkbox" value="1"{" checked" if query.dead else ""}> with dead letters</label> '
        f'<input type="hidden" name="sort" value="{esc(query.sort)}">'
        f'<input type="hidden" name="desc" value="{"1" if query.desc else ""}">'
        '<button type="submit" id="apply">filter</button></form>'
    )
    counted = f"{catalog.counted_shards} of {len(catalog.out.shards)} shards counted"
    note = (
        (
            f'<p class="note" id="partial">Counts are still being read ({counted}): filtering and sorting by them '
            "cover the counted scenes only; reload for more.</p>"
        )
        if table["partial"]
        else ""
    )
    pager = []
    if table["page"] > 0:
        pager.append(f'<a id="prev" href="{esc(_query_link(params, page=table["page"] - 1))}">← previous</a>')
    pager.append(f"page {table['page'] + 1} of {table['pages']}")
    if table["page"] + 1 < table["pages"]:
        pager.append(f'<a id="next" href="{esc(_query_link(params, page=table["page"] + 1))}">next →</a>')
    scenes = (
        f'{form}{note}<p id="matched">{table["matched"]} of {table["total"]} scenes match; '
        f'{" · ".join(pager)}</p><table id="scenes"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table>"
    )
    return page(
        f"kraken: {m['output']}",
        f"<h1>{esc(str(m['output']))}</h1><h2>run</h2>{run}<h2>shards</h2>{shards}<h2>scenes</h2>{scenes}",
    )


def scene_page(scenario_id: str, shard: str, labels: list[str]) -> str:
    """The shell of the scene page; static/scene.js fetches /api/scene/ID and draws it."""
    return page(
        f"kraken: {scenario_id}",
        f'<h1>{esc(scenario_id)} <small>in <a href="/?shard={urllib.parse.quote(shard)}">{esc(shard)}</a></small></h1>'
        f'<div id="app" data-scene="{esc(scenario_id)}" data-predictions="{esc(json.dumps(labels))}">'
        "loading…</div>",
        scripts=("scene.js",),
    )


def dead_letters_page(entries: Iterable[dict], manifest_kinds: dict, limit: int = 500) -> str:
    """The dead letters grouped by kind, the first `limit` of each shown. `entries` is read once,
    a line at a time: an output with 100k bad records holds no more than `limit` a kind."""
    counts: dict[str, int] = {}
    shown: dict[str, list[dict]] = {}
    for e in entries:
        if not isinstance(e, dict):
            e = {"_bad_line": json.dumps(e)}
        kind = "unreadable line" if "_bad_line" in e else str(e.get("kind") or "?")
        counts[kind] = counts.get(kind, 0) + 1
        if counts[kind] <= limit:
            shown.setdefault(kind, []).append(e)
    known = ("source", "record", "scenario_id", "stage", "field", "message")
    parts = [
        f"<p>{sum(counts.values())} entries in {len(counts)} kinds; the manifest counts "
        f"{esc(json.dumps(manifest_kinds or {}, sort_keys=True))}</p>"
    ]
    if not counts:
        parts.append('<p id="none">no dead letters</p>')
    for kind in sorted(counts):
        rows = []
        for e in shown[kind]:
            if "_bad_line" in e:
                rows.append(f'<tr><td colspan="7"><code>{esc(e["_bad_line"][:500])}</code></td></tr>')
                continue
            other = {k: v for k, v in e.items() if k not in known and k != "kind"}
            cells = "".join(f"<td>{esc('' if e.get(k) is None else str(e.get(k)))}</td>" for k in known)
            rows.append(f"<tr>{cells}<td>{esc(json.dumps(other, sort_keys=True)) if other else ''}</td></tr>")
        more = f"<p>… and {counts[kind] - limit} more</p>" if counts[kind] > limit else ""
        parts.append(
            f'<section class="kind" data-kind="{esc(kind)}"><h2>{esc(kind)} ({counts[kind]})</h2>'
            "<table><thead><tr><th>source</th><th>record</th><th>scenario</th><th>stage</th><th>field</th>"
            f"<th>message</th><th>other</th></tr></thead><tbody>{''.join(rows)}</tbody></table>{more}</section>"
        )
    return page("kraken: dead letters", "<h1>dead letters</h1>" + "".join(parts))


def _histogram(hid: str, title: str, counts: dict, unit: str = "") -> str:
    if not counts:
        return f'<section class="hist" id="{esc(hid)}"><h3>{esc(title)}</h3><p>none</p></section>'
    top = max(abs(v) for v in counts.values()) or 1
    rows = "".join(
        f'<tr><th>{esc(str(k))}</th><td><div class="bar" style="width:{(max(0.5, 100 * abs(v) / top) if v else 0):.1f}%"></div></td>'
        f'<td class="n">{v:g}{unit}</td></tr>'
        for k, v in counts.items()
    )
    return f'<section class="hist" id="{esc(hid)}"><h3>{esc(title)}</h3><table>{rows}</table></section>'


def stats_page(stats: dict, per_scene: dict, counted: str) -> str:
    parts = [
        _histogram("agents-by-type", "agents by type", stats.get("agents_by_type") or {}),
        _histogram("predict-by-type", "tracks to predict by type", stats.get("tracks_to_predict_by_type") or {}),
    ]
    for name, hist in per_scene.items():
        what = {"agents": "agents", "predict": "tracks to predict", "interest": "objects of interest"}.get(name, name)
        parts.append(_histogram(f"per-scene-{name}", f"scenes by number of {what} ({counted})", hist))
    channels = {
        k: round(v.get("mean", 0), 5) for k, v in (stats.get("raster_channels") or {}).items() if isinstance(v, dict)
    }
    parts.append(_histogram("raster-means", "raster channel means (code units)", channels))
    parts.append(
        _histogram("member-bytes", "bytes per scene by member", stats.get("member_bytes_per_scene") or {}, " B")
    )
    parts.append(_histogram("errors-by-kind", "dead letters by kind", stats.get("errors_by_kind") or {}))
    return page(
        "kraken: stats", f"<h1>stats</h1><p>{stats.get('scenes', '?')} scenes (stats.json)</p>" + "".join(parts)
    )
