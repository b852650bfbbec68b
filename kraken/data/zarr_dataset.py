"""ZarrScenes: a map-style dataset over Zarr shards, for validation, evaluation and inspection.

    ds = ZarrScenes("out/manifest.json", view="scene")      # or a list of .zarr paths
    batch = collate([ds[0], ds[ds.index_of("637f20cafde22ff8")]])
    loader = DataLoader(ds, batch_size=64, num_workers=2, collate_fn=collate)

Items are the same as ShardStream's for the same scenes (the stores hold the same values as
the tar members, bit for bit), so collate gives identical tensors; `Item.stream` is (-1, -1, i).
In agent mode, index i is the i-th (scene, tracks_to_predict agent) pair, scenes in store order
and agents in agent order. Stores are opened lazily in each process (DataLoader workers included).

Reading goes through kraken.format.zarr_store.ZarrShard, which checks each store (version,
meta, arrays) once, when it is opened, and then reads a sample as one chunk file of each array
that `contents` asks for: nothing is cached beyond the open stores' per-sample counts, so
random access costs the same over 4 stores or 4,000.
"""

from __future__ import annotations

import os

import numpy as np
import torch.utils.data

from kraken.data.shards import Shard, shards_from_manifest
from kraken.data.views import Item, check_contents, check_rasters, check_vectors, check_view, targets_of
from kraken.errors import FormatError
from kraken.format.manifest import MANIFEST
from kraken.format.zarr_store import ZarrShard
from kraken.paths import is_remote

__all__ = ["ZarrScenes"]


def _zarr_paths(stores) -> list[str]:
    if isinstance(stores, (str, os.PathLike)):
        stores = str(stores)
        is_url = is_remote(stores)
        if (
            stores.endswith(".json")
            or (is_url and not stores.rstrip("/").endswith(".zarr"))
            or (not is_url and os.path.isfile(os.path.join(stores, MANIFEST)))
        ):
            return [s.url for s in shards_from_manifest(stores, "zarr")]  # a manifest, or an OUTPUT folder
        return [stores]
    return [s.url if isinstance(s, Shard) else str(s) for s in stores]


class ZarrScenes(torch.utils.data.Dataset):
    """Random access by index or scenario id over one or more Zarr shards (local or s3://, gs://).

    Args:
      stores: a manifest.json (or its folder), one .zarr path, or a list of them.
      view: "scene" or "agent" (kraken.data.views).
      rasters: "sparse" or "dense", as for ShardStream.
      vectors: "full" or "points", as for ShardStream.
      contents: what of each sample to read and decode, as for ShardStream (None: all).

    Raises:
      FormatError: a store is missing, unreadable or of an unknown contract version (named).
      ValueError: a scenario id appears in two stores.
    """

    def __init__(
        self,
        stores,
        *,
        view: str = "scene",
        rasters: str = "sparse",
        contents: tuple[str, ...] | None = None,
        vectors: str = "full",
    ):
        self.paths = _zarr_paths(stores)
        if not self.paths:
            raise ValueError(f"stores should name at least one Zarr shard, got {stores!r}")
        self.view = check_view(view)
        self.rasters = check_rasters(rasters)
        self.vectors = check_vectors(vectors)
        self.contents = check_contents(contents)
        self._stores: dict[int, ZarrShard] = {}
        # index: (store, sample, target) per item, found from each store's meta and is_predict.
        self._items: list[tuple[int, int, int]] = []
        self._by_id: dict[str, list[int]] = {}
        store_of: dict[str, int] = {}
        for k, path in enumerate(self.paths):
            shard = ZarrShard(path)
            predict = self._predict_rows(shard)
            for i, sid in enumerate(shard.scenario_ids):
                if sid in store_of:
                    raise ValueError(f"scenario {sid} is in two stores: {self.paths[store_of[sid]]} and {path}")
                store_of[sid] = k
                start = len(self._items)
                for t in targets_of(predict[i], self.view):
                    self._items.append((k, i, t))
                self._by_id[sid] = list(range(start, len(self._items)))

    @staticmethod
    def _predict_rows(shard: ZarrShard) -> list[np.ndarray]:
        offsets, is_predict = shard.agent_offsets, shard.is_predict
        return [is_predict[offsets[i] : offsets[i + 1]] for i in range(len(offsets) - 1)]

    def __len__(self) -> int:
        return len(self._items)

    def _store(self, k: int) -> ZarrShard:
        if k not in self._stores:
            self._stores[k] = ZarrShard(self.paths[k])
        return self._stores[k]

    def __getstate__(self):
        # Open stores stay in their process; a worker opens its own.
        return {**self.__dict__, "_stores": {}}

    def __getitem__(self, index: int) -> Item:
        """Item `index`; raises IndexError out of range, FormatError for a sample that does not
        decode (named by store and index)."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        index %= len(self)
        k, i, target = self._items[index]
        sample = self._store(k).sample(
            i, sparse=self.rasters == "sparse", contents=self.contents, map_points=self.vectors == "points"
        )
        if target >= 0 and not (target < sample.num_agents and sample.is_predict[target]):
            raise FormatError(
                f"{self.paths[k]}[{i}]: the store's is_predict index says agent {target} is to be "
                "predicted, its agents.ktb does not"
            )
        return Item(sample, target, (-1, -1, index))

    def indices_of(self, scenario_id: str) -> list[int]:
        """The item indices of a scene: one in scene mode, one per predicted agent in agent mode.

        Raises:
          KeyError: no such scenario in these stores.
        """
        if scenario_id not in self._by_id:
            raise KeyError(f"no scenario {scenario_id!r} in {len(self.paths)} store(s) ({self.paths[0]}, ...)")
        return self._by_id[scenario_id]

    def index_of(self, scenario_id: str, target: int | None = None) -> int:
        """The item index of a scene (scene mode), or of one of its agents (agent mode: `target`,
        the agent index as in Item.target).

        Raises:
          KeyError: no such scenario, or no such target agent in agent mode.
        """
        indices = self.indices_of(scenario_id)
        if self.view == "scene":
            return indices[0]
        for j in indices:
            if self._items[j][2] == target:
                return j
        raise KeyError(
            f"scenario {scenario_id!r} has no tracks_to_predict agent at index {target!r}; "
            f"its targets are {[self._items[j][2] for j in indices]}"
        )

    @property
    def scenario_ids(self) -> list[str]:
        return list(self._by_id)
