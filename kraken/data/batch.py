"""The typed training batch and the collate function that pads agents to the batch maximum.

    loader = DataLoader(dataset, batch_size=64, collate_fn=collate, pin_memory=True)
    for batch in loader:
        batch = batch.to("cuda", non_blocking=True)
        raster_map, raster_velocity = batch.rasters()    # dense uint8 / int16, on the GPU

Field names follow docs/FORMAT.md. Rasters travel sparse (kraken.data.raster.RasterBatch, ~5
bytes a non-zero pixel, ~0.2 MB a scene instead of 3.7 MB) when the samples are
(Sample.sparse_raster, what ShardStream and ZarrScenes give by default), through
pin_memory() and .to(device); `rasters()` expands them on the batch's device into exactly the
dense tensors a batch of dense samples holds in raster_map / raster_velocity (uint8, int16:
the stored dtypes; converting to float is the model's first step, on the device). Agent
arrays keep their contract dtypes too. Agents are padded at the end of the A axis to the
largest scene of the batch: padded slots are 0 / False, with id and track_index -1, and
`agent_mask` False. Sample i's agent j is batch slot [i, j], so `target` and every per-agent
index of a sample stay valid in the batch.

Vector maps travel as their points (kraken.data.polylines.MapPointBatch, 12 bytes a point)
when collate is asked for segments (`collate(items, segments=SegmentConfig())`, through
functools.partial as collate_fn): `polylines()` cuts them into segments and picks and moves
each agent's nearest ones on the batch's device. Samples read without their rasters (a dataset's
`contents=("vectors",)`) give a batch whose raster fields are None.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch

from kraken.data.polylines import (
    AgentPolylines,
    MapPointBatch,
    SegmentBatch,
    SegmentConfig,
    collate_map_points,
    polylines_for_agents,
)
from kraken.data.raster import RasterBatch, collate_rasters, shared_empty
from kraken.data.views import Item
from kraken.errors import UserError
from kraken.format import RasterGeometry
from kraken.format.sample import AGENT_ARRAYS, FUTURE_ARRAYS

__all__ = ["Batch", "collate"]

# name -> (numpy dtype, pad value): the samples' agent arrays (kraken.format.sample.AGENT_ARRAYS)
# and the derived future_local; trailing shapes come from the samples.
_PAD = {"track_index": -1, "id": -1}  # every other field pads with 0 / False
_AGENT_FIELDS = {
    name: (dtype, _PAD.get(name, 0)) for name, (dtype, _) in AGENT_ARRAYS.items() if name not in FUTURE_ARRAYS
}
_FUTURE_FIELDS = {**{name: (AGENT_ARRAYS[name][0], 0) for name in FUTURE_ARRAYS}, "future_local": (np.float32, 0)}


@dataclasses.dataclass
class Batch:
    """B examples, agents padded to A = the largest agent count among them.

    Attributes:
      raster_map: uint8 (B, 11, S, S) raster channels 0-10; None when the rasters are sparse.
      raster_velocity: int16 (B, 6, S, S) channels 11-16, 0.01 m/s; None when sparse.
      agent_mask: bool (B, A) True for real agents, False for padding.
      type: int8 (B, A) ObjectType (0 for padding).
      current: float32 (B, A, 8) x, y, heading, vx, vy, length, width, height; scene frame.
      history: float32 (B, A, H, 5) x, y, heading, vx, vy; agent frame, oldest first.
      history_valid: bool (B, A, H).
      future: float32 (B, A, F, 3) x, y, heading; scene frame; None for the testing split.
      future_local: float32 (B, A, F, 3) the same in each agent's frame; None for testing.
      future_valid: bool (B, A, F); None for testing.
      is_sdc, is_predict, is_interest: bool (B, A).
      difficulty: int8 (B, A) 1 or 2 for agents to predict, 0 otherwise.
      track_index: int32 (B, A) row in the scenario's tracks, -1 for padding.
      id: int32 (B, A) WOMD track id, -1 for padding.
      origin: float64 (B, 2) the scene frame's origin in the global frame, metres.
      raster_angle: float64 (B,) the raster frame's rotation, radians.
      target: int64 (B,) the agent index of agent mode, -1 in scene mode.
      stream: int64 (B, 3) (rank, worker, index) of each item in its stream (see Item.stream);
        kraken.data.position.PositionTracker reads it to know what was consumed.
      scenario_id: list[str] of B scenario ids.
      geometry: the raster geometry every sample of the batch shares (size, metres per pixel,
        rotation; from the samples' meta): a model reads its resolution from here and refuses
        a geometry it was not trained on.
      errors: {(rank, worker): (shards skipped, samples skipped, messages)} as the workers of
        this batch's items last reported them (cumulative; empty without errors).
      raster: the rasters as their non-zero entries (RasterBatch) when the samples were
        sparse, else None; `rasters()` and `dense()` expand them. raster, raster_map and
        raster_velocity are all None when the samples hold no rasters.
      map_points: the scenes' vector maps as points (MapPointBatch) when collated with
        segments, else None; `segments()` cuts them, `polylines()` picks each agent's nearest
        segments.
    """

    raster_map: torch.Tensor | None
    raster_velocity: torch.Tensor | None
    agent_mask: torch.Tensor
    type: torch.Tensor
    current: torch.Tensor
    history: torch.Tensor
    history_valid: torch.Tensor
    future: torch.Tensor | None
    future_local: torch.Tensor | None
    future_valid: torch.Tensor | None
    is_sdc: torch.Tensor
    is_predict: torch.Tensor
    is_interest: torch.Tensor
    difficulty: torch.Tensor
    track_index: torch.Tensor
    id: torch.Tensor
    origin: torch.Tensor
    raster_angle: torch.Tensor
    target: torch.Tensor
    stream: torch.Tensor
    scenario_id: list[str]
    geometry: RasterGeometry
    errors: dict = dataclasses.field(default_factory=dict)
    raster: RasterBatch | None = None
    map_points: MapPointBatch | None = None

    def __len__(self) -> int:
        return len(self.scenario_id)

    @property
    def num_agents(self) -> int:
        return self.agent_mask.shape[1]

    def tensors(self) -> dict[str, torch.Tensor]:
        """The tensor fields by name (None fields left out)."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), torch.Tensor)
        }

    @property
    def raster_size(self) -> int:
        """S, the rasters' side in pixels (the geometry's when the batch holds no rasters)."""
        if self.raster is not None:
            return self.raster.size
        return int(self.raster_map.shape[-1]) if self.raster_map is not None else self.geometry.size

    @property
    def nbytes(self) -> int:
        """Bytes of all its tensors, sparse rasters and map points included (what a worker hands the
        trainer)."""
        own = sum(t.numel() * t.element_size() for t in self.tensors().values())
        return (
            own
            + (self.raster.nbytes if self.raster is not None else 0)
            + (self.map_points.nbytes if self.map_points is not None else 0)
        )

    def rasters(self, *, reuse: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(raster_map uint8 (B, 11, S, S), raster_velocity int16 (B, 6, S, S)) on the batch's
        device: the dense fields, or the sparse raster expanded there (RasterBatch.expand;
        `reuse` as there: for callers that drop the result before the next batch).

        Raises:
          UserError: the batch holds no rasters.
        """
        if self.raster is None and self.raster_map is None:
            raise UserError('the batch holds no rasters: read the samples with contents that include "rasters"')
        if self.raster is None:
            return self.raster_map, self.raster_velocity
        return self.raster.expand(reuse=reuse)

    def dense(self) -> Batch:
        """This batch with dense raster_map and raster_velocity (itself when they are already)."""
        if self.raster is None:
            return self
        raster_map, raster_velocity = self.raster.expand()
        return dataclasses.replace(self, raster_map=raster_map, raster_velocity=raster_velocity, raster=None)

    def segments(self) -> SegmentBatch:
        """The scenes' maps cut into segments on the batch's device (kraken.data.polylines.cut_segments)."""
        if self.map_points is None:
            raise UserError(
                "the batch has no segments: collate with segments=SegmentConfig() (functools.partial) "
                "samples that hold a vector map"
            )
        return self.map_points.segments()

    def polylines(
        self, k: int = 768, agents="predict", center_offset: tuple[float, float] = (30.0, 0.0)
    ) -> AgentPolylines:
        """The k map segments nearest each chosen agent, in its frame, on the batch's device
        (kraken.data.polylines.polylines_for_agents, which documents the arguments)."""
        return polylines_for_agents(self, k, agents, center_offset)

    def _map(self, fn, part_fn) -> Batch:
        changes = {name: fn(value) for name, value in self.tensors().items()}
        for name in ("raster", "map_points"):
            if getattr(self, name) is not None:
                changes[name] = part_fn(getattr(self, name))
        return dataclasses.replace(self, **changes)

    def pin_memory(self) -> Batch:
        """A copy in page-locked memory; DataLoader(pin_memory=True) calls this."""
        return self._map(lambda t: t.pin_memory(), lambda r: r.pin_memory())

    def to(self, device, non_blocking: bool = False) -> Batch:
        """A copy with every tensor on `device` (dtypes unchanged; a sparse raster stays sparse,
        map points stay points)."""
        return self._map(
            lambda t: t.to(device, non_blocking=non_blocking), lambda r: r.to(device, non_blocking=non_blocking)
        )


def _tensor(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(array)


_TORCH_DTYPES = {np.dtype(np.uint8): torch.uint8, np.dtype(np.int16): torch.int16}


def _stack(arrays: list[np.ndarray]) -> torch.Tensor:
    """np.stack into a new tensor; in a DataLoader worker, one in shared memory (236 MB of
    dense raster for 64 scenes at S=400 would be copied there otherwise)."""
    out = shared_empty((len(arrays), *arrays[0].shape), _TORCH_DTYPES[arrays[0].dtype])
    np.stack(arrays, out=out.numpy())
    return out


def _raster_form(sample) -> str:
    if sample.sparse_raster is not None:
        return "sparse"
    return "dense" if sample.raster_map is not None else "no"


def collate(items: Sequence[Item], *, segments: SegmentConfig | None = None) -> Batch:
    """Stacks items into a Batch, padding agents to the largest scene (see the module docstring).

    Sparse samples (Sample.sparse_raster) give a batch with a sparse `raster`, dense ones one
    with raster_map and raster_velocity, samples read without rasters one with neither.

    Args:
      items: the examples (kraken.data.views.Item).
      segments: carry each sample's vector map (Batch.map_points) to be cut into segments
        this way on the batch's device (Batch.segments(), Batch.polylines()); None: no map.
        As a DataLoader's collate_fn: functools.partial(collate, segments=...).

    Raises:
      ValueError: no items, or items that disagree on raster geometry, size or form (sparse, dense
        or none), history or future length, or on having a future (testing-split samples mixed
        with others); segments asked of items without a vector map.
    """
    if not items:
        raise ValueError("collate needs at least one item, got 0")
    samples = [it.sample for it in items]
    first = samples[0]
    form = _raster_form(first)
    for s in samples[1:]:
        if _raster_form(s) != form:
            raise ValueError(
                f"items should all have sparse, all dense or all no rasters: {s.scenario_id} has "
                f"{_raster_form(s)} rasters, {first.scenario_id} {form}"
            )
        if s.geometry != first.geometry:
            raise UserError(
                f"items should share one raster geometry: {s.scenario_id} has {s.geometry}, "
                f"{first.scenario_id} {first.geometry}"
            )
        if (
            s.raster_size != first.raster_size
            or s.history.shape[1:] != first.history.shape[1:]
            or s.has_future != first.has_future
            or (s.has_future and s.future.shape[1:] != first.future.shape[1:])
        ):
            raise UserError(
                f"items should agree on raster size, history and future: {s.scenario_id} has raster "
                f"{s.raster_size}, history {s.history.shape[1:]}, future "
                f"{None if s.future is None else s.future.shape[1:]}; {first.scenario_id} has "
                f"{first.raster_size}, {first.history.shape[1:]}, "
                f"{None if first.future is None else first.future.shape[1:]}"
            )
    b = len(samples)
    a = max(s.num_agents for s in samples)
    counts = [s.num_agents for s in samples]
    # np.stack writes straight into one new (writable) array that torch then shares.
    if form == "sparse":
        out = {
            "raster_map": None,
            "raster_velocity": None,
            "raster": collate_rasters([s.sparse_raster for s in samples]),
        }
    elif form == "dense":
        out = {
            "raster_map": _stack([s.raster_map for s in samples]),
            "raster_velocity": _stack([s.raster_velocity for s in samples]),
        }
    else:
        out = {"raster_map": None, "raster_velocity": None}
    if segments is not None:
        out["map_points"] = _collate_map_points(samples, segments)
    mask = np.zeros((b, a), np.bool_)
    for i, n in enumerate(counts):
        mask[i, :n] = True
    out["agent_mask"] = _tensor(mask)
    fields = dict(_AGENT_FIELDS)
    if first.has_future:
        fields.update(_FUTURE_FIELDS)
    for name, (dtype, pad) in fields.items():
        values = [s.future_local if name == "future_local" else getattr(s, name) for s in samples]
        array = np.full((b, a, *values[0].shape[1:]), pad, dtype)
        for i, v in enumerate(values):
            array[i, : len(v)] = v
        out[name] = _tensor(array)
    for name in _FUTURE_FIELDS:
        out.setdefault(name, None)
    out["origin"] = _tensor(np.array([s.meta["origin"] for s in samples], np.float64).reshape(b, 2))
    out["raster_angle"] = _tensor(np.array([s.meta["raster_angle"] for s in samples], np.float64))
    out["target"] = _tensor(np.array([it.target for it in items], np.int64))
    out["stream"] = _tensor(np.array([it.stream for it in items], np.int64).reshape(b, 3))
    errors = {}
    for it in items:
        report = getattr(it, "errors", None)
        if report is not None:
            errors[(it.stream[0], it.stream[1])] = report
    return Batch(scenario_id=[s.scenario_id for s in samples], geometry=first.geometry, errors=errors, **out)


def _collate_map_points(samples, config: SegmentConfig) -> MapPointBatch:
    for s in samples:
        if s.roadgraph is None and s.map_points is None:
            raise ValueError(
                f"items should hold a vector map to be cut into segments: {s.scenario_id} has "
                f"contents {list(s.contents)}"
            )
    # Agent mode gives a scene's items one after another, sharing one Sample: its map goes once.
    return collate_map_points([s.map_points if s.map_points is not None else s.roadgraph for s in samples], config)
