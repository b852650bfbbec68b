"""The per-scene training sample of shard contract v2 (docs/FORMAT.md), as a typed dataclass."""

from __future__ import annotations

import dataclasses

import numpy as np

from kraken.errors import FormatError

__all__ = [
    "CONTRACT_VERSION",
    "NUM_MAP_CHANNELS",
    "NUM_VELOCITY_CHANNELS",
    "CURRENT_FIELDS",
    "HISTORY_FIELDS",
    "FUTURE_FIELDS",
    "META_KEYS",
    "Sample",
    "future_in_agent_frame",
]

CONTRACT_VERSION = 2
NUM_MAP_CHANNELS = 11
NUM_VELOCITY_CHANNELS = 6
CURRENT_FIELDS = ("x", "y", "heading", "vx", "vy", "length", "width", "height")
HISTORY_FIELDS = ("x", "y", "heading", "vx", "vy")
FUTURE_FIELDS = ("x", "y", "heading")
META_KEYS = ("contract_version", "scenario_id", "split", "source", "record", "config_hash", "origin", "raster_angle")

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
_ARRAY_SPECS = tuple((name, np.dtype(dtype), shape)
                     for name, (dtype, shape) in {**RASTER_ARRAYS, **AGENT_ARRAYS}.items())


@dataclasses.dataclass(frozen=True)
class Sample:
    """One scene, ready for training: rasters, agents and masks (contract v2).

    Frames (see docs/FORMAT.md): the scene frame has global axes and its origin at
    meta["origin"] (the SDC at the current step); the agent frame has its origin at the agent's
    current position and +x along its current heading. A = agents valid at the current step.

    Attributes:
      scenario_id: the WOMD scenario id, also the WebDataset key.
      meta: contract_version, scenario_id, split, source (file), record (index), config_hash,
        origin ([x, y] float, metres, global frame), raster_angle (radians).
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
    """

    scenario_id: str
    meta: dict
    raster_map: np.ndarray
    raster_velocity: np.ndarray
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

    @property
    def num_agents(self) -> int:
        return len(self.id)

    @property
    def has_future(self) -> bool:
        return self.future is not None

    @property
    def future_local(self) -> np.ndarray | None:
        """float32 (A, F, 3) the future in each agent's frame (derived, not stored)."""
        if self.future is None:
            return None
        return future_in_agent_frame(self.future, self.future_valid, self.current)

    def agent_arrays(self) -> dict[str, np.ndarray]:
        names = [n for n in AGENT_ARRAYS if self.has_future or n not in FUTURE_ARRAYS]
        return {name: getattr(self, name) for name in names}

    def validate(self, where: str | None = None) -> None:
        """Checks the contract: meta keys and version, every array's dtype and shape.

        Raises:
          FormatError: naming the sample and the field.
        """
        where = where or f"sample {self.scenario_id}"
        missing = [k for k in META_KEYS if k not in self.meta]
        if missing:
            raise FormatError(f"{where}: meta lacks {', '.join(missing)}")
        version = self.meta["contract_version"]
        if version != CONTRACT_VERSION:
            raise FormatError(
                f"{where}: contract version {version!r} is not supported (this reader knows "
                f"version {CONTRACT_VERSION}); upgrade kraken or re-run the pipeline"
            )
        size = self.raster_map.shape[-1] if self.raster_map.ndim == 3 else -1
        dims = {"S": size, "A": len(self.id), "H": self.history.shape[1] if self.history.ndim == 3 else -1,
                "F": self.future.shape[1] if self.future is not None and self.future.ndim == 3 else -1}
        for name, dtype, shape in _ARRAY_SPECS:
            value = getattr(self, name)
            if name in FUTURE_ARRAYS and self.future is None:
                if value is not None:
                    raise FormatError(f"{where}: {name} is set but future is not")
                continue
            want = tuple(dims.get(d, d) for d in shape)
            if not isinstance(value, np.ndarray) or value.dtype != dtype or value.shape != want:
                got = f"{value.dtype} {value.shape}" if isinstance(value, np.ndarray) else type(value).__name__
                raise FormatError(f"{where}: {name} should be {dtype} {want}, got {got}")


def future_in_agent_frame(future: np.ndarray, valid: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Scene-frame futures (A, F, 3) -> each agent's frame, from its current pose (A, 8)."""
    h = current[:, 2].astype(np.float64)
    c, s = np.cos(h)[:, None], np.sin(h)[:, None]
    dx = future[..., 0] - current[:, None, 0]
    dy = future[..., 1] - current[:, None, 1]
    heading = (future[..., 2] - h[:, None] + np.pi) % (2 * np.pi) - np.pi
    out = np.stack([c * dx + s * dy, -s * dx + c * dy, heading], axis=-1).astype(np.float32)
    return np.where(valid[..., None], out, np.float32(0))
