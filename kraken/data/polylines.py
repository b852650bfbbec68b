"""Map polylines for vector models, cut and picked the way MTR (Motion Transformer) feeds its map
encoder: every scene's map as segments of up to N points, and per agent the K nearest segments
in the agent's frame.

    loader = DataLoader(ShardStream(shards, contents=("vectors",), vectors="points"), batch_size=32, num_workers=2,
                        collate_fn=functools.partial(collate, segments=SegmentConfig()))
    for batch in loader:
        batch = batch.to("cuda", non_blocking=True)
        lines = batch.polylines(k=768, agents="predict")   # AgentPolylines, cut and picked on the GPU
        x, mask = lines.features(), lines.valid             # (M, K, N, 9), (M, K, N)

Segments (per map, torch, on the batch's device: `cut_segments`; `segments_from_roadgraph` is
the same cut in numpy, one scene at a time). The DataLoader workers only stack each map's
points as stored (1 cm increments) with each feature's point count and type (`MapPointBatch`):
the cut, the directions and the per-point types are work the device does in microseconds and a
worker in a millisecond. MTR's rule (generate_batch_polylines_from_map in its
waymo_dataset.py, with POINT_SAMPLED_INTERVAL 1, VECTOR_BREAK_DIST_THRESH 1.0,
NUM_POINTS_EACH_POLYLINE 20): the points of all map features, in map order, make one sequence;
it breaks wherever two consecutive points are more than 1 m apart in x, y, and every unbroken
run is cut into pieces of 20 points from its start (the last piece shorter). Feature ends
closer than 1 m to the next feature's start do not break: 9 of the 1,165 segments of the real
test record run from one feature into the next; each point keeps its own feature and type. A
point's direction is MTR's get_polyline_dir: the unit vector from the previous point of its
feature to it (0 at a feature's first point, and for a stop sign).

Selection (per agent, torch, on the batch's device: `polylines_for_agents`), as MTR's
create_map_data_for_center_objects (NUM_OF_SRC_POLYLINES 768, CENTER_OFFSET_OF_MAP (30, 0)):
the K segments whose centres (mean x, y of their points) lie nearest the point 30 m ahead of
the agent, nearest first, then moved into the agent's frame (origin at its current x, y, +x
along its heading). Two differences from MTR, both deliberate: a scene with no more than K
segments gives them nearest first too (MTR keeps map order there, the same set), padded to K
with `mask` False; z stays the scene frame's (the map's elevation: a Sample carries no agent z,
where MTR subtracts the agent's).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence

import numpy as np
import torch

from kraken.data.raster import shared_empty
from kraken.errors import UserError
from kraken.format.vector_map import POINT_SCALE, MapPoints
from kraken.scene import MapFeatureKind, RoadGraph

__all__ = [
    "PolylineType",
    "SegmentConfig",
    "Segments",
    "MapPointBatch",
    "SegmentBatch",
    "AgentPolylines",
    "polyline_types",
    "point_directions",
    "segments_from_roadgraph",
    "collate_map_points",
    "cut_segments",
    "polylines_for_agents",
]


class PolylineType(enum.IntEnum):
    """MTR's polyline type of a map point: `polyline_type` of its waymo_types.py
    (https://github.com/sshaoshuai/MTR/blob/master/mtr/datasets/waymo/waymo_types.py), which
    numbers lanes, road lines, road edges and the other kinds in one range. DRIVEWAY is ours:
    that table predates driveways (MTR's preprocessing stops at one)."""

    UNDEFINED = -1  # a lane of LaneType UNDEFINED, a road line or road edge of type UNKNOWN
    FREEWAY = 1
    SURFACE_STREET = 2
    BIKE_LANE = 3
    BROKEN_SINGLE_WHITE = 6
    SOLID_SINGLE_WHITE = 7
    SOLID_DOUBLE_WHITE = 8
    BROKEN_SINGLE_YELLOW = 9
    BROKEN_DOUBLE_YELLOW = 10
    SOLID_SINGLE_YELLOW = 11
    SOLID_DOUBLE_YELLOW = 12
    PASSING_DOUBLE_YELLOW = 13
    ROAD_EDGE_BOUNDARY = 15
    ROAD_EDGE_MEDIAN = 16
    STOP_SIGN = 17
    CROSSWALK = 18
    SPEED_BUMP = 19
    DRIVEWAY = 20


# (MapFeatureKind, its LaneType / RoadLineType / RoadEdgeType code) -> PolylineType; the kinds
# without a type have code 0. Codes missing here read as UNDEFINED.
_POLYLINE_TYPES = {
    **{(MapFeatureKind.LANE, code): code for code in (1, 2, 3)},
    **{(MapFeatureKind.ROAD_LINE, code): code + 5 for code in range(1, 9)},
    (MapFeatureKind.ROAD_EDGE, 1): PolylineType.ROAD_EDGE_BOUNDARY,
    (MapFeatureKind.ROAD_EDGE, 2): PolylineType.ROAD_EDGE_MEDIAN,
    (MapFeatureKind.STOP_SIGN, 0): PolylineType.STOP_SIGN,
    (MapFeatureKind.CROSSWALK, 0): PolylineType.CROSSWALK,
    (MapFeatureKind.SPEED_BUMP, 0): PolylineType.SPEED_BUMP,
    (MapFeatureKind.DRIVEWAY, 0): PolylineType.DRIVEWAY,
}


def _type_table() -> np.ndarray:
    """_POLYLINE_TYPES as an int8 array indexed [kind, type] (both codes are below 16)."""
    table = np.full((16, 16), PolylineType.UNDEFINED, np.int8)
    for (kind, code), value in _POLYLINE_TYPES.items():
        table[kind, code] = value
    return table


_TYPE_TABLE = _type_table()


@dataclasses.dataclass(frozen=True)
class SegmentConfig:
    """How a scene's map is cut into segments (MTR's defaults; see the module docstring).

    Attributes:
      points: N, the most points of a segment (NUM_POINTS_EACH_POLYLINE).
      break_distance: metres; a polyline breaks between consecutive points farther apart in
        x, y than this (VECTOR_BREAK_DIST_THRESH).
      point_interval: keep every n-th point of the whole sequence (POINT_SAMPLED_INTERVAL).
    """

    points: int = 20
    break_distance: float = 1.0
    point_interval: int = 1

    def __post_init__(self):
        if isinstance(self.points, bool) or not isinstance(self.points, int) or self.points < 1:
            raise ValueError(f"points should be an int >= 1, got {self.points!r}")
        if not self.break_distance > 0:
            raise ValueError(f"break_distance should be > 0 metres, got {self.break_distance!r}")
        if isinstance(self.point_interval, bool) or not isinstance(self.point_interval, int) or self.point_interval < 1:
            raise ValueError(f"point_interval should be an int >= 1, got {self.point_interval!r}")


@dataclasses.dataclass(frozen=True)
class Segments:
    """One scene's map as segments: P points in map order, cut into S consecutive segments.

    Segment s is points offsets[s]:offsets[s + 1] (1 to SegmentConfig.points of them).

    Attributes:
      points: float32 (P, 3) x, y, z, scene frame.
      direction: float32 (P, 3) unit vector from the previous point of the same feature (0 at
        a feature's first point).
      type: int8 (P,) PolylineType.
      feature: int32 (P,) the point's map feature: its row in the roadgraph.
      offsets: int64 (S + 1,) from 0 to P.
      follows: bool (S,) segment s continues segment s - 1 along one unbroken polyline.
    """

    points: np.ndarray
    direction: np.ndarray
    type: np.ndarray
    feature: np.ndarray
    offsets: np.ndarray
    follows: np.ndarray

    @property
    def num_segments(self) -> int:
        return len(self.offsets) - 1

    def validate(self) -> None:
        p, s = len(self.points), len(self.follows)
        for name, dtype, shape in (
            ("points", np.float32, (p, 3)),
            ("direction", np.float32, (p, 3)),
            ("type", np.int8, (p,)),
            ("feature", np.int32, (p,)),
            ("offsets", np.int64, (s + 1,)),
            ("follows", np.bool_, (s,)),
        ):
            value = getattr(self, name)
            if value.dtype != dtype or value.shape != shape:
                raise ValueError(
                    f"segments.{name} should be {np.dtype(dtype)} {shape}, got {value.dtype} {value.shape}"
                )
        if self.offsets[0] != 0 or self.offsets[-1] != p or (s and (np.diff(self.offsets) < 1).any()):
            raise ValueError(f"segments.offsets should increase from 0 to {p}")


def polyline_types(roadgraph: RoadGraph) -> np.ndarray:
    """int8 (num_features,) the PolylineType of each map feature."""
    return polyline_types_of(roadgraph.kind, roadgraph.type)


def polyline_types_of(kind: np.ndarray, type_code: np.ndarray) -> np.ndarray:
    """int8 (M,) the PolylineType of M features of these MapFeatureKinds and type codes."""
    kind, code = kind.astype(np.int64), type_code.astype(np.int64)
    known = (kind >= 0) & (kind < 16) & (code >= 0) & (code < 16)
    return np.where(known, _TYPE_TABLE[kind.clip(0, 15), code.clip(0, 15)], np.int8(PolylineType.UNDEFINED))


def point_directions(roadgraph: RoadGraph) -> np.ndarray:
    """float64 (num_points, 3) MTR's get_polyline_dir of each feature, back to back: the step
    from the feature's previous point, divided by its length (by 1e-6 when shorter: a repeated
    point gets 0)."""
    return _directions(np.ascontiguousarray(roadgraph.points.values.T), roadgraph).T


def _directions(xyz: np.ndarray, roadgraph: RoadGraph) -> np.ndarray:
    # On (3, P) coordinates: numpy's loops over the short rows of a (P, 3) array cost 5-10x
    # more. The arithmetic is MTR's to the bit: the same differences, its norm's sums in order.
    step = np.empty_like(xyz)
    step[:, :1] = 0
    np.subtract(xyz[:, 1:], xyz[:, :-1], out=step[:, 1:])
    step[:, roadgraph.points.offsets[:-1][roadgraph.points.lengths > 0]] = 0  # each feature's first point
    step /= np.clip(np.sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2]), 1e-6, 1e9)
    return step


def segments_from_roadgraph(roadgraph: RoadGraph, config: SegmentConfig = SegmentConfig()) -> Segments:
    """The scene's map cut into segments by MTR's rule (module docstring)."""
    every = config.point_interval
    counts = roadgraph.points.lengths
    xyz = np.ascontiguousarray(roadgraph.points.values.T)
    points = roadgraph.points.values[::every].astype(np.float32)
    direction = _directions(xyz, roadgraph).T[::every].astype(np.float32)
    type_ = np.repeat(polyline_types(roadgraph), counts)[::every]
    feature = np.repeat(np.arange(roadgraph.num_features, dtype=np.int32), counts)[::every]
    # In float32 as MTR measures it (its all_polylines are float32) and with its norm's sums, so
    # that a gap of exactly the threshold, possible with 1 cm points, breaks as it does there.
    xy = xyz[:2, ::every].astype(np.float32)
    dx, dy = np.diff(xy[0]), np.diff(xy[1])
    gap = np.sqrt(dx * dx + dy * dy) > config.break_distance
    run_start = np.concatenate([[0], np.flatnonzero(gap) + 1]) if len(points) else np.zeros(0, np.int64)
    run_length = np.diff(np.append(run_start, len(points)))
    pieces = -(-run_length // config.points)  # per run, ceil(length / N)
    first_piece = np.cumsum(pieces) - pieces
    piece_in_run = np.arange(pieces.sum()) - np.repeat(first_piece, pieces)
    starts = np.repeat(run_start, pieces) + piece_in_run * config.points
    segments = Segments(
        points=points,
        direction=direction,
        type=type_,
        feature=feature,
        offsets=np.append(starts, len(points)).astype(np.int64),
        follows=piece_in_run > 0,
    )
    segments.validate()
    return segments


def _map_tensors(value, fn, keep_on_cpu: tuple[str, ...]):
    """A copy of the dataclass `value` with fn applied to each tensor field not in keep_on_cpu."""
    return dataclasses.replace(
        value,
        **{
            f.name: fn(getattr(value, f.name))
            for f in dataclasses.fields(value)
            if isinstance(getattr(value, f.name), torch.Tensor) and f.name not in keep_on_cpu
        },
    )


def _tensor_bytes(value) -> int:
    return sum(t.numel() * t.element_size() for t in vars(value).values() if isinstance(t, torch.Tensor))


@dataclasses.dataclass
class MapPointBatch:
    """The vector maps of a batch's scenes as the workers hand them over: every map point as
    stored (1 cm increments, 6 bytes a point), and each feature's point count and type;
    `segments()` sums and cuts them on the device they are on (what collate puts in
    Batch.map_points).

    Rows of one scene (the agent view) share one map: D distinct maps for B rows.

    Attributes:
      point_step_cm: int16 or int32 (3, P) x, y, z increments of every point in POINT_UNITs
        (1 cm) from the previous point of its feature, 0 at a feature's first point, maps back
        to back, each map's features in map order (kraken.format.vector_map).
      point_jump_cm: int64 (3, F0) at the first point of each feature that has points: the
        increment from the previous such feature's last point of its map (from the scene
        frame's origin for a map's first).
      feature_points: int64 (F,) points of each feature, maps back to back.
      feature_type: int8 (F,) PolylineType of each feature.
      map_features: int64 (D + 1,) map d owns features map_features[d]:map_features[d + 1]
        (stays on the CPU).
      map_of_row: int64 (B,) the map of each batch row.
      config: how segments() cuts them.
    """

    point_step_cm: torch.Tensor
    point_jump_cm: torch.Tensor
    feature_points: torch.Tensor
    feature_type: torch.Tensor
    map_features: torch.Tensor
    map_of_row: torch.Tensor
    config: SegmentConfig

    def __len__(self) -> int:
        """D, the distinct maps."""
        return len(self.map_features) - 1

    @property
    def device(self) -> torch.device:
        return self.point_step_cm.device

    @property
    def nbytes(self) -> int:
        return _tensor_bytes(self)

    def pin_memory(self) -> MapPointBatch:
        return _map_tensors(self, lambda t: t.pin_memory(), ())

    def to(self, device, non_blocking: bool = False) -> MapPointBatch:
        """A copy on `device` (map_features stays on the CPU)."""
        return _map_tensors(self, lambda t: t.to(device, non_blocking=non_blocking), ("map_features",))

    def segments(self) -> SegmentBatch:
        return cut_segments(self)


def collate_map_points(maps_of_rows: Sequence[RoadGraph | MapPoints], config: SegmentConfig) -> MapPointBatch:
    """The maps of a batch's rows (each a RoadGraph, or a sample's MapPoints) as a
    MapPointBatch (in shared memory inside a DataLoader worker); rows holding the same map
    object share one copy."""
    distinct: dict[int, int] = {}
    map_of_row = [distinct.setdefault(id(m), len(distinct)) for m in maps_of_rows]
    maps = [
        m if isinstance(m, MapPoints) else MapPoints.from_roadgraph(m)
        for m in {id(m): m for m in maps_of_rows}.values()
    ]
    wide = any(m.point_step_cm.dtype == np.int32 for m in maps)
    step = shared_empty((3, sum(m.point_step_cm.shape[1] for m in maps)), torch.int32 if wide else torch.int16)
    jump = shared_empty((3, sum(m.point_jump_cm.shape[1] for m in maps)), torch.int64)
    if step.shape[1]:
        np.concatenate([m.point_step_cm for m in maps], axis=1, out=step.numpy())
        np.concatenate([m.point_jump_cm for m in maps], axis=1, out=jump.numpy(), casting="unsafe")
    map_features = np.zeros(len(maps) + 1, np.int64)
    np.cumsum([len(m.kind) for m in maps], out=map_features[1:])
    return MapPointBatch(
        point_step_cm=step,
        point_jump_cm=jump,
        feature_points=_concat([m.point_count for m in maps], torch.int64),
        feature_type=_concat([polyline_types_of(m.kind, m.type) for m in maps], torch.int8),
        map_features=torch.from_numpy(map_features),
        map_of_row=torch.tensor(map_of_row, dtype=torch.int64),
        config=config,
    )


def _concat(arrays: list[np.ndarray], dtype: torch.dtype) -> torch.Tensor:
    out = shared_empty((sum(len(a) for a in arrays),), dtype)
    if len(out):
        np.concatenate(arrays, out=out.numpy(), casting="unsafe")
    return out


@dataclasses.dataclass
class SegmentBatch:
    """The segments of a batch's D distinct maps, back to back (MapPointBatch.segments()).

    Attributes:
      points: float32 (P, 3) x, y, z of every point kept (SegmentConfig.point_interval), in the
        scene frame of its scene.
      direction: float32 (P, 3) as Segments.direction.
      type: int8 (P,) PolylineType.
      feature: int32 (P,) the point's row in its scene's roadgraph.
      start: int64 (T,) each segment's first point (into P); its points follow it.
      length: int64 (T,) each segment's points, 1 to points_per_segment.
      map: int64 (T,) the map (into D) of each segment.
      previous, next: int64 (T,) the segment before / after it along the same unbroken
        polyline (into T), -1 where it begins / ends one.
      offsets: int64 (D + 1,) map d owns segments offsets[d]:offsets[d + 1].
      map_of_row: int64 (B,) the map of each batch row.
      points_per_segment: N.
    """

    points: torch.Tensor
    direction: torch.Tensor
    type: torch.Tensor
    feature: torch.Tensor
    start: torch.Tensor
    length: torch.Tensor
    map: torch.Tensor
    previous: torch.Tensor
    next: torch.Tensor
    offsets: torch.Tensor
    map_of_row: torch.Tensor
    points_per_segment: int

    def __len__(self) -> int:
        return len(self.offsets) - 1

    @property
    def device(self) -> torch.device:
        return self.points.device

    @property
    def nbytes(self) -> int:
        return _tensor_bytes(self)


def cut_segments(maps: MapPointBatch) -> SegmentBatch:
    """The maps cut into segments on their device, by MTR's rule: per map, exactly what
    segments_from_roadgraph gives (the same float64 directions and float32 break test)."""
    config, device = maps.config, maps.device
    counts = maps.feature_points
    num_points = maps.point_step_cm.shape[1]
    feature_map = torch.repeat_interleave(
        torch.arange(len(maps), device=device), torch.diff(maps.map_features).to(device), output_size=len(counts)
    )
    point_feature = torch.repeat_interleave(torch.arange(len(counts), device=device), counts, output_size=num_points)
    point_map = feature_map[point_feature]
    map_first_feature = maps.map_features[:-1].to(device)
    map_first_point = torch.zeros(len(maps) + 1, dtype=torch.int64, device=device)
    if len(counts):
        map_first_point.index_add_(0, feature_map + 1, counts)
    map_first_point = torch.cumsum(map_first_point, 0)[:-1]

    # The points: one running sum of the increments with the jumps put in, less, for each map,
    # what the maps before it summed to (each map's first jump is from the origin).
    first_of_feature = torch.cumsum(counts, 0) - counts
    cm = maps.point_step_cm.to(torch.int64)
    cm[:, first_of_feature[counts > 0]] = maps.point_jump_cm
    torch.cumsum(cm, 1, out=cm)
    before = torch.zeros(3, len(maps), dtype=torch.int64, device=device)
    later = map_first_point > 0
    before[:, later] = cm[:, map_first_point[later] - 1]
    cm -= before[:, point_map]
    xyz = cm.to(torch.float64) / POINT_SCALE  # (3, P): the decoded sample's values, bit for bit
    step = torch.zeros_like(xyz)
    step[:, 1:] = xyz[:, 1:] - xyz[:, :-1]
    step[:, first_of_feature[counts > 0]] = 0
    norm = torch.sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2])
    direction = (step / norm.clamp(1e-6, 1e9)).T
    xyz = xyz.T

    local = torch.arange(num_points, device=device) - map_first_point[point_map]
    keep = (local % config.point_interval == 0).nonzero().reshape(-1) if config.point_interval > 1 else None

    def kept(values: torch.Tensor) -> torch.Tensor:
        return values if keep is None else values.index_select(0, keep)

    points, point_map = kept(xyz).to(torch.float32).contiguous(), kept(point_map)
    point_feature = kept(point_feature)
    # The break test in float32 with MTR's norm's sums, as segments_from_roadgraph does.
    dx, dy = points[1:, 0] - points[:-1, 0], points[1:, 1] - points[:-1, 1]
    run_start = torch.ones(len(points), dtype=torch.bool, device=device)
    run_start[1:] = (torch.sqrt(dx * dx + dy * dy) > config.break_distance) | (point_map[1:] != point_map[:-1])
    index = torch.arange(len(points), device=device)
    in_run = index - torch.cummax(torch.where(run_start, index, 0), 0).values if len(points) else index
    start = torch.nonzero(in_run % config.points == 0).reshape(-1)
    length = torch.diff(start, append=start.new_tensor([len(points)]))
    follows = ~run_start[start]
    segment_map = point_map[start]
    offsets = torch.zeros(len(maps) + 1, dtype=torch.int64, device=device)
    torch.cumsum(torch.bincount(segment_map, minlength=len(maps)), 0, out=offsets[1:])
    ids = torch.arange(len(start), device=device)
    previous = torch.where(follows, ids - 1, -1)
    nxt = torch.full_like(ids, -1)
    nxt[:-1] = torch.where(follows[1:], ids[1:], -1)
    return SegmentBatch(
        points=points,
        direction=kept(direction).to(torch.float32).contiguous(),
        type=maps.feature_type[point_feature],
        feature=(point_feature - map_first_feature[point_map]).to(torch.int32),
        start=start,
        length=length,
        map=segment_map,
        previous=previous,
        next=nxt,
        offsets=offsets,
        map_of_row=maps.map_of_row,
        points_per_segment=config.points,
    )


@dataclasses.dataclass
class AgentPolylines:
    """The K segments nearest each of M agents, in that agent's frame, nearest first.

    Points past a segment's length, and every point of a padding slot (`mask` False, when the
    scene has fewer than K segments), are 0 (feature and segment -1) with `valid` False.

    Attributes:
      agent: int64 (M, 2) (batch row, agent slot) of each agent: batch.current[agent[:, 0],
        agent[:, 1]] is its pose.
      points: float32 (M, K, N, 3) x, y in the agent's frame; z in the scene frame (as stored).
      direction: float32 (M, K, N, 3) the points' directions, x, y rotated into the agent's frame.
      type: int8 (M, K, N) PolylineType of each point.
      feature: int32 (M, K, N) each point's row in its scene's roadgraph, -1 where not valid.
      valid: bool (M, K, N) a real point.
      mask: bool (M, K) a real segment.
      center: float32 (M, K, 3) mean of the segment's valid points (agent frame as `points`).
      segment: int64 (M, K) the segment in the batch's SegmentBatch, -1 for padding.
      previous, next: int64 (M, K) the slot (into K) of the segment before / after this one
        along the same polyline, -1 when there is none or it is not among this agent's K.
    """

    agent: torch.Tensor
    points: torch.Tensor
    direction: torch.Tensor
    type: torch.Tensor
    feature: torch.Tensor
    valid: torch.Tensor
    mask: torch.Tensor
    center: torch.Tensor
    segment: torch.Tensor
    previous: torch.Tensor
    next: torch.Tensor

    def features(self) -> torch.Tensor:
        """float32 (M, K, N, 9) MTR's map_polylines: x, y, z, direction x, y, z, type, and the
        previous point's x, y (a segment's first point its own), 0 where not valid."""
        previous_xy = torch.roll(self.points[..., :2], shifts=1, dims=-2)
        previous_xy[..., 0, :] = self.points[..., 0, :2]
        out = torch.cat([self.points, self.direction, self.type.unsqueeze(-1).float(), previous_xy], dim=-1)
        return out * self.valid.unsqueeze(-1)


def _agent_rows(batch, agents) -> torch.Tensor:
    if isinstance(agents, torch.Tensor):
        if agents.dtype != torch.bool or agents.shape != batch.agent_mask.shape:
            raise ValueError(
                f"agents should be a bool tensor {tuple(batch.agent_mask.shape)} like agent_mask, got "
                f"{agents.dtype} {tuple(agents.shape)}"
            )
        chosen = agents & batch.agent_mask
    elif agents == "predict":
        chosen = batch.is_predict & batch.agent_mask
    elif agents == "all":
        chosen = batch.agent_mask
    elif agents == "target":
        rows = torch.nonzero(batch.target >= 0).reshape(-1)
        return torch.stack([rows, batch.target[rows]], dim=1)
    else:
        raise ValueError(f"agents should be 'predict', 'all', 'target' or a bool (B, A) tensor, got {agents!r}")
    return torch.nonzero(chosen)


def _take(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values[index] for an index of any shape (index_select: on the CPU several times faster
    than advanced indexing with a multi-dimensional index)."""
    return values.index_select(0, index.reshape(-1)).view(*index.shape, *values.shape[1:])


def polylines_for_agents(
    batch, k: int = 768, agents="predict", center_offset: tuple[float, float] = (30.0, 0.0)
) -> AgentPolylines:
    """The k segments nearest each chosen agent, in its frame, on the batch's device.

    Args:
      batch: a kraken.data.Batch collated with segments (collate(items, segments=SegmentConfig()));
        this module does not import it (batch.py imports this one).
      k: segments per agent (MTR's NUM_OF_SRC_POLYLINES).
      agents: "predict" (tracks_to_predict), "all" (every real agent), "target" (each row's
        agent-mode target), or a bool (B, A) tensor; M agents in batch order.
      center_offset: (forward, left) metres in the agent's frame: the point whose nearest
        segments are taken (MTR's CENTER_OFFSET_OF_MAP).

    Raises:
      UserError: the batch has no segments, or its scenes no map points.
      ValueError: bad `k` or `agents`.
    """
    if batch.map_points is None:
        raise UserError(
            "the batch has no segments: collate with segments=SegmentConfig() (functools.partial) "
            "samples that hold a vector map"
        )
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"k should be an int >= 1, got {k!r}")
    segments = batch.map_points.segments()
    if len(segments.start) == 0:
        raise UserError(f"the batch's {len(batch)} scenes have no map points to pick segments from")
    device, n = segments.device, segments.points_per_segment
    rows = _agent_rows(batch, agents).to(device)
    row = rows[:, 0]
    agent_map = segments.map_of_row.to(device)[row]
    pose = batch.current[row, rows[:, 1]]
    cos, sin = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
    ahead_x = pose[:, 0] + center_offset[0] * cos - center_offset[1] * sin
    ahead_y = pose[:, 1] + center_offset[0] * sin + center_offset[1] * cos

    # Each segment's centre, and the segments of each agent's map as a padded (M, most) grid.
    total = len(segments.start)
    point_segment = torch.repeat_interleave(
        torch.arange(total, device=device), segments.length, output_size=len(segments.points)
    )
    segment_center = torch.zeros(total, 2, device=device).index_add_(0, point_segment, segments.points[:, :2])
    segment_center = segment_center / segments.length.unsqueeze(1)
    most = int(torch.diff(segments.offsets).max()) if len(segments) else 0
    first = segments.offsets[:-1]
    grid = torch.full((len(segments), most), -1, dtype=torch.int64, device=device)
    ids = torch.arange(total, device=device)
    grid[segments.map, ids - first[segments.map]] = ids
    candidate = grid[agent_map]
    gap = segment_center[candidate.clamp(min=0)] - torch.stack([ahead_x, ahead_y], dim=1).unsqueeze(1)
    distance = torch.where(candidate >= 0, torch.linalg.vector_norm(gap, dim=-1), torch.inf)
    # A stable sort: equal distances keep map order, whatever the device.
    order = torch.sort(distance, dim=1, stable=True).indices[:, :k]
    chosen = candidate.gather(1, order)
    if chosen.shape[1] < k:
        chosen = torch.cat([chosen, chosen.new_full((len(chosen), k - chosen.shape[1]), -1)], dim=1)
    mask = chosen >= 0
    segment = chosen.clamp(min=0)

    step = torch.arange(n, device=device)
    valid = mask.unsqueeze(-1) & (step < _take(segments.length, segment).unsqueeze(-1))
    point = torch.where(valid, _take(segments.start, segment).unsqueeze(-1) + step, 0)
    c, s = cos[:, None, None], sin[:, None, None]
    invalid = ~valid.unsqueeze(-1)

    def to_agent_frame(values: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
        """In place: x, y to R(-heading) (xy - origin), z as is; 0 where not valid."""
        x, y = values[..., 0] - origin[:, None, None, 0], values[..., 1] - origin[:, None, None, 1]
        values[..., 0] = c * x + s * y
        values[..., 1] = c * y - s * x
        return values.masked_fill_(invalid, 0)

    points = to_agent_frame(_take(segments.points, point), pose[:, :2])
    direction = to_agent_frame(_take(segments.direction, point), torch.zeros_like(pose[:, :2]))
    center = points.sum(dim=-2) / valid.sum(dim=-1, keepdim=True).clamp(min=1)

    # Neighbours: the slot of each scene-local segment among an agent's K (-1 when not there);
    # column `most` takes the padding slots' writes.
    local = torch.where(mask, chosen - first[agent_map].unsqueeze(1), most)
    slot_of = torch.full((len(chosen), most + 1), -1, dtype=torch.int64, device=device)
    slot_of.scatter_(1, local, torch.arange(k, device=device).expand_as(local).contiguous())
    slot_of[:, most] = -1

    def slot_among_k(link: torch.Tensor) -> torch.Tensor:
        there = mask & (link >= 0)
        return torch.where(there, slot_of.gather(1, torch.where(there, link - first[agent_map].unsqueeze(1), most)), -1)

    return AgentPolylines(
        agent=rows,
        points=points,
        direction=direction,
        type=torch.where(valid, _take(segments.type, point), 0),
        feature=torch.where(valid, _take(segments.feature, point), -1),
        valid=valid,
        mask=mask,
        center=center,
        segment=chosen,
        previous=slot_among_k(_take(segments.previous, segment)),
        next=slot_among_k(_take(segments.next, segment)),
    )
