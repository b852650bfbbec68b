"""The per-scene training sample of shard contract v5 (docs/FORMAT.md), as a typed dataclass."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from kraken.errors import FormatError
from kraken.format.vector_map import MapPoints
from kraken.geometry import to_frame, wrap_angle
from kraken.scene.types import RoadGraph, TrafficSignals

__all__ = [
    "CONTRACT_VERSION",
    "CONTENTS",
    "NUM_MAP_CHANNELS",
    "NUM_VELOCITY_CHANNELS",
    "CURRENT_FIELDS",
    "HISTORY_FIELDS",
    "FUTURE_FIELDS",
    "META_KEYS",
    "RasterGeometry",
    "AGENT_ARRAYS",
    "AgentArrays",
    "Sample",
    "SparseRaster",
    "future_in_agent_frame",
]

# v5: the vector map (map.ktb: every map feature and the history's signal states, scene
# frame) and meta.contents, which says whether a sample holds rasters, vectors or both.
CONTRACT_VERSION = 6
CONTENTS = ("rasters", "vectors")
NUM_MAP_CHANNELS = 11
NUM_VELOCITY_CHANNELS = 6
CURRENT_FIELDS = ("x", "y", "heading", "vx", "vy", "length", "width", "height")
HISTORY_FIELDS = ("x", "y", "heading", "vx", "vy")
FUTURE_FIELDS = ("x", "y", "heading")
GEOMETRY_KEYS = ("raster_size", "raster_resolution", "raster_rotate_to_sdc")
META_KEYS = (
    "contract_version",
    "scenario_id",
    "split",
    "source",
    "record",
    "config_hash",
    "origin",
    "raster_angle",
    "contents",
    *GEOMETRY_KEYS,
)

# name -> (dtype, shape with "A" for agents, "S" raster size, "H" history, "F" future steps)
AGENT_ARRAYS = {
    "track_index": (np.int32, ("A",)),
    "id": (np.int32, ("A",)),
    "type": (np.int8, ("A",)),
    "is_sdc": (np.bool_, ("A",)),
    "is_predict": (np.bool_, ("A",)),
    "is_interest": (np.bool_, ("A",)),
    "difficulty": (np.int8, ("A",)),
    "current": (np.float32, ("A", len(CURRENT_FIELDS))),
    "history": (np.float32, ("A", "H", len(HISTORY_FIELDS))),
    "history_valid": (np.bool_, ("A", "H")),
    "future": (np.float32, ("A", "F", len(FUTURE_FIELDS))),
    "future_valid": (np.bool_, ("A", "F")),
}
FUTURE_ARRAYS = ("future", "future_valid")
RASTER_ARRAYS = {
    "raster_map": (np.uint8, (NUM_MAP_CHANNELS, "S", "S")),
    "raster_velocity": (np.int16, (NUM_VELOCITY_CHANNELS, "S", "S")),
}

# (name, dtype, shape) of every array, as validate checks them
_ARRAY_SPECS = tuple(
    (name, np.dtype(dtype), shape) for name, (dtype, shape) in {**RASTER_ARRAYS, **AGENT_ARRAYS}.items()
)


@dataclasses.dataclass(frozen=True)
class RasterGeometry:
    """Which metres of the world a raster's pixels show: what a model trained on it depends on.

    Stored in every sample's meta (GEOMETRY_KEYS); kraken.raster.RasterConfig.geometry gives a
    featurizer config's. The per-scene centre and angle are meta.origin and meta.raster_angle.

    Attributes:
      size: S, the raster's height and width in pixels.
      resolution: metres per pixel.
      rotate_to_sdc: the raster frame is rotated so the SDC's heading points along +x
        (meta.raster_angle is then that heading); False: global axes (raster_angle 0).
    """

    size: int
    resolution: float
    rotate_to_sdc: bool

    @classmethod
    def from_meta(cls, meta: dict, where: str = "meta") -> RasterGeometry:
        """The geometry of a sample's meta.

        Raises:
          FormatError: a key missing or of the wrong type, naming `where` and the key.
        """
        missing = [k for k in GEOMETRY_KEYS if k not in meta]
        if missing:
            raise FormatError(f"{where}: meta lacks {', '.join(missing)}")
        size, resolution, rotate = (meta[k] for k in GEOMETRY_KEYS)
        if isinstance(size, bool) or not isinstance(size, int) or size <= 0:
            raise FormatError(f"{where}: raster_size should be an int > 0, got {size!r}")
        if (
            isinstance(resolution, bool)
            or not isinstance(resolution, (int, float))
            or not math.isfinite(resolution)
            or resolution <= 0
        ):
            raise FormatError(f"{where}: raster_resolution should be a finite number > 0 (m/px), got {resolution!r}")
        if not isinstance(rotate, bool):
            raise FormatError(f"{where}: raster_rotate_to_sdc should be true or false, got {rotate!r}")
        return cls(size, float(resolution), rotate)

    def to_meta(self) -> dict:
        """{raster_size, raster_resolution, raster_rotate_to_sdc}: plain JSON types."""
        return {
            "raster_size": int(self.size),
            "raster_resolution": float(self.resolution),
            "raster_rotate_to_sdc": bool(self.rotate_to_sdc),
        }

    @property
    def extent_m(self) -> float:
        """Side of the raster in metres."""
        return self.size * self.resolution

    def __str__(self) -> str:
        frame = "rotated to the SDC heading" if self.rotate_to_sdc else "global axes"
        return f"{self.size} px x {self.resolution:g} m/px ({self.extent_m:g} m, {frame})"


_BLOCK = 64  # words a block (flat_nonzero)


def flat_nonzero(flat: np.ndarray) -> np.ndarray:
    """np.flatnonzero of a 1-D array, in increasing order.

    int16 (velocity, ~0.1 % non-zero): four values at a time as 64-bit words, in blocks of 64
    words, and only the blocks with a non-zero word searched: over the 960,000 values of a
    velocity raster numpy 1.23's flatnonzero took 1.5 ms, the words alone 0.50 ms, the blocks
    0.19 ms. Others through a bool mask, which numpy's nonzero has a fast path for (uint8
    directly took 6.7 ms for a map, the mask 0.34 ms; words and blocks were slower there, at
    ~2 % non-zero).
    """
    if flat.dtype != np.int16 or flat.size % 4 or not flat.flags.c_contiguous:
        return np.flatnonzero(flat != 0)
    words = flat.view(np.uint64)
    whole = words.size - words.size % _BLOCK
    blocks = words[:whole].reshape(-1, _BLOCK)
    hit = np.flatnonzero(blocks.any(axis=1))
    found = np.flatnonzero(blocks[hit])  # flat indices into the (len(hit), _BLOCK) selection
    word = np.concatenate([hit[found // _BLOCK] * _BLOCK + found % _BLOCK, whole + np.flatnonzero(words[whole:])])
    candidates = (word[:, None] * 4 + np.arange(4)).reshape(-1)
    return candidates[flat[candidates] != 0]


@dataclasses.dataclass(frozen=True)
class SparseRaster:
    """A raster as its non-zero entries: what raster.ktb stores, and what a batch carries.

    Expanding it gives the dense arrays bit for bit (`dense`); `from_dense` is the inverse.
    Indices are flat C-order indices into the dense array, increasing; values are not zero.

    Attributes:
      size: S, the raster's side in pixels.
      map_index: int32 (n,) into raster_map (11, S, S).
      map_value: uint8 (n,).
      velocity_index: int32 (k,) into raster_velocity (6, S, S).
      velocity_value: int16 (k,) 0.01 m/s.
    """

    size: int
    map_index: np.ndarray
    map_value: np.ndarray
    velocity_index: np.ndarray
    velocity_value: np.ndarray

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, f).nbytes for f in ("map_index", "map_value", "velocity_index", "velocity_value"))

    @classmethod
    def from_dense(cls, raster_map: np.ndarray, raster_velocity: np.ndarray) -> SparseRaster:
        m, v = raster_map.reshape(-1), raster_velocity.reshape(-1)
        mi, vi = flat_nonzero(m), flat_nonzero(v)
        return cls(int(raster_map.shape[-1]), mi.astype(np.int32), m[mi], vi.astype(np.int32), v[vi])

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """(raster_map uint8 (11, S, S), raster_velocity int16 (6, S, S)), new arrays."""
        s = self.size
        out = []
        for index, value, dtype, channels in (
            (self.map_index, self.map_value, np.uint8, NUM_MAP_CHANNELS),
            (self.velocity_index, self.velocity_value, np.int16, NUM_VELOCITY_CHANNELS),
        ):
            flat = np.zeros(channels * s * s, dtype)  # calloc'd: only the touched pages are written
            flat[index] = value
            out.append(flat.reshape(channels, s, s))
        return out[0], out[1]

    def validate(self, where: str) -> None:
        """Checks dtypes, shapes and that every index lies inside the raster, in increasing order.

        Raises:
          FormatError: naming `where` and the field.
        """
        if not isinstance(self.size, int) or self.size <= 0:
            raise FormatError(f"{where}: raster size should be a positive int, got {self.size!r}")
        for name, dtype, channels in (
            ("map", np.uint8, NUM_MAP_CHANNELS),
            ("velocity", np.int16, NUM_VELOCITY_CHANNELS),
        ):
            index, value = getattr(self, f"{name}_index"), getattr(self, f"{name}_value")
            if (
                not isinstance(index, np.ndarray)
                or not isinstance(value, np.ndarray)
                or index.dtype != np.int32
                or value.dtype != dtype
                or index.ndim != 1
                or index.shape != value.shape
            ):
                raise FormatError(
                    f"{where}: {name}_index / {name}_value should be int32 / {np.dtype(dtype)} (n,), got "
                    f"{getattr(index, 'dtype', type(index).__name__)} {getattr(index, 'shape', '')} / "
                    f"{getattr(value, 'dtype', type(value).__name__)} {getattr(value, 'shape', '')}"
                )
            size = channels * self.size * self.size
            if len(index) and (index[0] < 0 or index[-1] >= size or bool((index[1:] <= index[:-1]).any())):
                raise FormatError(f"{where}: {name}_index should be increasing indices within [0, {size})")


@dataclasses.dataclass(frozen=True)
class AgentArrays:
    """The agent arrays of one scene, AGENT_ARRAYS in order: A agents valid at the current step,
    in track order (dtypes and shapes: AGENT_ARRAYS; meanings and frames: Sample).

    The one declaration of these fields: a Sample is one, and so is the featurizer's
    kraken.features.AgentFeatures.
    """

    track_index: np.ndarray
    id: np.ndarray
    type: np.ndarray
    is_sdc: np.ndarray
    is_predict: np.ndarray
    is_interest: np.ndarray
    difficulty: np.ndarray
    current: np.ndarray
    history: np.ndarray
    history_valid: np.ndarray
    future: np.ndarray | None
    future_valid: np.ndarray | None


@dataclasses.dataclass(frozen=True)
class Sample(AgentArrays):
    """One scene, ready for training: rasters, vector map, agents and masks (contract v5).

    Frames (see docs/FORMAT.md): the scene frame has global axes and its origin at
    meta["origin"] (the SDC at the current step); the agent frame has its origin at the agent's
    current position and +x along its current heading. A = agents valid at the current step.

    Attributes:
      scenario_id: the WOMD scenario id, also the WebDataset key.
      meta: contract_version, scenario_id, split, source (file), record (index), config_hash,
        origin ([x, y] float, metres, global frame), raster_angle (radians), and the raster
        geometry raster_size (int, S), raster_resolution (float, m/px), raster_rotate_to_sdc
        (bool) (see RasterGeometry and `geometry`).
      raster_map: uint8 (11, S, S) raster channels 0-10 (kraken.raster.channels).
      raster_velocity: int16 (6, S, S) channels 11-16, 0.01 m/s.
      track_index, id: int32 (A,) row in the scenario's tracks; track id.
      type: int8 (A,) ObjectType.
      is_sdc, is_predict, is_interest: bool (A,) masks: the SDC, tracks_to_predict,
        objects_of_interest.
      difficulty: int8 (A,) tracks_to_predict difficulty, 0 when not to predict.
      current: float32 (A, 8) CURRENT_FIELDS at the current step, scene frame.
      history: float32 (A, H, 5) HISTORY_FIELDS in the agent frame, oldest first, current last.
      history_valid: bool (A, H).
      future: float32 (A, F, 3) FUTURE_FIELDS in the scene frame, or None (testing split).
      future_valid: bool (A, F), or None.
      sparse_raster: the raster as its non-zero entries, when a reader was asked for that form
        (kraken.data's default); raster_map and raster_velocity are then None. `dense()` gives
        the same sample with dense rasters.
      roadgraph: the vector map: every map feature of the scene with its attributes
        (kraken.scene.RoadGraph), points in the scene frame, to 1 cm (kraken.format.vector_map).
      signals: the traffic-signal lane states of the H history steps, oldest first
        (kraken.scene.TrafficSignals, one row per step; stop points in the scene frame).
      map_points: the vector map as its points, point counts, kinds and types only
        (kraken.format.vector_map.MapPoints), when a reader was asked for that form
        (vectors="points", what a polyline view reads); roadgraph and signals are then None.
    The rasters are None when meta.contents lacks "rasters", roadgraph, signals and map_points
    when it lacks "vectors".
    """

    scenario_id: str
    meta: dict
    raster_map: np.ndarray | None
    raster_velocity: np.ndarray | None
    sparse_raster: SparseRaster | None = None
    roadgraph: RoadGraph | None = None
    signals: TrafficSignals | None = None
    map_points: MapPoints | None = None

    @property
    def contents(self) -> tuple[str, ...]:
        """What the sample holds: "rasters", "vectors" or both (meta.contents)."""
        return tuple(self.meta.get("contents", ()))

    @property
    def has_rasters(self) -> bool:
        return "rasters" in self.contents

    @property
    def has_vectors(self) -> bool:
        return "vectors" in self.contents

    @property
    def raster_size(self) -> int:
        if self.sparse_raster is None and self.raster_map is None:
            return self.geometry.size
        if self.sparse_raster is not None:
            return self.sparse_raster.size
        assert self.raster_map is not None
        return int(self.raster_map.shape[-1])

    @property
    def geometry(self) -> RasterGeometry:
        """The raster geometry of meta (validate checks it against the rasters' size)."""
        return RasterGeometry.from_meta(self.meta, f"sample {self.scenario_id}")

    def sparse(self) -> Sample:
        """This sample with its raster as a SparseRaster (itself when it is one already, or has no raster)."""
        if self.raster_map is None or self.raster_velocity is None:
            return self
        sparse = SparseRaster.from_dense(self.raster_map, self.raster_velocity)
        return dataclasses.replace(self, raster_map=None, raster_velocity=None, sparse_raster=sparse)

    def dense(self) -> Sample:
        """This sample with dense raster_map and raster_velocity (itself when they are already)."""
        if self.sparse_raster is None:
            return self
        raster_map, raster_velocity = self.sparse_raster.dense()
        return dataclasses.replace(self, raster_map=raster_map, raster_velocity=raster_velocity, sparse_raster=None)

    @property
    def num_agents(self) -> int:
        return len(self.id)

    @property
    def has_future(self) -> bool:
        return self.future is not None

    @property
    def future_local(self) -> np.ndarray | None:
        """float32 (A, F, 3) the future in each agent's frame (derived, not stored)."""
        if self.future is None or self.future_valid is None:
            return None
        return future_in_agent_frame(self.future, self.future_valid, self.current)

    def agent_arrays(self) -> dict[str, np.ndarray]:
        names = [n for n in AGENT_ARRAYS if self.has_future or n not in FUTURE_ARRAYS]
        return {name: getattr(self, name) for name in names}

    def validate(self, where: str | None = None, *, map_checked: bool = False) -> None:
        """Checks the contract: meta keys and version, every array's dtype and shape.

        map_checked: the roadgraph and signals were built by kraken.format.vector_map's
        map_from_stored, which checks their arrays as it builds them; they are not checked again.

        Raises:
          FormatError: naming the sample and the field.
        """
        where = where or f"sample {self.scenario_id}"
        # The version first: an older sample lacks newer keys, and the fix is to re-run.
        version = self.meta.get("contract_version")
        if version != CONTRACT_VERSION:
            raise FormatError(
                f"{where}: contract version {version!r} is not supported (this reader knows "
                f"version {CONTRACT_VERSION}); upgrade kraken or re-run the pipeline"
            )
        missing = [k for k in META_KEYS if k not in self.meta]
        if missing:
            raise FormatError(f"{where}: meta lacks {', '.join(missing)}")
        contents = self.meta["contents"]
        if not isinstance(contents, list) or not contents or contents != [c for c in CONTENTS if c in contents]:
            raise FormatError(
                f"{where}: meta.contents should list {' and/or '.join(CONTENTS)} in that order, got {contents!r}"
            )
        sparse = self.sparse_raster
        if not self.has_rasters:
            if sparse is not None or self.raster_map is not None or self.raster_velocity is not None:
                raise FormatError(f"{where}: holds a raster although meta.contents is {contents}")
        elif sparse is not None:
            if self.raster_map is not None or self.raster_velocity is not None:
                raise FormatError(f"{where}: has both sparse_raster and dense raster_map / raster_velocity")
            if not isinstance(sparse, SparseRaster):
                raise FormatError(f"{where}: sparse_raster should be a SparseRaster, got {type(sparse).__name__}")
            sparse.validate(where)
            size = sparse.size
        else:
            size = (
                self.raster_map.shape[-1]
                if isinstance(self.raster_map, np.ndarray) and self.raster_map.ndim == 3
                else -1
            )
        if not self.has_rasters:
            size = -1
        geometry = RasterGeometry.from_meta(self.meta, where)
        if size >= 0 and geometry.size != size:
            raise FormatError(f"{where}: meta.raster_size {geometry.size} should equal the rasters' size, got {size}")
        dims: dict[str | int, int] = {
            "S": size,
            "A": len(self.id),
            "H": self.history.shape[1] if self.history.ndim == 3 else -1,
            "F": self.future.shape[1] if self.future is not None and self.future.ndim == 3 else -1,
        }
        for name, dtype, shape in _ARRAY_SPECS:
            if (sparse is not None or not self.has_rasters) and name in RASTER_ARRAYS:
                continue
            value = getattr(self, name)
            if name in FUTURE_ARRAYS and self.future is None:
                if value is not None:
                    raise FormatError(f"{where}: {name} is set but future is not")
                continue
            want = tuple(dims.get(d, d) for d in shape)
            if not isinstance(value, np.ndarray) or value.dtype != dtype or value.shape != want:
                got = f"{value.dtype} {value.shape}" if isinstance(value, np.ndarray) else type(value).__name__
                raise FormatError(f"{where}: {name} should be {dtype} {want}, got {got}")
        self._validate_vectors(where, dims["H"], map_checked)

    def _validate_vectors(self, where: str, history_steps: int, map_checked: bool) -> None:
        if not self.has_vectors:
            if self.roadgraph is not None or self.signals is not None or self.map_points is not None:
                raise FormatError(f"{where}: holds a vector map although meta.contents is {self.meta['contents']}")
            return
        if self.map_points is not None:
            if self.roadgraph is not None or self.signals is not None:
                raise FormatError(f"{where}: holds map_points and a roadgraph: one form of the map or the other")
            if not isinstance(self.map_points, MapPoints):
                raise FormatError(f"{where}: map_points should be a MapPoints, got {type(self.map_points).__name__}")
            self.map_points.validate(where)
            return
        if not isinstance(self.roadgraph, RoadGraph) or not isinstance(self.signals, TrafficSignals):
            raise FormatError(
                f"{where}: roadgraph and signals should be a RoadGraph and TrafficSignals, got "
                f"{type(self.roadgraph).__name__} and {type(self.signals).__name__}"
            )
        if not map_checked:
            try:
                self.roadgraph.validate()
                self.signals.validate()
            except ValueError as err:
                raise FormatError(f"{where}: {err}") from None
        if self.signals.num_steps != history_steps:
            raise FormatError(
                f"{where}: signals should have one row per history step ({history_steps}), got {self.signals.num_steps}"
            )


def future_in_agent_frame(future: np.ndarray, valid: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Scene-frame futures (A, F, 3) -> each agent's frame, from its current pose (A, 8)."""
    h = current[:, 2].astype(np.float64)
    xy = np.asarray(to_frame(future[..., :2], current[:, None, :2], h[:, None]))
    heading = np.asarray(wrap_angle(future[..., 2] - h[:, None]))
    out = np.concatenate([xy, heading[..., None]], axis=-1).astype(np.float32)
    return np.where(valid[..., None], out, np.float32(0))
