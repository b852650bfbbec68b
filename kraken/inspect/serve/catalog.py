"""The scene table of a pipeline output: every scene's shard and counts, paged, sorted and filtered.

Scene ids and shards come from the shard summaries (the commit markers), so listing, paging and
sorting by id or shard never open a sample. The per-scene counts (agents by type, to predict,
of interest) need each shard's agent arrays: a background thread reads them shard by shard
(Zarr: four arrays per shard; tar: the agents member of each sample, never the raster), and
the table shows "…" for a scene whose shard is not counted yet.
"""

from __future__ import annotations

import dataclasses
import os
import threading

import numpy as np

from kraken.errors import FormatError
from kraken.format.tar import read_tar_file, split_member_name, tar_samples
from kraken.inspect.output import Output
from kraken.inspect.reports import TYPE_NAMES
from kraken.scene.codes import ObjectType

__all__ = ["Catalog", "SceneRow", "TableQuery", "COUNT_COLUMNS", "SORT_COLUMNS"]

# Per-scene counts the indexer fills in (column name -> what it counts).
COUNT_COLUMNS = ("agents", "vehicle", "pedestrian", "cyclist", "predict", "interest")
SORT_COLUMNS = ("scenario_id", "shard", "dead_letters", *COUNT_COLUMNS)


@dataclasses.dataclass
class SceneRow:
    """One scene of the table; `counts` is None until its shard is counted."""

    scenario_id: str
    shard: str
    position: int  # index in the shard
    dead_letters: int = 0
    counts: dict | None = None


@dataclasses.dataclass(frozen=True)
class TableQuery:
    """What the index page's form asks for (all optional; parsed from the query string)."""

    q: str = ""  # substring of the scenario id
    shard: str = ""
    min_agents: int = 0
    min_predict: int = 0
    interest: bool = False  # only scenes with objects of interest
    dead: bool = False  # only scenes with dead letters
    sort: str = "shard"
    desc: bool = False
    page: int = 0
    per_page: int = 50

    @classmethod
    def from_params(cls, params: dict[str, str]) -> TableQuery:
        """From the query string; bad values fall back to the defaults (a typo gives a page, not an error)."""

        def integer(name, default, lo=0, hi=10**9):
            try:
                return min(max(int(params.get(name, default)), lo), hi)
            except ValueError:
                return default

        sort = params.get("sort", "shard")
        return cls(
            q=params.get("q", "").strip()[:64],
            shard=params.get("shard", "").strip()[:64],
            min_agents=integer("min_agents", 0),
            min_predict=integer("min_predict", 0),
            interest=params.get("interest") in ("1", "on", "true"),
            dead=params.get("dead") in ("1", "on", "true"),
            sort=sort if sort in SORT_COLUMNS else "shard",
            desc=params.get("desc") in ("1", "on", "true"),
            page=integer("page", 0),
            per_page=integer("per_page", 50, 1, 500),
        )

    @property
    def needs_counts(self) -> bool:
        return bool(self.min_agents or self.min_predict or self.interest or self.sort in COUNT_COLUMNS)


def _counts(types: np.ndarray, predict: np.ndarray, interest: np.ndarray) -> dict:
    out = {"agents": int(len(types)), "predict": int(predict.sum()), "interest": int(interest.sum())}
    for code in (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST):
        out[TYPE_NAMES[code]] = int((types == code).sum())
    return out


class Catalog:
    """Every scene of an output, from the shard summaries, with counts filled in the background.

    Attributes:
      rows: SceneRow per scene, in shard order then shard position.
      by_id: scenario id -> SceneRow.
      shard_errors: shard name -> why its scenes could not be listed or counted.
    """

    def __init__(self, out: Output):
        self.out = out
        self.rows: list[SceneRow] = []
        self.by_id: dict[str, SceneRow] = {}
        self.shard_errors: dict[str, str] = {}
        self._counted: set[str] = set()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        dead_by_id: dict[str, int] = {}
        for entry in out.iter_dead_letters():
            sid = entry.get("scenario_id") if isinstance(entry, dict) else None
            if isinstance(sid, str):
                dead_by_id[sid] = dead_by_id.get(sid, 0) + 1
        self._shard_rows: dict[str, list[SceneRow]] = {}
        for shard in out.shards:
            name = shard.get("name", "?")
            keys = self._keys(shard)
            rows = [SceneRow(k, name, i, dead_by_id.get(k, 0)) for i, k in enumerate(keys)]
            self._shard_rows[name] = rows
            for row in rows:
                if row.scenario_id not in self.by_id:  # ids are unique in an output; keep the first if not
                    self.by_id[row.scenario_id] = row
                    self.rows.append(row)

    def _keys(self, shard: dict) -> list[str]:
        name = shard.get("name", "?")
        summary = self.out.summary(name)
        if summary is not None and isinstance(summary.get("keys"), list):
            return [str(k) for k in summary["keys"]]
        # No summary: the tar's member names, so the scenes can still be looked at.
        tar = self.out.tar_path(shard)
        why = f"{name}.summary.json is missing or not JSON"
        if tar and os.path.isfile(tar):
            try:
                keys = [key for key, _ in tar_samples(read_tar_file(tar))]
                self.shard_errors[name] = why + "; scenes listed from the tar"
                return keys
            except (FormatError, OSError) as err:
                why += f"; {os.path.basename(tar)} is not a readable tar ({err})"
        self.shard_errors[name] = why
        return []

    def start_counting(self) -> None:
        """Counts every shard's agents in a background thread (daemon: it never holds up exit)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self.count_all, name="kraken-serve-catalog", daemon=True)
            self._thread.start()

    def count_all(self) -> None:
        for shard in self.out.shards:
            self.count_shard(shard)

    def count_shard(self, shard: dict) -> None:
        name = shard.get("name", "?")
        rows = self._shard_rows.get(name, [])
        if name in self._counted:
            return
        try:
            counts = self._shard_counts(shard, [r.scenario_id for r in rows])
        except Exception as err:  # a damaged shard must not stop the others being counted
            with self._lock:
                self.shard_errors.setdefault(name, f"agents not readable: {err}")
                self._counted.add(name)
            return
        with self._lock:
            for row in rows:
                row.counts = counts.get(row.scenario_id)
            self._counted.add(name)

    def _shard_counts(self, shard: dict, keys: list[str]) -> dict[str, dict]:
        zarr_path = self.out.zarr_path(shard)
        if zarr_path and os.path.isdir(zarr_path):
            from kraken.format.zarr_store import ZarrShard

            store = ZarrShard(zarr_path)
            offsets = store.agent_offsets
            arrays = [store.agent_array(n) for n in ("type", "is_predict", "is_interest")]
            return {
                sid: _counts(*(a[offsets[i] : offsets[i + 1]] for a in arrays))
                for i, sid in enumerate(store.scenario_ids)
            }
        from kraken.format.bundle import decode_bundle

        tar = self.out.tar_path(shard)
        if tar is None:
            raise ValueError(f"shard {shard.get('name')} has neither a .tar nor a .zarr file in the manifest")
        out = {}
        for member, data in read_tar_file(tar):
            key, suffix = split_member_name(member)
            if suffix == "agents.ktb":
                stored = decode_bundle(data, where=f"{os.path.basename(tar)}:{member}")
                out[key] = _counts(stored["type"], stored["is_predict"], stored["is_interest"])
        return out

    @property
    def counted_shards(self) -> int:
        return len(self._counted)

    @property
    def counting_done(self) -> bool:
        return self.counted_shards >= len(self.out.shards)

    def table(self, query: TableQuery) -> dict:
        """One page of rows for `query`: {"rows", "total", "matched", "page", "pages", "partial"}."""
        rows = self.rows
        if query.shard:
            rows = self._shard_rows.get(query.shard, [])
        if query.q:
            needle = query.q.lower()
            rows = [r for r in rows if needle in r.scenario_id.lower()]
        if query.dead:
            rows = [r for r in rows if r.dead_letters]
        partial = query.needs_counts and not self.counting_done
        if query.min_agents or query.min_predict or query.interest:
            rows = [
                r
                for r in rows
                if r.counts is not None
                and r.counts["agents"] >= query.min_agents
                and r.counts["predict"] >= query.min_predict
                and (not query.interest or r.counts["interest"])
            ]
        if query.sort == "scenario_id":
            rows = sorted(rows, key=lambda r: r.scenario_id, reverse=query.desc)
        elif query.sort == "dead_letters":
            rows = sorted(rows, key=lambda r: r.dead_letters, reverse=query.desc)
        elif query.sort in COUNT_COLUMNS:
            known = [r for r in rows if r.counts is not None]
            known.sort(key=lambda r: r.counts[query.sort], reverse=query.desc)
            rows = known + [r for r in rows if r.counts is None]  # not counted yet: last
        elif query.desc:
            rows = rows[::-1]
        pages = max(1, -(-len(rows) // query.per_page))
        page = min(query.page, pages - 1)
        chunk = rows[page * query.per_page : (page + 1) * query.per_page]
        for shard_name in dict.fromkeys(r.shard for r in chunk if r.counts is None):
            # The page's own rows are counted now (one shard at a time) rather than shown blank.
            shard = next((s for s in self.out.shards if s.get("name") == shard_name), None)
            if shard is not None:
                self.count_shard(shard)
        return {
            "rows": chunk,
            "total": len(self.rows),
            "matched": len(rows),
            "page": page,
            "pages": pages,
            "partial": partial,
        }
