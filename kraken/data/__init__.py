"""Training-side datasets over the shards (docs/FORMAT.md): streaming, map-style, batches.

    from torch.utils.data import DataLoader
    from kraken.data import ShardStream, PositionTracker, collate

    ds = ShardStream("out/manifest.json", view="agent", seed=0)     # rank/world from torch.distributed
    loader = DataLoader(ds, batch_size=64, num_workers=2, collate_fn=collate, pin_memory=True)
    for epoch in range(10):
        ds.set_epoch(epoch)
        tracker = PositionTracker(loader)
        for batch in loader:
            tracker.update(batch)

For vector models, the map as MTR's polylines per agent (docs/VECTORS.md):
`ShardStream(..., contents=("vectors",))`, `collate_fn=functools.partial(collate,
segments=SegmentConfig())`, then `batch.polylines(k=768)` on the device.

Imports torch and webdataset (train environment only); kraken.format stays framework-free.
"""

from kraken.data.batch import Batch, collate
from kraken.data.errors import ErrorCounts, reraise, skip
from kraken.data.polylines import AgentPolylines, MapPointBatch, PolylineType, SegmentBatch, SegmentConfig, Segments
from kraken.data.position import PositionTracker, StreamPosition, gather_position
from kraken.data.raster import RasterBatch
from kraken.data.shards import Shard, expand_shards, read_tar_shard, shards_from_manifest
from kraken.data.stream import ShardStream
from kraken.data.views import VIEWS, Item, items_from_sample
from kraken.data.zarr_dataset import ZarrScenes
from kraken.errors import ShardError

__all__ = [
    "AgentPolylines",
    "Batch",
    "ErrorCounts",
    "Item",
    "MapPointBatch",
    "PolylineType",
    "PositionTracker",
    "RasterBatch",
    "SegmentBatch",
    "SegmentConfig",
    "Segments",
    "Shard",
    "ShardError",
    "ShardStream",
    "StreamPosition",
    "VIEWS",
    "ZarrScenes",
    "collate",
    "expand_shards",
    "gather_position",
    "items_from_sample",
    "read_tar_shard",
    "reraise",
    "shards_from_manifest",
    "skip",
]
